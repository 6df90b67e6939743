//! The learner's configuration ([`LearnerConfig`], its [`Mode`]) and what
//! one learner is given to run ([`Job`]).

use std::path::Path;

use segdoom_common::keys::RunId;
use segdoom_policy::{NetworkSpec, Precision};
use serde::{Deserialize, Serialize};

use crate::ppo::PpoConfig;

/// How actors and the learner take turns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Actors wait for each update: every sample is on-policy (thesis runs).
    #[default]
    Sync,
    /// Actors keep collecting while the learner updates.
    Async,
}

/// The learner's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// PPO hyperparameters (thesis defaults).
    pub ppo: PpoConfig,
    /// Seeds the initial network and the minibatch shuffling.
    pub seed: u64,
    /// Training device: `cpu`, `cuda`, `cuda:N` or `auto`.
    pub device: String,
    /// Checkpoint every this many updates (and on shutdown).
    pub checkpoint_every: u32,
    /// Actors an update needs: live ones before the first update, and in
    /// sync mode past `rollout_timeout_s`, ones that delivered their rollout.
    pub min_actors: u32,
    /// Sync: seconds from publishing weights to updating without the actors
    /// that have not delivered their rollout by then (their partial rollouts
    /// are dropped, counted as `dropped_late`) [default: 4x the previous
    /// rollout's time, at least 60 s; 600 s for the first].
    pub rollout_timeout_s: Option<f64>,
    /// `sync` (default) or `async`.
    pub mode: Mode,
    /// libtorch's intra-op threads for updates [default: one per core]. On a
    /// machine the actors share, fewer threads avoid libtorch's threads
    /// stalling on cores another process holds.
    pub torch_threads: Option<u32>,
    /// Async: samples from more than this many versions ago are dropped.
    pub max_policy_lag: u64,
    /// Arithmetic of the network's convolutions in updates: `f32` (SB3's;
    /// the thesis trained in float32), `bf16` (bfloat16 on float32 master
    /// weights; ~2x faster updates on CPUs with AMX, see `segdoom bench
    /// learner`) or `auto` (`bf16` where the CPU or GPU has it natively).
    /// Actors always act in float32.
    pub precision: Precision,
    /// Environments one actor may send ([`check_chunk`] refuses more, and
    /// environment indices from here up).
    pub max_envs: u32,
    /// Steps one `RolloutChunk` may hold over all its environments.
    pub max_chunk_steps: u32,
    /// Largest message the learner takes from the bus, in MiB (refused and
    /// counted above; zenoh drops those above twice this as they arrive).
    pub max_message_mib: u32,
    /// Rollout chunks waiting for the learner, at most, in MiB: beyond it a
    /// chunk is refused (`rejected_queue_full`) and its actor's rollout
    /// restarts at the sequence gap.
    pub queue_mib: u32,
}

impl segdoom_common::config::Validate for LearnerConfig {
    /// The learner's own values; what depends on the actors (the batch
    /// against the rollout, batch norm) is checked with the run config.
    fn validate(&self) -> segdoom_common::Result<()> {
        use segdoom_common::Error::ConfigValue;
        let p = &self.ppo;
        for (field, v) in [
            ("learner.ppo.n_steps", p.n_steps),
            ("learner.ppo.batch_size", p.batch_size),
            ("learner.ppo.n_epochs", p.n_epochs),
        ] {
            if v == 0 {
                return Err(ConfigValue { field, message: "must be at least 1".into() });
            }
        }
        let rates = [("learner.ppo.learning_rate", p.learning_rate), ("learner.ppo.clip_range", p.clip_range)];
        for (field, v) in rates {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigValue { field, message: format!("{v}: must be positive") });
            }
        }
        if !(0.0..=1.0).contains(&p.gamma) || !(0.0..=1.0).contains(&p.gae_lambda) {
            return Err(ConfigValue {
                field: "learner.ppo.gamma",
                message: "gamma and gae_lambda lie in [0, 1]".into(),
            });
        }
        for (field, v) in [
            ("learner.max_envs", self.max_envs),
            ("learner.max_chunk_steps", self.max_chunk_steps),
            ("learner.max_message_mib", self.max_message_mib),
            ("learner.queue_mib", self.queue_mib),
        ] {
            if v == 0 {
                return Err(ConfigValue { field, message: "must be at least 1".into() });
            }
        }
        if self.rollout_timeout_s.is_some_and(|t| !(t.is_finite() && t > 0.0)) {
            return Err(ConfigValue { field: "learner.rollout_timeout_s", message: "must be positive".into() });
        }
        if self.torch_threads == Some(0) {
            return Err(ConfigValue {
                field: "learner.torch_threads",
                message: "must be at least 1 (or left out)".into(),
            });
        }
        Ok(())
    }
}

/// The learner's component id: one learner per run.
pub const LEARNER_ID: &str = "learner";

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            ppo: PpoConfig::default(),
            seed: 0,
            device: "cpu".into(),
            checkpoint_every: 10,
            min_actors: 1,
            rollout_timeout_s: None,
            mode: Mode::Sync,
            torch_threads: None,
            max_policy_lag: 1,
            precision: Precision::F32,
            // Actors send envs x chunk_steps per chunk (4 x 128 by default).
            max_envs: 64,
            max_chunk_steps: 16_384,
            max_message_mib: 256,
            queue_mib: 1024,
        }
    }
}

/// What a learner trains and where its files go.
#[derive(Debug, Clone, Copy)]
pub struct Job<'a> {
    /// The learner's settings.
    pub config: &'a LearnerConfig,
    /// The whole resolved config, saved with every checkpoint.
    pub config_toml: &'a str,
    /// The network the actors run.
    pub spec: &'a NetworkSpec,
    /// The run id.
    pub run: &'a RunId,
    /// Checkpoints and metrics go here.
    pub run_dir: &'a Path,
    /// Continue from `run_dir`'s checkpoint.
    pub resume: bool,
}
