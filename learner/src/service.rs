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

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prost::Message;
use segdoom_common::keys::{self, ComponentId, ComponentKind, RunId};
use segdoom_common::presence::{Latest, Presence};
use segdoom_common::shutdown::Shutdown;
use segdoom_policy::{NetworkSpec, Policy, Precision, SplitMix64};
use segdoom_proto::v1::{ComponentStats, EpisodeSummary, RolloutChunk, Step};
use serde::{Deserialize, Serialize};
use zenoh::Wait;

use crate::buffer::{Carry, Rollout};
use crate::checkpoint::{self, State};
use crate::metrics::Metrics;
pub use crate::metrics::{EpisodeMeans, Progress};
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
    /// Actors to wait for before the first update.
    pub min_actors: u32,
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
            mode: Mode::Sync,
            torch_threads: None,
            max_policy_lag: 1,
            precision: Precision::F32,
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
}

/// Episodes' returns for `rollout/ep_rew_mean` (SB3 keeps the last 100).
#[derive(Default)]
struct EpisodeWindow {
    returns: VecDeque<f64>,
    lengths: VecDeque<f64>,
    frags: VecDeque<f64>,
    seen: u64,
}

impl EpisodeWindow {
    fn push(&mut self, e: &EpisodeSummary) {
        for (q, v) in [
            (&mut self.returns, f64::from(e.total_reward)),
            (&mut self.lengths, f64::from(e.length)),
            (&mut self.frags, f64::from(e.frags)),
        ] {
            q.push_back(v);
            if q.len() > 100 {
                q.pop_front();
            }
        }
        self.seen += 1;
    }

    fn mean(q: &VecDeque<f64>) -> Option<f64> {
        (!q.is_empty()).then(|| q.iter().sum::<f64>() / q.len() as f64)
    }

    fn means(&self) -> EpisodeMeans {
        EpisodeMeans {
            reward: Self::mean(&self.returns),
            length: Self::mean(&self.lengths),
            frags: Self::mean(&self.frags),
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
    let (chunk_tx, chunks): (_, Receiver<Vec<u8>>) = channel();
    let _rollouts = session
        .declare_subscriber(keys::rollout_all(run).map_err(bus_err)?)
        .callback(move |s| {
            let _ = chunk_tx.send(s.payload().to_bytes().into_owned());
        })
        .wait()
        .map_err(bus_err)?;
    let (ep_tx, episodes): (_, Receiver<Vec<u8>>) = channel();
    let _episodes = session
        .declare_subscriber(keys::episode_all(run).map_err(bus_err)?)
        .callback(move |s| {
            let _ = ep_tx.send(s.payload().to_bytes().into_owned());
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
    let mut learner = Learner {
        config,
        config_toml,
        spec,
        run,
        run_dir,
        policy,
        rng: SplitMix64(config.seed ^ 0x5eed_1ea2_0000_0000 ^ state.updates),
        streams: BTreeMap::new(),
        next_sequence: HashMap::new(),
        done: BTreeSet::new(),
        window: EpisodeWindow { seen: state.episodes, ..EpisodeWindow::default() },
    };
    let publish = |policy: &Policy, version: u64| -> Result<()> {
        let bytes = policy.to_weights_message(run.as_str(), version).map_err(|e| Error::Config(e.to_string()))?;
        weights.put(bytes).map_err(bus_err)
    };
    publish(&learner.policy, progress.version)?;
    let presence = claim.go_live().map_err(bus_err)?;
    tracing::info!(version = progress.version, "published the initial weights; waiting for rollouts");
    let started = Instant::now();
    let steps_at_start = progress.steps;
    let mut last_wait_log = Instant::now();
    let mut last_stats: Option<Instant> = None;
    let mut samples_per_second = 0.0;
    while !shutdown.is_triggered() && progress.steps < config.ppo.total_steps {
        if last_stats.is_none_or(|t| t.elapsed() >= STATS_INTERVAL) {
            last_stats = Some(Instant::now());
            let live = alive.lock().unwrap_or_else(std::sync::PoisonError::into_inner).len();
            presence.publish_stats(stats_message(&id, &progress, samples_per_second, live)).map_err(bus_err)?;
        }
        for bytes in episodes.try_iter() {
            if let Ok(e) = segdoom_proto::decode::<EpisodeSummary>(&bytes) {
                learner.window.push(&e);
                metrics.episodes.record(progress.steps, &e)?;
            }
        }
        match chunks.recv_timeout(Duration::from_millis(50)) {
            Ok(bytes) => progress.dropped_samples += learner.accept(&bytes, progress.version),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        }
        let live = alive.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
        // Data of actors that left is dropped: their rollout will not finish.
        let gone: Vec<String> = learner.done.iter().filter(|a| !live.contains(*a)).cloned().collect();
        for a in gone {
            progress.dropped_samples += learner.drop_actor(&a);
        }
        let enough = live.len() >= config.min_actors.max(1) as usize;
        let ready = enough
            && match config.mode {
                Mode::Sync => live.iter().all(|a| learner.done.contains(a)),
                Mode::Async => learner.async_ready(&live),
            };
        if !ready {
            if last_wait_log.elapsed() > Duration::from_secs(30) {
                last_wait_log = Instant::now();
                tracing::info!(actors = live.len(), finished = learner.done.len(), "waiting for rollouts");
            }
            continue;
        }
        let (rollout, samples, lag) = learner.rollout(progress.version)?;
        progress.policy_lag = lag;
        let stats = update(
            &learner.policy,
            &mut adam,
            &rollout,
            &config.ppo,
            progress.steps,
            &mut learner.rng,
            dev,
            Decoding::for_device(dev),
        )?;
        progress.steps += samples;
        progress.updates += 1;
        progress.version += 1;
        progress.memory = rollout.memory();
        progress.last_update = stats;
        progress.episodes = learner.window.seen;
        let means = learner.window.means();
        progress.ep_rew_mean = means.reward;
        publish(&learner.policy, progress.version)?;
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
    presence.publish_stats(stats_message(&id, &progress, samples_per_second, 0)).map_err(bus_err)?;
    tracing::info!(version = progress.version, steps = progress.steps, dir = %checkpoint::dir(run_dir).display(), "learner stopped; checkpoint written");
    Ok(progress)
}

/// How often the learner's stats go out while it waits between updates.
const STATS_INTERVAL: Duration = Duration::from_secs(2);

/// The learner's `ComponentStats`: what `segdoom status` and `segdoom
/// train`'s progress bar show.
fn stats_message(id: &ComponentId, p: &Progress, samples_per_second: f64, live_actors: usize) -> Vec<u8> {
    let mut values = vec![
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
    ComponentStats::now(id.as_str(), ComponentKind::Learner.as_str(), &values).encode_to_vec()
}

struct Learner<'a> {
    config: &'a LearnerConfig,
    config_toml: &'a str,
    spec: &'a NetworkSpec,
    run: &'a RunId,
    run_dir: &'a Path,
    policy: Policy,
    rng: SplitMix64,
    /// (actor, env) -> this rollout's steps.
    streams: BTreeMap<(String, u32), StreamBuf>,
    next_sequence: HashMap<String, u64>,
    /// Actors whose rollout for the current version is complete.
    done: BTreeSet<String>,
    window: EpisodeWindow,
}

impl Learner<'_> {
    /// Takes a chunk in; returns the samples it had to drop.
    fn accept(&mut self, bytes: &[u8], version: u64) -> u64 {
        let chunk = match segdoom_proto::decode::<RolloutChunk>(bytes) {
            Ok(c) => c,
            Err(e) => {
                tracing::warn!(error = %e, "dropped a malformed RolloutChunk");
                return 0;
            }
        };
        let samples: u64 = chunk.envs.iter().map(|e| e.steps.len() as u64).sum();
        if chunk.run_id != self.run.as_str() {
            tracing::warn!(run = chunk.run_id, "dropped a chunk of another run");
            return samples;
        }
        let actor = chunk.actor_id.clone();
        let mut dropped = 0;
        if let Some(&want) = self.next_sequence.get(&actor)
            && chunk.sequence != want
        {
            tracing::warn!(actor, got = chunk.sequence, want, "sequence gap: dropping the actor's partial rollout");
            dropped += self.drop_actor(&actor);
        }
        self.next_sequence.insert(actor.clone(), chunk.sequence + 1);
        for env in chunk.envs {
            let buf = self.streams.entry((actor.clone(), env.env_index)).or_default();
            for s in env.steps {
                // Sync: only samples of the current policy; async: those at
                // most max_policy_lag versions old.
                let fresh = match self.config.mode {
                    Mode::Sync => s.policy_version == version,
                    Mode::Async => {
                        s.policy_version <= version && version - s.policy_version <= self.config.max_policy_lag
                    }
                };
                if fresh {
                    buf.steps.push(s);
                } else {
                    dropped += 1;
                }
            }
            buf.last_value = env.last_value;
        }
        if dropped > 0 {
            tracing::debug!(actor, dropped, version, "dropped samples of another policy version");
        }
        if chunk.rollout_end {
            self.done.insert(actor);
        }
        dropped
    }

    fn drop_actor(&mut self, actor: &str) -> u64 {
        let mut n = 0;
        for ((a, _), buf) in self.streams.iter_mut() {
            if a == actor {
                n += buf.steps.len() as u64;
                buf.steps.clear();
                // The stream no longer continues: SS(k) starts afresh.
                buf.carry = Carry::default();
            }
        }
        self.done.remove(actor);
        n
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
                continue;
            }
            samples += buf.steps.len() as u64;
            lag += buf.steps.iter().map(|s| version.saturating_sub(s.policy_version)).sum::<u64>();
            rollout.add_stream(&buf.steps, buf.last_value, &mut buf.carry, gamma, lambda)?;
            buf.steps.clear();
        }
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
        };
        checkpoint::save(self.run_dir, &self.policy, adam, &state)
    }
}

/// Where a run's files go by default: `runs/<run>`.
pub fn default_run_dir(run: &RunId) -> PathBuf {
    PathBuf::from("runs").join(run.as_str())
}

#[cfg(test)]
mod tests {
    use super::*;
    use segdoom_proto::v1::EnvSteps;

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
        }
        .encode_to_vec()
    }

    #[test]
    fn stale_samples_gaps_and_garbage_are_dropped_and_counted() {
        let spec = NetworkSpec::mlp(4, 2);
        let run = RunId::new("r").unwrap();
        let dir = std::path::PathBuf::from("/nonexistent");
        let make = |config: &'static LearnerConfig| Learner {
            config,
            config_toml: "",
            spec: Box::leak(Box::new(spec.clone())),
            run: Box::leak(Box::new(run.clone())),
            run_dir: Box::leak(Box::new(dir.clone())),
            policy: Policy::new(spec.clone(), tch::Device::Cpu, 0).unwrap(),
            rng: SplitMix64(0),
            streams: BTreeMap::new(),
            next_sequence: HashMap::new(),
            done: BTreeSet::new(),
            window: EpisodeWindow::default(),
        };
        let sync: &'static LearnerConfig = Box::leak(Box::default());
        let mut l = make(sync);
        assert_eq!(l.accept(b"\x0f garbage", 3), 0, "malformed: nothing to count, nothing kept");
        // Version 3 acts now: in sync mode only its samples are kept.
        assert_eq!(l.accept(&chunk("a", 0, &[3, 3, 2], false), 3), 1);
        assert_eq!(l.streams[&("a".to_string(), 0)].steps.len(), 2);
        // Sequence 1 never arrives: the partial rollout goes, never spliced.
        assert_eq!(l.accept(&chunk("a", 2, &[3], true), 3), 2);
        assert_eq!(l.streams[&("a".to_string(), 0)].steps.len(), 1);
        assert!(l.done.contains("a"));
        // Another run's chunk is dropped whole.
        let mut other = segdoom_proto::decode::<RolloutChunk>(&chunk("b", 0, &[3, 3], false)).unwrap();
        other.run_id = "x".into();
        assert_eq!(l.accept(&other.encode_to_vec(), 3), 2);
        let (rollout, samples, lag) = l.rollout(3).unwrap();
        assert_eq!((rollout.len(), samples, lag), (1, 1, 0.0));

        let lagged: &'static LearnerConfig =
            Box::leak(Box::new(LearnerConfig { mode: Mode::Async, max_policy_lag: 1, ..LearnerConfig::default() }));
        let mut l = make(lagged);
        assert_eq!(l.accept(&chunk("a", 0, &[5, 4, 3, 6], false), 5), 2, "too old (3) and not yet published (6)");
        let live: BTreeSet<String> = ["a".to_string()].into();
        assert!(!l.async_ready(&live), "2 of n_steps samples");
        let (_, samples, lag) = l.rollout(5).unwrap();
        assert_eq!((samples, lag), (2, 0.5));
    }
}
