//! The actor process: `k` environments, one batched policy, rollouts and
//! episode summaries out on the bus, weights in.
//!
//! Every step the policy acts on all environments' observations at once and
//! the environments step in parallel. Every `chunk_steps` steps the actor
//! publishes a `RolloutChunk` on `segdoom/<run>/rollout/<id>` (lossless:
//! `CongestionControl::Block`; consecutive sequence numbers from 0). Finished
//! episodes go to `segdoom/<run>/episode/<id>`, counters to
//! `segdoom/<run>/stats/<id>`. Weights arrive on `segdoom/<run>/weights`,
//! only the newest kept; at start the actor asks
//! `segdoom/<run>/weights/latest`, so it catches up when it joins late.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prost::Message;
use segdoom_common::config::Validate;
use segdoom_common::keys::{self, ComponentId, ComponentKind, RunId};
use segdoom_common::shutdown::Shutdown;
use segdoom_proto::v1::{ComponentStats, EnvSteps, EpisodeSummary, PolicyWeights, RolloutChunk, Step, WeaponShare};
use serde::Deserialize;
use zenoh::Wait;
use zenoh::qos::CongestionControl;

use crate::acting::{Acting, PolicyKind};
use crate::env::{EnvConfig, EnvObs, EpisodeStats};
use crate::vec_env::{Outcome, VecEnv};
use crate::{Error, Result};

/// An actor's configuration (`segdoom actor --config FILE.toml`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// The run this actor works for: its keys are `segdoom/<run>/...`.
    pub run: String,
    /// This actor's id in its keys; default `actor-<pid>`.
    pub id: Option<String>,
    /// Environments stepped by this process (thesis: 4 per PPO rollout).
    pub envs: u32,
    /// Steps per environment in each published `RolloutChunk`.
    pub chunk_steps: u32,
    /// Seeds the environments (env i gets seed + i), the random policy and
    /// the initial network.
    pub seed: u64,
    /// `network` (weights from the learner) or `random`.
    pub policy: PolicyKind,
    /// Take the most likely action instead of sampling (evaluation runs).
    pub deterministic: bool,
    /// Inference device: `cpu`, `cuda`, `cuda:N` or `auto`.
    pub device: String,
    /// How long to wait at start for the latest weights, in milliseconds.
    pub weights_query_ms: u64,
    /// Attempts to restart a failed environment before the actor gives up.
    pub max_restarts: u32,
    /// Seconds between `ComponentStats` messages.
    pub stats_interval_s: f64,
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
            seed: 0,
            policy: PolicyKind::Network,
            deterministic: false,
            device: "cpu".into(),
            weights_query_ms: 2000,
            max_restarts: 3,
            stats_interval_s: 5.0,
            env: EnvConfig::default(),
        }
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
        if self.chunk_steps == 0 {
            return Err(ConfigValue { field: "chunk_steps", message: "must be at least 1".into() });
        }
        if !self.stats_interval_s.is_finite() || self.stats_interval_s <= 0.0 {
            return Err(ConfigValue { field: "stats_interval_s", message: "must be positive".into() });
        }
        self.env.validate().map_err(|e| ConfigValue { field: "env", message: e.to_string() })
    }
}

impl ActorConfig {
    /// The id this actor uses in its keys.
    pub fn component_id(&self) -> Result<ComponentId> {
        let id = self.id.clone().unwrap_or_else(|| format!("actor-{}", std::process::id()));
        ComponentId::new(id).map_err(bus_err)
    }
}

/// What an actor did, returned when it stops.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActorReport {
    /// Agent steps per environment.
    pub steps_per_env: u64,
    /// Agent steps over all environments.
    pub steps: u64,
    /// Seconds spent stepping (from the first action to the stop).
    pub seconds: f64,
    /// Episodes finished.
    pub episodes: u64,
    /// Chunks published.
    pub chunks: u64,
    /// Bytes of encoded `RolloutChunk`s published.
    pub rollout_bytes: u64,
    /// Environments restarted after a failure.
    pub restarts: u64,
    /// Episodes lost to those failures.
    pub episodes_dropped: u64,
    /// Weights messages rejected.
    pub weights_rejected: u64,
    /// The policy version acting at the end.
    pub policy_version: u64,
}

impl ActorReport {
    /// Agent steps per second over all environments.
    pub fn steps_per_second(&self) -> f64 {
        if self.seconds > 0.0 { self.steps as f64 / self.seconds } else { 0.0 }
    }
}

fn bus_err(e: impl std::fmt::Display) -> Error {
    Error::Bus(e.to_string())
}

/// The newest weights message not yet looked at.
#[derive(Debug, Clone, Default)]
struct WeightsSlot(Arc<Mutex<Option<Vec<u8>>>>);

impl WeightsSlot {
    fn put(&self, bytes: Vec<u8>) {
        *self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(bytes);
    }

    fn take(&self) -> Option<Vec<u8>> {
        self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take()
    }
}

/// Per-environment state of the chunk being filled.
#[derive(Default)]
struct Pending {
    steps: Vec<Step>,
    /// The next step starts a trajectory.
    episode_start: bool,
}

/// Runs an actor until `--steps` (`max_steps` per environment) or shutdown.
/// Blocking: call it from a thread of its own (it uses zenoh's sync API).
pub fn run(
    config: &ActorConfig,
    session: &zenoh::Session,
    max_steps: Option<u64>,
    shutdown: &Shutdown,
) -> Result<ActorReport> {
    config.validate().map_err(|e| Error::Config(e.to_string()))?;
    let run = RunId::new(config.run.clone()).map_err(bus_err)?;
    let id = config.component_id()?;

    let _token = session
        .liveliness()
        .declare_token(keys::alive(&run, ComponentKind::Actor, &id).map_err(bus_err)?)
        .wait()
        .map_err(bus_err)?;
    let rollouts = session
        .declare_publisher(keys::rollout(&run, &id).map_err(bus_err)?)
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(bus_err)?;
    let episodes = session.declare_publisher(keys::episode(&run, &id).map_err(bus_err)?).wait().map_err(bus_err)?;
    let stats = session.declare_publisher(keys::stats(&run, &id).map_err(bus_err)?).wait().map_err(bus_err)?;

    let slot = WeightsSlot::default();
    let inbox = slot.clone();
    let _weights = session
        .declare_subscriber(keys::weights(&run).map_err(bus_err)?)
        .callback(move |sample| inbox.put(sample.payload().to_bytes().into_owned()))
        .wait()
        .map_err(bus_err)?;

    tracing::info!(actor = %id, run = %run, envs = config.envs, "starting environments");
    let (mut envs, mut obs) = VecEnv::start(&config.env, config.envs as usize, config.seed, config.max_restarts)?;
    let spec = envs.spec().clone();
    let mut acting = Acting::new(config.policy, &spec, &config.device, config.seed, config.deterministic)?;
    let mut report = ActorReport::default();
    if config.policy == PolicyKind::Network {
        tracing::info!(
            seed = config.seed,
            "acting with the seeded initial network (policy version 0) until weights arrive"
        );
        if let Some(latest) = query_latest(session, &run, Duration::from_millis(config.weights_query_ms))? {
            slot.put(latest);
        }
    } else {
        tracing::info!("acting with uniformly random actions");
    }

    let mut pending: Vec<Pending> =
        (0..envs.len()).map(|_| Pending { steps: Vec::new(), episode_start: true }).collect();
    let mut sequence = 0u64;
    let mut episode_index = vec![0u64; envs.len()];
    let started = Instant::now();
    let mut last_stats = Instant::now();
    let mut chunk_version = acting.version();

    while !shutdown.is_triggered() && max_steps.is_none_or(|m| report.steps_per_env < m) {
        if let Some(bytes) = slot.take() {
            match acting.apply(run.as_str(), &bytes) {
                Ok(v) if config.policy == PolicyKind::Network => tracing::info!(version = v, "new policy weights"),
                Ok(_) => {}
                Err(e) => {
                    report.weights_rejected += 1;
                    tracing::warn!(error = %e, "ignored a PolicyWeights message");
                }
            }
        }
        let version = acting.version();
        let refs: Vec<&EnvObs> = obs.iter().collect();
        let choices = acting.act(&refs)?;
        let actions: Vec<usize> = choices.iter().map(|c| c.action).collect();
        let outcomes = envs.step(&actions)?;
        // Truncated episodes whose final observation exists: (env, obs).
        let mut finals: Vec<(usize, EnvObs)> = Vec::new();
        for (i, (outcome, choice)) in outcomes.into_iter().zip(&choices).enumerate() {
            let p = &mut pending[i];
            match outcome {
                Outcome::Stepped(s) => {
                    let acted_on = std::mem::replace(&mut obs[i], s.next);
                    p.steps.push(Step {
                        frames: acted_on.frames,
                        vector_obs: acted_on.vector,
                        action: choice.action as u32,
                        reward: s.reward as f32,
                        terminated: s.terminated,
                        truncated: s.truncated,
                        log_prob: choice.log_prob,
                        value: choice.value,
                        game_variables: s.vars,
                        policy_version: version,
                        episode_start: std::mem::take(&mut p.episode_start),
                        // Without a final observation, the value of the last one.
                        bootstrap_value: if s.truncated { choice.value } else { 0.0 },
                    });
                    if let Some(f) = s.final_obs.filter(|_| s.truncated) {
                        finals.push((i, f));
                    }
                    if let Some(ended) = s.ended {
                        p.episode_start = true;
                        report.episodes += 1;
                        let summary = summary(&run, &id, i, episode_index[i], &ended, version);
                        episode_index[i] += 1;
                        episodes.put(summary.encode_to_vec()).wait().map_err(bus_err)?;
                    }
                }
                Outcome::Restarted { error, obs: first } => {
                    tracing::warn!(env = i, %error, "environment failed and was restarted; its episode is dropped");
                    report.restarts += 1;
                    report.episodes_dropped += 1;
                    episode_index[i] += 1;
                    // Drop this chunk's steps of the broken episode; steps of
                    // it already published end without a successor, which the
                    // next step's episode_start tells the learner.
                    let keep = p.steps.iter().rposition(|s| s.episode_start).unwrap_or(0);
                    p.steps.truncate(keep);
                    p.episode_start = true;
                    obs[i] = first;
                }
            }
        }
        if !finals.is_empty() {
            let refs: Vec<&EnvObs> = finals.iter().map(|(_, o)| o).collect();
            for ((i, _), v) in finals.iter().zip(acting.values(&refs)?) {
                if let Some(last) = pending[*i].steps.last_mut() {
                    last.bootstrap_value = v;
                }
            }
        }
        report.steps_per_env += 1;
        report.steps += envs.len() as u64;
        if report.steps_per_env.is_multiple_of(u64::from(config.chunk_steps)) {
            publish_chunk(
                &rollouts,
                &run,
                &id,
                &acting,
                &obs,
                &mut pending,
                &mut sequence,
                chunk_version,
                &mut report,
            )?;
            chunk_version = acting.version();
        }
        if last_stats.elapsed().as_secs_f64() >= config.stats_interval_s {
            last_stats = Instant::now();
            report.seconds = started.elapsed().as_secs_f64();
            report.policy_version = acting.version();
            stats.put(component_stats(&id, &report).encode_to_vec()).wait().map_err(bus_err)?;
            tracing::info!(
                steps = report.steps,
                steps_per_second = format!("{:.0}", report.steps_per_second()),
                episodes = report.episodes,
                chunks = report.chunks,
                policy_version = report.policy_version,
                "acting"
            );
        }
    }
    report.seconds = started.elapsed().as_secs_f64();
    if pending.iter().any(|p| !p.steps.is_empty()) {
        publish_chunk(&rollouts, &run, &id, &acting, &obs, &mut pending, &mut sequence, chunk_version, &mut report)?;
    }
    report.policy_version = acting.version();
    stats.put(component_stats(&id, &report).encode_to_vec()).wait().map_err(bus_err)?;
    drop(envs);
    tracing::info!(
        steps = report.steps,
        steps_per_second = format!("{:.0}", report.steps_per_second()),
        episodes = report.episodes,
        chunks = report.chunks,
        "actor stopped"
    );
    Ok(report)
}

#[allow(clippy::too_many_arguments)]
fn publish_chunk(
    publisher: &zenoh::pubsub::Publisher<'_>,
    run: &RunId,
    id: &ComponentId,
    acting: &Acting,
    obs: &[EnvObs],
    pending: &mut [Pending],
    sequence: &mut u64,
    version: u64,
    report: &mut ActorReport,
) -> Result<()> {
    let refs: Vec<&EnvObs> = obs.iter().collect();
    let last_values = acting.values(&refs)?;
    let envs = pending
        .iter_mut()
        .zip(obs)
        .zip(last_values)
        .enumerate()
        .map(|(i, ((p, o), last_value))| EnvSteps {
            env_index: i as u32,
            steps: std::mem::take(&mut p.steps),
            last_value,
            last_frames: o.frames.clone(),
            last_vector_obs: o.vector.clone(),
        })
        .collect();
    let chunk = RolloutChunk {
        actor_id: id.to_string(),
        run_id: run.to_string(),
        sequence: *sequence,
        policy_version: version,
        envs,
    };
    let bytes = chunk.encode_to_vec();
    report.rollout_bytes += bytes.len() as u64;
    report.chunks += 1;
    *sequence += 1;
    publisher.put(bytes).wait().map_err(bus_err)
}

fn summary(run: &RunId, id: &ComponentId, env: usize, episode: u64, e: &EpisodeStats, version: u64) -> EpisodeSummary {
    let total: u32 = e.weapon_steps.values().sum();
    EpisodeSummary {
        actor_id: id.to_string(),
        run_id: run.to_string(),
        env_index: env as u32,
        episode,
        frags: e.frags as f32,
        deaths: e.deaths as f32,
        damage: e.damage as f32,
        total_reward: e.total_reward as f32,
        length: e.length,
        steps_per_second: if e.seconds > 0.0 { (f64::from(e.length) / e.seconds) as f32 } else { 0.0 },
        weapons: e
            .weapon_steps
            .iter()
            .map(|(&weapon, &n)| WeaponShare { weapon, share: n as f32 / total.max(1) as f32 })
            .collect(),
        policy_version: version,
        online_miou: None,
    }
}

fn component_stats(id: &ComponentId, r: &ActorReport) -> ComponentStats {
    let values = [
        ("steps", r.steps as f64),
        ("steps_per_second", r.steps_per_second()),
        ("episodes", r.episodes as f64),
        ("chunks", r.chunks as f64),
        ("rollout_bytes", r.rollout_bytes as f64),
        ("engine_restarts", r.restarts as f64),
        ("episodes_dropped", r.episodes_dropped as f64),
        ("weights_rejected", r.weights_rejected as f64),
        ("policy_version", r.policy_version as f64),
    ];
    ComponentStats {
        component_id: id.to_string(),
        kind: ComponentKind::Actor.as_str().into(),
        timestamp_ns: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64),
        values: values.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
        latencies_ms: Default::default(),
    }
}

/// Asks `segdoom/<run>/weights/latest`; returns the newest reply's bytes.
fn query_latest(session: &zenoh::Session, run: &RunId, timeout: Duration) -> Result<Option<Vec<u8>>> {
    let replies = session.get(keys::weights_latest(run).map_err(bus_err)?).timeout(timeout).wait().map_err(bus_err)?;
    let mut best: Option<(u64, Vec<u8>)> = None;
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        let bytes = sample.payload().to_bytes().into_owned();
        // Undecodable replies are still offered, so the rejection is logged.
        let version = segdoom_proto::decode::<PolicyWeights>(&bytes).map_or(0, |w| w.version);
        if best.as_ref().is_none_or(|(v, _)| version >= *v) {
            best = Some((version, bytes));
        }
    }
    match &best {
        Some((v, _)) => tracing::info!(version = v, "the learner has weights: catching up"),
        None => tracing::info!("no learner answered weights/latest; waiting for weights on the bus"),
    }
    Ok(best.map(|(_, b)| b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use segdoom_common::config::parse_toml;
    use std::path::Path;

    #[test]
    fn the_example_config_is_valid() {
        let text = include_str!("../../deploy/actor-map1.toml");
        // Parsed only: its map paths are relative to the repository root.
        let c: ActorConfig = toml::from_str(text).unwrap();
        let EnvConfig::Doom(d) = &c.env else { panic!("doom") };
        // Its comments say these are the defaults.
        assert_eq!(
            ActorConfig { run: "default".into(), env: EnvConfig::default(), ..c.clone() },
            ActorConfig::default()
        );
        assert_eq!(
            crate::game::GameConfig { wad: None, bots_cfg: None, ..d.game.clone() },
            crate::game::GameConfig::default()
        );
    }

    #[test]
    fn configs_parse_strictly_with_thesis_defaults() {
        let p = Path::new("actor.toml");
        let doom = parse_toml::<ActorConfig>(
            p,
            r#"
            run = "map1"
            envs = 2
            [env]
            kind = "doom"
            representation = "ss_stack"
            [env.game]
            map = "MAP01"
            [env.reward]
            thesis_compat = true
            "#,
        )
        .unwrap();
        let EnvConfig::Doom(d) = &doom.env else { panic!("doom") };
        assert_eq!(
            (d.representation, d.stack, d.game.frame_skip, d.game.bots),
            (segdoom_policy::Representation::SsStack, 4, 4, 8)
        );
        assert!(d.reward.thesis_compat);
        let gym = parse_toml::<ActorConfig>(p, "[env]\nkind = \"gym\"\nid = \"CartPole-v1\"").unwrap();
        assert!(matches!(gym.env, EnvConfig::Gym(ref g) if g.id == "CartPole-v1"));
        assert_eq!(ActorConfig::default().env, EnvConfig::Doom(crate::env::DoomEnvConfig::default()));
        for (bad, names) in [
            ("[env]\nkind = \"gym\"\nid = \"CartPole-v1\"\nobs_kye = \"x\"", "obs_kye"),
            ("[env]\nkind = \"doom\"\nrepresentaton = \"ss\"", "representaton"),
            ("[env]\nkind = \"quake\"", "quake"),
            ("envs = 0", "envs"),
            ("run = \"a/b\"", "a/b"),
            ("[env]\nkind = \"doom\"\nrepresentation = \"vector\"", "image observations"),
            ("[env]\nkind = \"doom\"\n[env.game]\nframe_skip = 0", "frame_skip"),
            ("[env.game]\nmap = \"MAP02\"", "missing field `kind`"),
        ] {
            let err = parse_toml::<ActorConfig>(p, bad).expect_err(bad).to_string();
            assert!(err.contains(names), "{bad:?}: {err}");
        }
    }
}
