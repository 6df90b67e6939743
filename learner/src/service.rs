//! The learner process: rollouts in, PPO updates, weights out.
//!
//! Async mode: actors never wait; the learner updates as soon as it holds
//! `n_steps` per live actor environment, samples carry their behaviour
//! policy's version and log-prob (the PPO ratio uses that log-prob), and
//! samples more than `max_policy_lag` versions old are dropped and counted.
//!
//! Sync mode (the thesis runs, SB3's loop spread over processes): actors
//! collect `n_steps` per environment with the newest weights, mark their
//! last chunk `rollout_end` and wait; once every live actor has delivered its
//! rollout the learner updates and publishes the next version. Every sample
//! is on-policy. Rollouts are kept per actor and environment, so GAE never
//! runs across two streams; a gap in an actor's sequence numbers drops that
//! actor's partial rollout (counted), never splices it.
//!
//! Recurrent runs (a spec with `lstm_hidden`): each accepted chunk's
//! carried LSTM state (per env, before its first step) is kept with the
//! stream; the learner keeps float32 copies of the weights of the versions
//! it published that steps may still have (the current one, and in async
//! mode `max_policy_lag` before it) and rebuilds every other step's state
//! by replaying each step's own behaviour weights
//! ([`Rollout::replay_states`]), checked against the carried states
//! (`train/lstm_state_replay_error`). Once a step of a chunk is dropped
//! (stale), the rest of that env's chunk goes too, counted as stale (their
//! entering states are unknown); the stream resumes at the next chunk with
//! its carried state, as a new sequence, the part before it bootstrapped
//! from the first dropped step's value.
//!
//! Nothing from the bus is trusted: a chunk is kept only from a live actor,
//! once [`check_chunk`] passed it whole against the run and its network;
//! everything refused or dropped is counted by reason in the learner's
//! `ComponentStats`. Each start of the learner is a new epoch (its
//! checkpoint's plus one), carried in its weights; it trains only on chunks
//! of its own epoch, so actors of a learner that died and restarted go on
//! without being told.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prost::Message;
use prost::bytes::Bytes;
use segdoom_codec::check::{Limits, Reason, Rejection, check_chunk_bytes};
use segdoom_common::keys::{self, ComponentId, ComponentKind, RunId};
use segdoom_common::presence::{Latest, Presence};
use segdoom_common::queue::byte_queue;
use segdoom_common::shutdown::Shutdown;
use segdoom_policy::{NetworkSpec, Policy, Precision, SplitMix64};
use segdoom_proto::v1::{ComponentStats, EpisodeSummary, Step};
use serde::{Deserialize, Serialize};
use tch::Tensor;
use zenoh::Wait;

use crate::buffer::{Carry, KnownState, Rollout};
use crate::checkpoint::{self, State};
pub use crate::metrics::{EpisodeMeans, Progress};
use crate::metrics::{EpisodeWindow, Metrics};

use crate::ppo::PpoConfig;
use crate::update::{Decoding, update};
use crate::{Error, Result};
use segdoom_torchkit::adam::Adam;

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

fn bus_err(e: impl std::fmt::Display) -> Error {
    Error::Bus(e.to_string())
}

/// One actor environment's data of the running rollout.
#[derive(Default)]
struct StreamBuf {
    steps: Vec<Step>,
    last_value: f32,
    carry: Carry,
    /// Recurrent: the state the wire carried at each accepted chunk's first
    /// step (`at` its index in `steps`).
    chunk_states: Vec<KnownState>,
    /// Recurrent: where steps were dropped inside the stream, the index of
    /// the next kept step and the behaviour value of the first dropped one
    /// (the bootstrap of the part before). A new sequence starts there.
    breaks: Vec<(usize, f32)>,
}

impl StreamBuf {
    fn clear(&mut self) {
        self.steps.clear();
        self.chunk_states.clear();
        self.breaks.clear();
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

/// Runs the learner until `total_steps` or shutdown; `on_update` sees every
/// update's progress.
pub fn run(
    job: Job<'_>,
    session: &zenoh::Session,
    shutdown: &Shutdown,
    on_update: &mut dyn FnMut(&Progress),
) -> Result<Progress> {
    let Job { config, config_toml, spec, run, run_dir, resume } = job;
    if let Some(n) = config.torch_threads {
        tch::set_num_threads(n.max(1) as i32);
    }
    let dev = segdoom_policy::parse_device(&config.device).map_err(|e| Error::Config(e.to_string()))?;
    let (mut policy, mut adam, state) = if resume {
        let (p, a, s) = checkpoint::load(run_dir, dev)?;
        if p.spec() != spec {
            return Err(Error::Config(format!(
                "the checkpoint in {} is for {:?}, the config asks for {spec:?}",
                run_dir.display(),
                p.spec()
            )));
        }
        tracing::info!(version = s.version, steps = s.steps, "resuming from the checkpoint");
        (p, a, s)
    } else {
        let p = Policy::new(spec.clone(), dev, config.seed).map_err(|e| Error::Config(e.to_string()))?;
        let a = Adam::new(config.ppo.learning_rate);
        (p, a, State { version: 1, config: config_toml.to_string(), ..State::default() })
    };
    policy.set_precision(config.precision);
    tracing::info!(precision = ?policy.precision(), "update arithmetic");
    let mut progress = Progress {
        version: state.version,
        steps: state.steps,
        updates: state.updates,
        episodes: state.episodes,
        ..Progress::default()
    };
    let id = ComponentId::new(LEARNER_ID).map_err(bus_err)?;
    // One learner per run; it goes live once it serves weights and takes rollouts.
    let claim = Presence::claim(session, run, ComponentKind::Learner, &id).map_err(bus_err)?;
    let weights =
        Latest::declare(session, keys::weights(run).map_err(bus_err)?, keys::weights_latest(run).map_err(bus_err)?)
            .map_err(bus_err)?;
    // Bounded in bytes: a flood costs at most the bound (refused beyond it,
    // counted as rejected_queue_full), and zenoh's threads never block.
    let (chunk_tx, chunks) = byte_queue::<(String, Bytes)>((config.queue_mib as usize) << 20);
    let too_large = Arc::new(AtomicU64::new(0));
    let (limit, large) = ((config.max_message_mib as usize) << 20, too_large.clone());
    let _rollouts = session
        .declare_subscriber(keys::rollout_all(run).map_err(bus_err)?)
        .callback(move |s| {
            // Beyond the limit: counted, never copied out of zenoh's buffers.
            let n = s.payload().len();
            if n > limit {
                large.fetch_add(1, Ordering::Relaxed);
                return;
            }
            // One copy, which the chunk's frames then share.
            let bytes = Bytes::from(s.payload().to_bytes().into_owned());
            chunk_tx.send((s.key_expr().as_str().to_string(), bytes), n);
        })
        .wait()
        .map_err(bus_err)?;
    let (ep_tx, episodes) = byte_queue::<Vec<u8>>(EPISODE_QUEUE_BYTES);
    let _episodes = session
        .declare_subscriber(keys::episode_all(run).map_err(bus_err)?)
        .callback(move |s| {
            let bytes = s.payload().to_bytes().into_owned();
            let n = bytes.len();
            ep_tx.send(bytes, n);
        })
        .wait()
        .map_err(bus_err)?;
    let alive: Arc<Mutex<BTreeSet<String>>> = Arc::new(Mutex::new(BTreeSet::new()));
    let a = alive.clone();
    let _liveliness = session
        .liveliness()
        .declare_subscriber(keys::alive_all(run, ComponentKind::Actor).map_err(bus_err)?)
        .history(true)
        .callback(move |s| {
            let Some(id) = keys::parse(s.key_expr().as_str()).and_then(|p| p.component().map(String::from)) else {
                return;
            };
            let mut set = a.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            match s.kind() {
                zenoh::sample::SampleKind::Put => set.insert(id),
                zenoh::sample::SampleKind::Delete => set.remove(&id),
            };
        })
        .wait()
        .map_err(bus_err)?;

    let mut metrics = Metrics::create(run_dir)?;
    let mut learner = Learner::new(&job, policy, &state);
    let epoch = learner.epoch;
    tracing::info!(epoch, "learner epoch (one more than its checkpoint's)");
    let publish = |policy: &Policy, version: u64| -> Result<()> {
        let bytes =
            policy.to_weights_message(run.as_str(), version, epoch).map_err(|e| Error::Config(e.to_string()))?;
        weights.put(bytes).map_err(bus_err)
    };
    publish(&learner.policy, progress.version)?;
    let presence = claim.go_live().map_err(bus_err)?;
    tracing::info!(version = progress.version, "published the initial weights; waiting for rollouts");
    let started = Instant::now();
    let steps_at_start = progress.steps;
    let mut last_wait_log = Instant::now();
    // Sync: since the weights the actors collect with went out.
    let mut waiting_since = Instant::now();
    let mut last_rollout: Option<Duration> = None;
    let mut last_stats: Option<Instant> = None;
    let mut samples_per_second = 0.0;
    while !shutdown.is_triggered() && progress.steps < config.ppo.total_steps {
        if last_stats.is_none_or(|t| t.elapsed() >= STATS_INTERVAL) {
            last_stats = Some(Instant::now());
            let live = alive.lock().unwrap_or_else(std::sync::PoisonError::into_inner).len();
            presence
                .publish_stats(stats_message(&id, &progress, &learner.counts, samples_per_second, live))
                .map_err(bus_err)?;
        }
        learner.counts.queue_full = chunks.refused() + episodes.refused();
        let oversized = too_large.swap(0, Ordering::Relaxed);
        for _ in 0..oversized {
            let detail = format!("a message over learner.max_message_mib ({} MiB)", config.max_message_mib);
            learner.counts.reject(&Rejection { reason: Reason::TooLarge, detail }, "a RolloutChunk");
        }
        if oversized > 0 {
            segdoom_common::alloc::trim();
        }
        while let Ok(bytes) = episodes.recv_timeout(Duration::ZERO) {
            match check_episode(&bytes, run) {
                Ok(e) => {
                    learner.window.push(&e);
                    metrics.episodes.record(progress.steps, &e)?;
                }
                Err(r) => learner.counts.reject(&r, "an EpisodeSummary"),
            }
        }
        match chunks.recv_timeout(Duration::from_millis(50)) {
            Ok((key, bytes)) => {
                let live = alive.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
                let (size, refused) = (bytes.len(), learner.counts.refused());
                progress.dropped_samples += learner.accept(&key, bytes, progress.version, &live);
                if size >= segdoom_common::alloc::TRIM_AFTER_REFUSED && learner.counts.refused() > refused {
                    segdoom_common::alloc::trim();
                }
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        }
        let live = alive.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
        // Data of actors that left is dropped: their rollout will not finish.
        progress.dropped_samples += learner.drop_gone(&live);
        let enough = live.len() >= config.min_actors.max(1) as usize;
        let ready = enough
            && match config.mode {
                Mode::Sync => {
                    let timeout = rollout_timeout(config, last_rollout);
                    let late = waiting_since.elapsed() >= timeout;
                    let (ready, dropped) = learner.sync_ready(&live, late);
                    progress.dropped_samples += dropped;
                    ready
                }
                Mode::Async => learner.async_ready(&live),
            };
        if !ready {
            if last_wait_log.elapsed() > Duration::from_secs(30) {
                last_wait_log = Instant::now();
                tracing::info!(actors = live.len(), finished = learner.done.len(), "waiting for rollouts");
            }
            continue;
        }
        if !learner.train(&mut adam, &mut progress, dev)? {
            continue;
        }
        let means = learner.window.means();
        progress.ep_rew_mean = means.reward;
        publish(&learner.policy, progress.version)?;
        last_rollout = Some(waiting_since.elapsed());
        waiting_since = Instant::now();
        let fps = (progress.steps - steps_at_start) as f64 / started.elapsed().as_secs_f64().max(1e-9);
        samples_per_second = fps;
        metrics.record(&progress, &means, fps)?;
        // Every update's progress reaches `segdoom status` and the launcher's bar.
        last_stats = None;
        on_update(&progress);
        if progress.updates.is_multiple_of(u64::from(config.checkpoint_every.max(1))) {
            learner.save(&adam, &progress)?;
        }
    }
    learner.save(&adam, &progress)?;
    presence.publish_stats(stats_message(&id, &progress, &learner.counts, samples_per_second, 0)).map_err(bus_err)?;
    tracing::info!(version = progress.version, steps = progress.steps, dir = %checkpoint::dir(run_dir).display(), "learner stopped; checkpoint written");
    Ok(progress)
}

/// How long a sync update waits for every live actor's rollout.
fn rollout_timeout(config: &LearnerConfig, last_rollout: Option<Duration>) -> Duration {
    if let Some(t) = config.rollout_timeout_s {
        return Duration::from_secs_f64(t);
    }
    // A rollout takes about as long as the one before; the first also
    // starts the engines (ViZDoom: seconds each).
    last_rollout.map_or(Duration::from_secs(600), |d| (d * 4).max(Duration::from_secs(60)))
}

/// Episode summaries waiting, at most (a summary is ~100 bytes).
const EPISODE_QUEUE_BYTES: usize = 16 << 20;

/// How often the learner's stats go out while it waits between updates.
const STATS_INTERVAL: Duration = Duration::from_secs(2);

/// The learner's `ComponentStats`: what `segdoom status` and `segdoom
/// train`'s progress bar show.
fn stats_message(id: &ComponentId, p: &Progress, c: &Counts, samples_per_second: f64, live_actors: usize) -> Vec<u8> {
    let mut values = vec![
        ("epoch", c.epoch as f64),
        ("policy_version", p.version as f64),
        ("updates", p.updates as f64),
        ("steps", p.steps as f64),
        ("samples_per_second", samples_per_second),
        ("episodes", p.episodes as f64),
        ("dropped_samples", p.dropped_samples as f64),
        ("live_actors", live_actors as f64),
    ];
    if let Some(r) = p.ep_rew_mean {
        values.push(("ep_rew_mean", r));
    }
    let names: Vec<String> = c.rejected.keys().map(|r| format!("rejected_{}", r.as_str())).collect();
    for (name, n) in names.iter().zip(c.rejected.values()) {
        values.push((name, *n as f64));
    }
    values.extend([
        ("dropped_stale", c.dropped_stale as f64),
        ("dropped_gap", c.dropped_gap as f64),
        ("dropped_left", c.dropped_left as f64),
        ("dropped_small", c.dropped_small as f64),
        ("dropped_replayed", c.dropped_replayed as f64),
        ("dropped_epoch", c.dropped_epoch as f64),
        ("dropped_late", c.dropped_late as f64),
        ("rejected_queue_full", c.queue_full as f64),
        ("skipped_steps", c.skipped_steps as f64),
        ("rolled_back", c.rolled_back as f64),
    ]);
    ComponentStats::now(id.as_str(), ComponentKind::Learner.as_str(), &values).encode_to_vec()
}

struct Learner<'a> {
    config: &'a LearnerConfig,
    config_toml: &'a str,
    spec: &'a NetworkSpec,
    run_dir: &'a Path,
    policy: Policy,
    rng: SplitMix64,
    /// (actor, env) -> this rollout's steps.
    streams: BTreeMap<(String, u32), StreamBuf>,
    /// Recurrent: float32 copies of the weights of the last versions
    /// published, oldest first (the newest is the current policy's), to
    /// replay LSTM states with each step's own behaviour weights.
    behaviour: VecDeque<(u64, Policy)>,
    next_sequence: HashMap<String, u64>,
    /// Actors whose rollout for the current version is complete.
    done: BTreeSet<String>,
    window: EpisodeWindow,
    /// This learner's epoch: its checkpoint's plus one. Only samples acted
    /// with its own weights train.
    epoch: u64,
    /// What chunks from the bus may hold.
    limits: Limits,
    /// Frames decode into this while they are checked.
    scratch: Vec<u8>,
    counts: Counts,
}

/// What the learner refused or dropped, by reason (its `ComponentStats`).
#[derive(Debug, Default)]
struct Counts {
    /// Messages refused whole.
    rejected: BTreeMap<Reason, u64>,
    /// Samples of another policy version than training needs.
    dropped_stale: u64,
    /// Samples of a partial rollout cut by a sequence gap.
    dropped_gap: u64,
    /// Samples of a partial rollout whose actor left.
    dropped_left: u64,
    /// Samples of a rollout too small to update on (one, with batch norm).
    dropped_small: u64,
    /// Samples of chunks that came again (a sequence number already seen).
    dropped_replayed: u64,
    /// Samples acted with another learner epoch's weights.
    dropped_epoch: u64,
    /// Samples of partial rollouts of actors late at the sync deadline.
    dropped_late: u64,
    /// Gradient steps skipped for a non-finite loss or gradient.
    skipped_steps: u64,
    /// Updates taken back for leaving non-finite weights.
    rolled_back: u64,
    /// When each reason was last logged.
    logged: HashMap<Reason, Instant>,
    /// The learner's epoch, for its stats.
    epoch: u64,
    /// Messages refused for want of queue room.
    queue_full: u64,
}

impl Counts {
    /// Messages refused so far, for any reason.
    fn refused(&self) -> u64 {
        self.rejected.values().sum()
    }

    /// Counts a refused message, logging each reason at most every 10 s: a
    /// hostile bus must not flood the log either.
    fn reject(&mut self, r: &Rejection, what: &str) {
        let n = self.rejected.entry(r.reason).or_default();
        *n += 1;
        let now = Instant::now();
        if self.logged.get(&r.reason).is_none_or(|t| now.duration_since(*t) >= Duration::from_secs(10)) {
            self.logged.insert(r.reason, now);
            tracing::warn!(reason = r.reason.as_str(), so_far = *n, "refused {what}: {}", r.detail);
        }
    }
}

/// The learner's limits on chunks from the bus, for its run and network.
fn chunk_limits(config: &LearnerConfig, spec: &NetworkSpec, run: &RunId) -> Limits {
    Limits {
        run: run.as_str().to_string(),
        spec: spec.to_wire(),
        max_classes: segdoom_policy::obs::MAX_CLASSES,
        max_envs: config.max_envs,
        max_steps: config.max_chunk_steps as usize,
        max_bytes: (config.max_message_mib as usize) << 20,
    }
}

/// An `EpisodeSummary` the learner can average: of this run, finite.
fn check_episode(bytes: &[u8], run: &RunId) -> std::result::Result<EpisodeSummary, Rejection> {
    let bad = |reason, detail: String| Err(Rejection { reason, detail });
    let e = match segdoom_proto::decode::<EpisodeSummary>(bytes) {
        Ok(e) => e,
        Err(err) => return bad(Reason::Malformed, err.to_string()),
    };
    if e.run_id != run.as_str() {
        return bad(Reason::OtherRun, format!("run {:?}", e.run_id));
    }
    for (what, v) in [("total_reward", e.total_reward), ("frags", e.frags)] {
        if !(v.is_finite() && v.abs() <= segdoom_codec::check::MAX_SCALAR) {
            return bad(Reason::NonFinite, format!("{what} {v}"));
        }
    }
    Ok(e)
}

/// Copies of every variable (weights and batch-norm statistics).
fn snapshot(policy: &Policy) -> Vec<(String, Tensor)> {
    tch::no_grad(|| policy.var_store().variables().into_iter().map(|(k, v)| (k, v.copy())).collect())
}

fn restore(policy: &Policy, backup: &[(String, Tensor)]) {
    let mut vars = policy.var_store().variables();
    tch::no_grad(|| {
        for (k, saved) in backup {
            if let Some(v) = vars.get_mut(k) {
                v.copy_(saved);
            }
        }
    });
    let _ = policy.refresh_low_precision();
}

impl<'a> Learner<'a> {
    /// The learner of `job` with `policy`, continuing from `state` (its
    /// shuffling RNG and episode window too, so resuming is exact).
    fn new(job: &Job<'a>, policy: Policy, state: &State) -> Self {
        let config = job.config;
        let mut learner = Self {
            config,
            config_toml: job.config_toml,
            spec: job.spec,
            run_dir: job.run_dir,
            policy,
            // Checkpoints from before exact resume have no RNG: reseeded.
            rng: SplitMix64(state.rng.unwrap_or(config.seed ^ 0x5eed_1ea2_0000_0000 ^ state.updates)),
            streams: BTreeMap::new(),
            next_sequence: HashMap::new(),
            done: BTreeSet::new(),
            window: state.window.clone().unwrap_or(EpisodeWindow::starting_at(state.episodes)),
            epoch: state.epoch + 1,
            limits: chunk_limits(config, job.spec, job.run),
            scratch: Vec::new(),
            counts: Counts { epoch: state.epoch + 1, ..Counts::default() },
            behaviour: VecDeque::new(),
        };
        learner.keep_behaviour(state.version);
        learner
    }

    /// Versions whose weights recurrent replay may need: the current one,
    /// and in async mode `max_policy_lag` before it.
    fn versions_kept(&self) -> usize {
        match self.config.mode {
            Mode::Sync => 1,
            Mode::Async => usize::try_from(self.config.max_policy_lag).unwrap_or(usize::MAX).saturating_add(1),
        }
    }

    /// Keeps a float32 copy of the current weights as `version`'s behaviour
    /// policy (recurrent runs only), dropping versions no step may have.
    fn keep_behaviour(&mut self, version: u64) {
        if !self.spec.is_recurrent() {
            return;
        }
        let copy =
            Policy::new(self.spec.clone(), self.policy.device(), 0).inspect(|p| restore(p, &snapshot(&self.policy)));
        match copy {
            Ok(p) => {
                self.behaviour.retain(|(v, _)| *v != version);
                self.behaviour.push_back((version, p));
            }
            // Steps of this version then fail the replay (and the update),
            // never train on wrong states.
            Err(e) => tracing::error!(version, "no copy of the behaviour weights: {e}"),
        }
        while self.behaviour.len() > self.versions_kept() {
            self.behaviour.pop_front();
        }
    }

    /// One PPO update on everything held; false when it was taken back for
    /// leaving non-finite weights (nothing to publish then).
    fn train(&mut self, adam: &mut Adam, progress: &mut Progress, dev: tch::Device) -> Result<bool> {
        let (rollout, samples, lag) = self.rollout(progress.version)?;
        progress.policy_lag = lag;
        if self.policy.has_batch_norm() && rollout.len() < 2 {
            // Batch norm cannot train on one sample (what is left when every
            // other actor died or sent nothing): the next version carries the
            // same weights, so sync actors go on.
            self.counts.dropped_small += samples;
            progress.dropped_samples += samples;
            progress.version += 1;
            self.keep_behaviour(progress.version);
            tracing::warn!(samples, "too few samples for a batch-norm update: skipped");
            return Ok(true);
        }
        // Taken back if the update leaves any weight non-finite.
        let backup = snapshot(&self.policy);
        let ppo = &self.config.ppo;
        let stats =
            update(&self.policy, adam, &rollout, ppo, progress.steps, &mut self.rng, dev, Decoding::for_device(dev))?;
        self.counts.skipped_steps += u64::from(stats.skipped_non_finite);
        if !self.policy.is_finite() {
            // Never published nor checkpointed: back to the weights before,
            // with fresh optimiser moments (they may hold the cause).
            restore(&self.policy, &backup);
            *adam = Adam::new(ppo.learning_rate);
            self.counts.rolled_back += 1;
            progress.dropped_samples += samples;
            tracing::error!(
                version = progress.version,
                "the update left non-finite weights: rolled back, samples dropped"
            );
            return Ok(false);
        }
        progress.steps += samples;
        progress.updates += 1;
        progress.version += 1;
        self.keep_behaviour(progress.version);
        progress.lstm_replay_error = rollout.is_recurrent().then(|| f64::from(rollout.replay_error()));
        progress.memory = rollout.memory();
        progress.last_update = stats;
        progress.episodes = self.window.seen;
        Ok(true)
    }

    /// Takes a chunk from `key` in, from a live actor once [`check_chunk`]
    /// passed it; returns the samples it had to drop.
    fn accept(&mut self, key: &str, bytes: impl Into<Bytes>, version: u64, live: &BTreeSet<String>) -> u64 {
        let Some(actor) = keys::parse(key).and_then(|p| p.component().map(String::from)) else {
            let r = Rejection { reason: Reason::WrongActor, detail: format!("a chunk on key {key:?}") };
            self.counts.reject(&r, "a RolloutChunk");
            return 0;
        };
        // Only actors the learner waits for, and drops when they leave, may
        // add to the rollout: data from nobody would train unaccounted.
        if !live.contains(&actor) {
            let r = Rejection { reason: Reason::NotLive, detail: format!("{actor} has no liveliness token") };
            self.counts.reject(&r, "a RolloutChunk");
            return 0;
        }
        let chunk = match check_chunk_bytes(bytes.into(), &actor, &self.limits, &mut self.scratch) {
            Ok(c) => c,
            Err(r) => {
                self.counts.reject(&r, &format!("a RolloutChunk from {actor}"));
                return 0;
            }
        };
        if chunk.epoch != self.epoch {
            // Acted with a dead learner's weights (or none yet): not this
            // learner's policy, whatever its version number says.
            let n: u64 = chunk.envs.iter().map(|e| e.steps.len() as u64).sum();
            self.counts.dropped_epoch += n;
            return n;
        }
        let mut dropped = 0;
        let want = self.next_sequence.get(&actor).copied();
        // Sequence 0 starts an actor's stream (a restarted actor keeps its
        // id); below the next one expected it is a duplicate or a replay of
        // what came already: the stream is intact, so only this chunk goes.
        if chunk.sequence > 0 && want.is_some_and(|w| chunk.sequence < w) {
            let n: u64 = chunk.envs.iter().map(|e| e.steps.len() as u64).sum();
            self.counts.dropped_replayed += n;
            return n;
        }
        if let Some(want) = want
            && chunk.sequence != want
        {
            tracing::warn!(actor, got = chunk.sequence, want, "sequence gap: dropping the actor's partial rollout");
            let n = self.drop_actor(&actor);
            self.counts.dropped_gap += n;
            dropped += n;
        }
        self.next_sequence.insert(actor.clone(), chunk.sequence.saturating_add(1));
        let mut stale = 0;
        let total: u64 = chunk.envs.iter().map(|e| e.steps.len() as u64).sum();
        let recurrent = self.spec.is_recurrent();
        for env in chunk.envs {
            let buf = self.streams.entry((actor.clone(), env.env_index)).or_default();
            let first = buf.steps.len();
            // Recurrent: a step dropped leaves the rest of the env's chunk
            // without known entering states: they go too.
            let mut cut = false;
            for s in env.steps {
                // Sync: only samples of the current policy; async: those at
                // most max_policy_lag versions old.
                let fresh = !cut
                    && match self.config.mode {
                        Mode::Sync => s.policy_version == version,
                        Mode::Async => {
                            s.policy_version <= version && version - s.policy_version <= self.config.max_policy_lag
                        }
                    };
                if fresh {
                    if recurrent && buf.steps.len() == first {
                        let (h, c) = (env.lstm_hidden.clone(), env.lstm_cell.clone());
                        buf.chunk_states.push(KnownState { at: first, h, c });
                    }
                    buf.steps.push(s);
                } else {
                    if recurrent
                        && !cut
                        && !buf.steps.is_empty()
                        && buf.breaks.last().is_none_or(|b| b.0 != buf.steps.len())
                    {
                        buf.breaks.push((buf.steps.len(), s.value));
                    }
                    cut = recurrent;
                    stale += 1;
                }
            }
            buf.last_value = env.last_value;
        }
        self.counts.dropped_stale += stale;
        dropped += stale;
        let kept = total - stale;
        if stale > 0 {
            tracing::debug!(actor, stale, version, "dropped samples of another policy version");
        }
        // The end of a rollout of this version (or an empty one); a late
        // actor's end of an older rollout does not count for this one.
        if chunk.rollout_end && (kept > 0 || total == 0) {
            self.done.insert(actor);
        }
        dropped
    }

    fn drop_actor(&mut self, actor: &str) -> u64 {
        let mut n = 0;
        for ((a, _), buf) in self.streams.iter_mut() {
            if a == actor {
                n += buf.steps.len() as u64;
                buf.clear();
                // The stream no longer continues: SS(k) starts afresh.
                buf.carry = Carry::default();
            }
        }
        self.done.remove(actor);
        n
    }

    /// Drops what actors that are no longer live left (partial rollouts,
    /// sequence numbers): their rollout will not finish, and a restarted
    /// one starts afresh. Returns the samples dropped.
    fn drop_gone(&mut self, live: &BTreeSet<String>) -> u64 {
        let mut gone: BTreeSet<String> = self.done.iter().filter(|a| !live.contains(*a)).cloned().collect();
        gone.extend(
            self.streams
                .iter()
                .filter(|((a, _), b)| !b.steps.is_empty() && !live.contains(a))
                .map(|((a, _), _)| a.clone()),
        );
        let mut n = 0;
        for a in gone {
            let d = self.drop_actor(&a);
            self.next_sequence.remove(&a);
            self.counts.dropped_left += d;
            n += d;
        }
        n
    }

    /// Sync: ready once every live actor delivered its rollout, or when
    /// `late` (past the deadline) with at least `min_actors` delivered: the
    /// others' partial rollouts are dropped then, never trained on. Returns
    /// readiness and the samples dropped.
    fn sync_ready(&mut self, live: &BTreeSet<String>, late: bool) -> (bool, u64) {
        let delivered = live.iter().filter(|a| self.done.contains(*a)).count();
        if delivered == live.len() {
            return (true, 0);
        }
        if !late || delivered < self.config.min_actors.max(1) as usize {
            return (false, 0);
        }
        let mut n = 0;
        let late: Vec<String> = live.iter().filter(|a| !self.done.contains(*a)).cloned().collect();
        for a in &late {
            let d = self.drop_actor(a);
            tracing::warn!(actor = a, samples = d, "no rollout by the deadline: updating without it");
            self.counts.dropped_late += d;
            n += d;
        }
        (true, n)
    }

    /// Async: every live actor's environments together hold `n_steps` each.
    fn async_ready(&self, live: &BTreeSet<String>) -> bool {
        let (mut streams, mut samples) = (0u64, 0u64);
        for ((actor, _), buf) in &self.streams {
            if live.contains(actor) {
                streams += 1;
                samples += buf.steps.len() as u64;
            }
        }
        streams > 0 && samples >= streams * u64::from(self.config.ppo.n_steps)
    }

    /// The rollout of everything held, its sample count and mean policy lag.
    fn rollout(&mut self, version: u64) -> Result<(Rollout, u64, f64)> {
        let mut rollout = Rollout::new(self.spec.clone());
        let (gamma, lambda) = (self.config.ppo.gamma, self.config.ppo.gae_lambda);
        let (mut samples, mut lag) = (0, 0u64);
        for buf in self.streams.values_mut() {
            if buf.steps.is_empty() {
                buf.clear();
                continue;
            }
            samples += buf.steps.len() as u64;
            lag += buf.steps.iter().map(|s| version.saturating_sub(s.policy_version)).sum::<u64>();
            if rollout.is_recurrent() {
                add_segments(&mut rollout, buf, gamma, lambda)?;
            } else {
                rollout.add_stream(&buf.steps, buf.last_value, &mut buf.carry, gamma, lambda)?;
            }
            buf.clear();
        }
        let behaviour = &self.behaviour;
        let find = |v: u64| behaviour.iter().find(|(k, _)| *k == v).map(|(_, p)| p);
        rollout.replay_states(&find, self.policy.device())?;
        self.done.clear();
        Ok((rollout, samples, lag as f64 / samples.max(1) as f64))
    }

    fn save(&self, adam: &Adam, p: &Progress) -> Result<()> {
        let state = State {
            version: p.version,
            steps: p.steps,
            updates: p.updates,
            episodes: p.episodes,
            config: self.config_toml.to_string(),
            rng: Some(self.rng.0),
            window: Some(self.window.clone()),
            epoch: self.epoch,
        };
        checkpoint::save(self.run_dir, &self.policy, adam, &state)
    }
}

/// Adds a recurrent stream's steps, one stream per part between the places
/// steps were dropped (each starts a sequence with the state its chunk
/// carried; each but the last bootstraps from the first dropped step's value).
fn add_segments(rollout: &mut Rollout, buf: &mut StreamBuf, gamma: f32, lambda: f32) -> Result<()> {
    let n = buf.steps.len();
    let mut bounds: Vec<(usize, usize, f32)> = Vec::new();
    let mut from = 0;
    for &(at, value) in &buf.breaks {
        if at > from && at <= n {
            bounds.push((from, at, value));
            from = at;
        }
    }
    if from < n {
        bounds.push((from, n, buf.last_value));
    }
    for (from, to, last_value) in bounds {
        let known: Vec<KnownState> = buf
            .chunk_states
            .iter()
            .filter(|k| (from..to).contains(&k.at))
            .map(|k| KnownState { at: k.at - from, h: k.h.clone(), c: k.c.clone() })
            .collect();
        rollout.add_recurrent_stream(&buf.steps[from..to], last_value, &mut buf.carry, gamma, lambda, &known)?;
    }
    Ok(())
}

/// Where a run's files go by default: `runs/<run>`.
pub fn default_run_dir(run: &RunId) -> PathBuf {
    PathBuf::from("runs").join(run.as_str())
}

#[cfg(test)]
mod tests {
    use super::*;
    use segdoom_proto::v1::{EnvSteps, RolloutChunk};

    const KEY: &str = "segdoom/r/rollout/a";

    fn chunk(actor: &str, sequence: u64, versions: &[u64], rollout_end: bool) -> Vec<u8> {
        let steps =
            versions.iter().map(|&v| Step { policy_version: v, vector_obs: vec![0.0; 4], ..Step::default() }).collect();
        RolloutChunk {
            actor_id: actor.into(),
            run_id: "r".into(),
            sequence,
            policy_version: versions.first().copied().unwrap_or(0),
            envs: vec![EnvSteps { env_index: 0, steps, ..EnvSteps::default() }],
            rollout_end,
            epoch: 1,
        }
        .encode_to_vec()
    }

    fn learner(config: &'static LearnerConfig, run_dir: &'static Path, state: &State) -> Learner<'static> {
        let spec: &'static NetworkSpec = Box::leak(Box::new(NetworkSpec::mlp(4, 2)));
        let run: &'static RunId = Box::leak(Box::new(RunId::new("r").unwrap()));
        let job = Job { config, config_toml: "", spec, run, run_dir, resume: false };
        Learner::new(&job, Policy::new(spec.clone(), tch::Device::Cpu, config.seed).unwrap(), state)
    }

    #[test]
    fn stale_samples_gaps_and_garbage_are_dropped_and_counted() {
        let nowhere = Path::new("/nonexistent");
        let sync: &'static LearnerConfig = Box::leak(Box::default());
        let mut l = learner(sync, nowhere, &State::default());
        let live: BTreeSet<String> = ["a".to_string(), "b".to_string()].into();
        assert_eq!(
            l.accept(KEY, Bytes::from_static(b"\x0f garbage"), 3, &live),
            0,
            "malformed: nothing to count, nothing kept"
        );
        assert_eq!(l.counts.rejected[&Reason::Malformed], 1);
        // Version 3 acts now: in sync mode only its samples are kept.
        assert_eq!(l.accept(KEY, chunk("a", 0, &[3, 3, 2], false), 3, &live), 1);
        assert_eq!(l.streams[&("a".to_string(), 0)].steps.len(), 2);
        // Sequence 1 never arrives: the partial rollout goes, never spliced.
        assert_eq!(l.accept(KEY, chunk("a", 2, &[3], true), 3, &live), 2);
        assert_eq!((l.counts.dropped_stale, l.counts.dropped_gap), (1, 2));
        // Sequence 1 again (a replay): only it goes, the stream stays.
        assert_eq!(l.accept(KEY, chunk("a", 1, &[3, 3], false), 3, &live), 2);
        assert_eq!(l.counts.dropped_replayed, 2);
        assert_eq!(l.streams[&("a".to_string(), 0)].steps.len(), 1);
        assert_eq!(l.streams[&("a".to_string(), 0)].steps.len(), 1);
        assert!(l.done.contains("a"));
        // Another run's chunk, and a chunk naming another actor than its key,
        // are refused whole.
        let mut other = segdoom_proto::decode::<RolloutChunk>(&chunk("b", 0, &[3, 3], false)).unwrap();
        other.run_id = "x".into();
        assert_eq!(l.accept("segdoom/r/rollout/b", other.encode_to_vec(), 3, &live), 0);
        assert_eq!(l.accept(KEY, chunk("b", 0, &[3], false), 3, &live), 0, "b's chunk on a's key");
        assert_eq!(l.accept("segdoom/r/rollout", chunk("a", 3, &[3], false), 3, &live), 0, "no actor in the key");
        assert_eq!(l.counts.rejected[&Reason::OtherRun], 1);
        assert_eq!(l.counts.rejected[&Reason::WrongActor], 2);
        assert_eq!(l.accept("segdoom/r/rollout/c", chunk("c", 0, &[3], true), 3, &live), 0, "c is not live");
        assert_eq!(l.counts.rejected[&Reason::NotLive], 1);
        // Acted with another learner's weights: dropped, the stream untouched.
        let mut dead = segdoom_proto::decode::<RolloutChunk>(&chunk("a", 3, &[3, 3], true)).unwrap();
        dead.epoch = 0;
        assert_eq!(l.accept(KEY, dead.encode_to_vec(), 3, &live), 2);
        assert_eq!(l.counts.dropped_epoch, 2);
        // A poisoned step is refused with its chunk and counted.
        let mut nan = segdoom_proto::decode::<RolloutChunk>(&chunk("a", 3, &[3], false)).unwrap();
        nan.envs[0].steps[0].reward = f32::NAN;
        assert_eq!(l.accept(KEY, nan.encode_to_vec(), 3, &live), 0);
        assert_eq!(l.counts.rejected[&Reason::NonFinite], 1);
        let (rollout, samples, lag) = l.rollout(3).unwrap();
        assert_eq!((rollout.len(), samples, lag), (1, 1, 0.0));

        let lagged: &'static LearnerConfig =
            Box::leak(Box::new(LearnerConfig { mode: Mode::Async, max_policy_lag: 1, ..LearnerConfig::default() }));
        let mut l = learner(lagged, nowhere, &State::default());
        let live: BTreeSet<String> = ["a".to_string()].into();
        assert_eq!(
            l.accept(KEY, chunk("a", 0, &[5, 4, 3, 6], false), 5, &live),
            2,
            "too old (3) and not yet published (6)"
        );
        assert!(!l.async_ready(&live), "2 of n_steps samples");
        let (_, samples, lag) = l.rollout(5).unwrap();
        assert_eq!((samples, lag), (2, 0.5));
    }

    /// Recurrent, async: a dropped step takes the rest of its env's chunk
    /// with it (their entering states are unknown), the stream resumes at
    /// the next chunk with its carried state, and each part trains as a
    /// stream of its own, replayed with its steps' own versions.
    #[test]
    fn recurrent_streams_resume_at_the_next_chunk_after_dropped_steps() {
        let config: &'static LearnerConfig =
            Box::leak(Box::new(LearnerConfig { mode: Mode::Async, max_policy_lag: 1, ..LearnerConfig::default() }));
        let spec: &'static NetworkSpec = Box::leak(Box::new(NetworkSpec::mlp(4, 2).with_lstm(3)));
        let run: &'static RunId = Box::leak(Box::new(RunId::new("r").unwrap()));
        let job = Job { config, config_toml: "", spec, run, run_dir: Path::new("/nonexistent"), resume: false };
        let state = State { version: 6, ..State::default() };
        let mut l = Learner::new(&job, Policy::new(spec.clone(), tch::Device::Cpu, 0).unwrap(), &state);
        assert_eq!(l.behaviour.iter().map(|(v, _)| *v).collect::<Vec<_>>(), [6]);
        let live: BTreeSet<String> = ["a".to_string()].into();
        let rchunk = |sequence: u64, versions: &[u64], h: f32| {
            let mut c = segdoom_proto::decode::<RolloutChunk>(&chunk("a", sequence, versions, false)).unwrap();
            for (i, s) in c.envs[0].steps.iter_mut().enumerate() {
                s.value = 10.0 * sequence as f32 + i as f32;
            }
            (c.envs[0].lstm_hidden, c.envs[0].lstm_cell) = (vec![h; 3], vec![-h; 3]);
            c.encode_to_vec()
        };
        assert_eq!(l.accept(KEY, rchunk(0, &[5, 6], 0.1), 6, &live), 0);
        // Version 7 is not published yet: it and the step after it go.
        assert_eq!(l.accept(KEY, rchunk(1, &[6, 7, 7], 0.2), 6, &live), 2);
        assert_eq!(l.accept(KEY, rchunk(2, &[6, 6], 0.3), 6, &live), 0);
        // Too old (4) at the chunk's start: the whole env's chunk goes.
        assert_eq!(l.accept(KEY, rchunk(3, &[4, 5], 0.4), 6, &live), 2);
        assert_eq!(l.counts.dropped_stale, 4);
        let buf = &l.streams[&("a".to_string(), 0)];
        assert_eq!(buf.steps.len(), 5);
        assert_eq!(buf.chunk_states.iter().map(|k| (k.at, k.h[0])).collect::<Vec<_>>(), [(0, 0.1), (2, 0.2), (3, 0.3)]);
        assert_eq!(buf.breaks, [(3, 11.0), (5, 30.0)], "the next kept step, and the value after the last kept one");
        // Version 5's weights are gone: its steps cannot be replayed.
        assert!(l.rollout(6).is_err());
        assert_eq!(l.accept(KEY, rchunk(4, &[5, 6], 0.5), 6, &live), 0);
        let old = Policy::new(spec.clone(), tch::Device::Cpu, 1).unwrap();
        l.behaviour.push_front((5, old));
        let (rollout, samples, _) = l.rollout(6).unwrap();
        assert_eq!((rollout.len(), samples), (2, 2));
        assert!(rollout.replay_error().is_finite());
        // Two parts of one stream: the second enters with its carried state.
        assert_eq!(l.accept(KEY, rchunk(5, &[6, 6, 7], 0.6), 6, &live), 1);
        assert_eq!(l.accept(KEY, rchunk(6, &[6, 6], 0.7), 6, &live), 0);
        let (mut rollout, _, _) = l.rollout(6).unwrap();
        assert_eq!(rollout.len(), 4);
        rollout.replay_states(&|_| None, tch::Device::Cpu).unwrap();
        let smb = rollout.sequence_minibatch(&[0, 1, 2, 3], tch::Device::Cpu, tch::Kind::Float).unwrap();
        assert_eq!(smb.n_seq, 2, "a sequence starts where steps were dropped");
        let h: Vec<f32> = Vec::try_from(smb.state.h.get(1)).unwrap();
        assert_eq!(h, [0.7; 3]);
        assert_eq!(rollout.returns.len(), 4);
        // The GAE of the first part bootstraps from the first dropped step's value (52).
        let want = 0.99 * 52.0;
        assert!((rollout.returns[1] - want).abs() < 1e-3, "{}", rollout.returns[1]);
        // Versions kept: the current one and max_policy_lag before it.
        l.keep_behaviour(7);
        l.keep_behaviour(8);
        assert_eq!(l.behaviour.iter().map(|(v, _)| *v).collect::<Vec<_>>(), [7, 8]);
    }

    /// Sync with three actors: one delivers, one is late, one dies mid-way.
    /// Nothing of an incomplete rollout trains, and nobody waits forever.
    #[test]
    fn sync_updates_go_on_without_late_and_dead_actors() {
        let config: &'static LearnerConfig =
            Box::leak(Box::new(LearnerConfig { min_actors: 1, ..LearnerConfig::default() }));
        let mut l = learner(config, Path::new("/nonexistent"), &State::default());
        let all: BTreeSet<String> = ["a", "b", "c"].map(String::from).into();
        let on = |actor: &str| format!("segdoom/r/rollout/{actor}");
        assert_eq!(l.accept(&on("a"), chunk("a", 0, &[3, 3], true), 3, &all), 0);
        assert_eq!(l.accept(&on("b"), chunk("b", 0, &[3], false), 3, &all), 0);
        assert_eq!(l.accept(&on("c"), chunk("c", 0, &[3, 3, 3], false), 3, &all), 0);
        assert_eq!(l.sync_ready(&all, false), (false, 0), "b and c are still collecting");
        // c dies: its partial rollout goes, a and b remain.
        let live: BTreeSet<String> = ["a", "b"].map(String::from).into();
        assert_eq!(l.drop_gone(&live), 3);
        assert_eq!(l.counts.dropped_left, 3);
        assert_eq!(l.sync_ready(&live, false), (false, 0));
        // The deadline: b's partial rollout goes, a's trains.
        assert_eq!(l.sync_ready(&live, true), (true, 1));
        assert_eq!(l.counts.dropped_late, 1);
        let (rollout, samples, _) = l.rollout(3).unwrap();
        assert_eq!((rollout.len(), samples), (2, 2), "only a's complete rollout");
        // b's end of the old rollout comes late: stale, and not done for v4.
        assert_eq!(l.accept(&on("b"), chunk("b", 1, &[3], true), 4, &live), 1);
        assert!(!l.done.contains("b"));
        // With min_actors 2, one delivered rollout is not enough even late.
        let two: &'static LearnerConfig =
            Box::leak(Box::new(LearnerConfig { min_actors: 2, ..LearnerConfig::default() }));
        let mut l = learner(two, Path::new("/nonexistent"), &State::default());
        assert_eq!(l.accept(&on("a"), chunk("a", 0, &[3], true), 3, &live), 0);
        assert_eq!(l.sync_ready(&live, true), (false, 0));
        assert_eq!(rollout_timeout(two, None), Duration::from_secs(600));
        assert_eq!(rollout_timeout(two, Some(Duration::from_secs(30))), Duration::from_secs(120));
        assert_eq!(rollout_timeout(two, Some(Duration::from_secs(1))), Duration::from_secs(60));
    }

    /// The recorded stream of rollout `k` (acted on by version `k + 1`).
    fn recorded(k: u64, n_steps: u32, epoch: u64) -> Vec<u8> {
        let mut rng = SplitMix64(k);
        let mut unit = move || (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        let steps = (0..n_steps)
            .map(|t| Step {
                vector_obs: (0..4).map(|_| unit() * 2.0 - 1.0).collect(),
                action: u32::from(unit() < 0.5),
                reward: unit(),
                log_prob: -0.69,
                value: unit() - 0.5,
                terminated: t == n_steps / 2,
                episode_start: t == 0 || t == n_steps / 2 + 1,
                policy_version: k + 1,
                ..Step::default()
            })
            .collect();
        RolloutChunk {
            actor_id: "a".into(),
            run_id: "r".into(),
            sequence: k,
            policy_version: k + 1,
            envs: vec![EnvSteps { env_index: 0, steps, last_value: 0.25, ..EnvSteps::default() }],
            rollout_end: true,
            epoch,
        }
        .encode_to_vec()
    }

    fn progress_of(s: &State) -> Progress {
        Progress { version: s.version, steps: s.steps, updates: s.updates, episodes: s.episodes, ..Progress::default() }
    }

    /// N updates, a checkpoint, a new learner resuming from it and N more
    /// updates give the weights of 2N updates in one go, bit for bit.
    #[test]
    fn a_resumed_learner_trains_bit_for_bit_as_an_uninterrupted_one() {
        let config: &'static LearnerConfig = Box::leak(Box::new(LearnerConfig {
            ppo: PpoConfig { n_steps: 32, batch_size: 8, n_epochs: 2, ..PpoConfig::default() },
            seed: 5,
            ..LearnerConfig::default()
        }));
        let n = 3;
        let dev = tch::Device::Cpu;
        let train = |l: &mut Learner<'_>, adam: &mut Adam, p: &mut Progress, rollouts: std::ops::Range<u64>| {
            for k in rollouts {
                let live = ["a".to_string()].into();
                assert_eq!(l.accept(KEY, recorded(k, config.ppo.n_steps, l.epoch), p.version, &live), 0);
                l.window.push(&EpisodeSummary { total_reward: k as f32, length: 9, ..EpisodeSummary::default() });
                assert!(l.train(adam, p, dev).unwrap());
            }
        };
        let first = State { version: 1, ..State::default() };
        let tmp = tempfile::tempdir().unwrap();
        let dir: &'static Path = Box::leak(tmp.path().to_path_buf().into_boxed_path());

        let mut whole = learner(config, dir, &first);
        let (mut adam, mut p) = (Adam::new(config.ppo.learning_rate), progress_of(&first));
        train(&mut whole, &mut adam, &mut p, 0..2 * n);

        let mut before = learner(config, dir, &first);
        let (mut adam, mut q) = (Adam::new(config.ppo.learning_rate), progress_of(&first));
        train(&mut before, &mut adam, &mut q, 0..n);
        before.save(&adam, &q).unwrap();
        let (policy, mut adam, state) = checkpoint::load(dir, dev).unwrap();
        let mut after = learner(config, dir, &state);
        assert_eq!((before.epoch, after.epoch), (1, 2), "every start is a new epoch");
        after.policy = policy;
        let mut q = progress_of(&state);
        train(&mut after, &mut adam, &mut q, n..2 * n);

        assert_eq!((q.version, q.updates, q.steps), (p.version, p.updates, p.steps));
        assert_eq!(after.window, whole.window, "the episode window survives");
        assert_eq!(after.rng.0, whole.rng.0);
        let theirs = whole.policy.var_store().variables();
        for (k, v) in after.policy.var_store().variables() {
            assert!(v.equal(&theirs[&k]), "{k} differs after resuming");
        }
    }
}
