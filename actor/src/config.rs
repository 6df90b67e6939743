//! An actor's configuration: the `[actor]` section of a run config, or
//! `segdoom actor --config FILE.toml`.

use segdoom_common::config::Validate;
use segdoom_common::keys::{self, ComponentId, RunId};
use segdoom_inference::{InferenceMode, PolicyKind};
use segdoom_policy::ActPrecision;
use serde::{Deserialize, Serialize};

use crate::env::EnvConfig;
use crate::{Error, Result};

/// An actor's configuration (`segdoom actor --config FILE.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// The run this actor works for: its keys are `segdoom/<run>/...`.
    pub run: String,
    /// This actor's id in its keys [default: `SEGDOOM_ACTOR_ID`, else the
    /// host name and a short random suffix].
    pub id: Option<String>,
    /// Environments stepped by this process (thesis: 4 per PPO rollout).
    pub envs: u32,
    /// Steps per environment in each published `RolloutChunk` (on average:
    /// a chunk goes out when `chunk_steps * envs` steps are waiting).
    pub chunk_steps: u32,
    /// Sync mode: after this many steps per environment, mark the chunk
    /// `rollout_end` and wait for weights newer than the rollout's (SB3's
    /// on-policy loop; `segdoom train` sets the learner's `n_steps`).
    pub rollout_steps: Option<u32>,
    /// How long the network waits for more environments to batch, in
    /// milliseconds, once one is ready (random actions never wait). 0: act
    /// at once on the envs that are ready; those that finish during a
    /// forward pass share the next one. On 2 cores with 2 envs, 0 with one
    /// torch thread made the thesis SS network act at 1.6-1.9x the steps/s
    /// of a 2 ms wait on 2 threads (`segdoom bench actor`): one env's
    /// engine steps while the other's forward pass runs, where a batch
    /// made both wait for each other.
    pub batch_wait_ms: f64,
    /// Seeds the environments (env i gets seed + i), the random policy and
    /// the initial network.
    pub seed: u64,
    /// `network` (weights from the learner) or `random`.
    pub policy: PolicyKind,
    /// Take the most likely action instead of sampling (evaluation runs).
    pub deterministic: bool,
    /// Inference device: `cpu`, `cuda`, `cuda:N` or `auto`.
    pub device: String,
    /// libtorch's intra-op threads in this process [default: one per core
    /// the environments leave free, at least 1 ([`Self::acting_threads`])].
    /// Each engine keeps a core busy; libtorch threads beyond the rest spin
    /// and wait at every barrier for a core an engine holds.
    pub torch_threads: Option<u32>,
    /// The acting network's feature-layer weights: `float32` (as trained)
    /// or `int8` (local acting on the CPU only: a quarter of the bytes that
    /// layer reads per forward pass; on 2 AVX2 cores, 2 envs, SS and RGB+SS
    /// act 5-12 % faster, and on trained policies' own games the actions
    /// stay the float32 policy's within issue 20's bounds: `segdoom bench
    /// actor --rows ss,ss_int8 --policy`; README). Evaluation always plays
    /// float32.
    pub act_precision: ActPrecision,
    /// How long to wait at start for the latest weights, in milliseconds.
    pub weights_query_ms: u64,
    /// Attempts to restart a failed environment before the actor gives up.
    pub max_restarts: u32,
    /// Seconds a step may take before its environment counts as hung and is
    /// replaced (an engine can die leaving ViZDoom's client waiting forever).
    pub step_timeout_s: f64,
    /// Seconds between `ComponentStats` messages.
    pub stats_interval_s: f64,
    /// Also publish a `CaptureFrame` per agent step on
    /// `segdoom/<run>/capture/<id>` (RGB, ground-truth mask, action, reward,
    /// game variables) for episode logs (`segdoom recorder`); ViZDoom only.
    pub capture: bool,
    /// Where the forward passes run: `local` (this actor's CPU or device)
    /// or `central` (the learner's process answers `segdoom/<run>/act`,
    /// batched over every actor, as SEED RL; for hosts whose actors have
    /// no spare CPU, or a GPU beside the learner). Rollouts and actions are
    /// the same either way.
    pub inference: InferenceMode,
    /// Central inference: seconds a request may wait for its answer (tried
    /// 3 times before the step fails).
    pub inference_timeout_s: f64,
    /// Recurrent PPO: an LSTM of this many units between the features and
    /// the policy and value heads, as sb3-contrib's `RecurrentPPO` with
    /// `shared_lstm = True` (one layer, shared by actor and critic; the
    /// thesis' RPPO agents: 64). 0: the feed-forward network.
    pub lstm_hidden: u32,
    /// The environment.
    pub env: EnvConfig,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            run: "default".into(),
            id: None,
            envs: 4,
            chunk_steps: 128,
            batch_wait_ms: 0.0,
            rollout_steps: None,
            seed: 0,
            policy: PolicyKind::Network,
            deterministic: false,
            device: "cpu".into(),
            torch_threads: None,
            act_precision: ActPrecision::Float32,
            weights_query_ms: 2000,
            max_restarts: 3,
            step_timeout_s: 60.0,
            stats_interval_s: 5.0,
            capture: false,
            inference: InferenceMode::Local,
            inference_timeout_s: 5.0,
            lstm_hidden: 0,
            env: EnvConfig::default(),
        }
    }
}

impl ActorConfig {
    /// libtorch's intra-op threads the actor acts with: `torch_threads`,
    /// else one per core its engines leave free, at least one. (Measured on
    /// 2 cores only: 2 envs act fastest on 1 thread; see `batch_wait_ms`.
    /// Running each env's forward pass on a thread of its own beside the
    /// acting thread was tried there too and lost: 2 envs at ~380 against
    /// ~540 steps/s, both forward passes and both engines competing for the
    /// 2 cores, the engines' steps waiting behind the forward passes.)
    pub fn acting_threads(&self) -> u32 {
        self.torch_threads.map_or_else(
            || {
                let cores = std::thread::available_parallelism().map_or(1, |n| n.get() as u32);
                cores.saturating_sub(self.envs).max(1)
            },
            |n| n.max(1),
        )
    }
}

impl Validate for ActorConfig {
    fn validate(&self) -> segdoom_common::Result<()> {
        use segdoom_common::Error::ConfigValue;
        RunId::new(self.run.clone())?;
        if let Some(id) = &self.id {
            ComponentId::new(id.clone())?;
        }
        if !(1..=64).contains(&self.envs) {
            return Err(ConfigValue { field: "envs", message: format!("{}: use 1 to 64", self.envs) });
        }
        if self.act_precision == ActPrecision::Int8 && self.inference == InferenceMode::Central {
            return Err(ConfigValue {
                field: "act_precision",
                message: "int8 is for local acting; the central service runs the learner's float32 network".into(),
            });
        }
        if self.act_precision == ActPrecision::Int8 && self.device != "cpu" && self.policy == PolicyKind::Network {
            return Err(ConfigValue {
                field: "act_precision",
                message: format!("int8 acting runs on the CPU, not {}: use float32 there", self.device),
            });
        }
        if self.rollout_steps == Some(0) {
            return Err(ConfigValue { field: "rollout_steps", message: "must be at least 1 (or left out)".into() });
        }
        if self.chunk_steps == 0 {
            return Err(ConfigValue { field: "chunk_steps", message: "must be at least 1".into() });
        }
        if !self.step_timeout_s.is_finite() || self.step_timeout_s <= 0.0 {
            return Err(ConfigValue { field: "step_timeout_s", message: "must be positive (seconds)".into() });
        }
        if !(self.inference_timeout_s > 0.0 && self.inference_timeout_s <= 600.0) {
            return Err(ConfigValue {
                field: "inference_timeout_s",
                message: format!("{}: use a positive number of seconds up to 600", self.inference_timeout_s),
            });
        }
        if self.inference == InferenceMode::Central && self.policy == PolicyKind::Random {
            return Err(ConfigValue {
                field: "inference",
                message: "central inference runs the network; a random policy has none (use local)".into(),
            });
        }
        if !self.stats_interval_s.is_finite() || self.stats_interval_s <= 0.0 {
            return Err(ConfigValue { field: "stats_interval_s", message: "must be positive".into() });
        }
        if self.lstm_hidden > segdoom_policy::spec::MAX_LSTM_HIDDEN {
            return Err(ConfigValue {
                field: "lstm_hidden",
                message: format!(
                    "{}: use at most {} (thesis RPPO: 64; 0 for the feed-forward network)",
                    self.lstm_hidden,
                    segdoom_policy::spec::MAX_LSTM_HIDDEN
                ),
            });
        }
        if self.capture && !matches!(self.env, EnvConfig::Doom(_)) {
            return Err(ConfigValue {
                field: "capture",
                message: "episode capture records ViZDoom games (RGB and masks); this env is Gymnasium".into(),
            });
        }
        self.env.validate().map_err(|e| ConfigValue { field: "env", message: e.to_string() })
    }
}

impl ActorConfig {
    /// The network of this run: the environment's, with `lstm_hidden`'s
    /// LSTM. Every role (learner, actors, evaluation) builds it from here.
    pub fn spec(&self) -> Result<segdoom_policy::NetworkSpec> {
        Ok(self.env.spec()?.with_lstm(self.lstm_hidden))
    }

    /// The id this actor uses in its keys.
    pub fn component_id(&self) -> Result<ComponentId> {
        match &self.id {
            Some(id) => ComponentId::new(id.clone()).map_err(bus_err),
            None => keys::default_actor_id().map_err(bus_err),
        }
    }
}

fn bus_err(e: impl std::fmt::Display) -> Error {
    Error::Bus(e.to_string())
}

#[cfg(test)]
mod tests;
