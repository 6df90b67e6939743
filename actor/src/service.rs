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

use std::time::{Duration, Instant};

use prost::Message;
use segdoom_common::config::Validate;
use segdoom_common::keys::{self, ComponentId, ComponentKind, RunId};
use segdoom_common::presence::Presence;
use segdoom_common::shutdown::Shutdown;
use segdoom_proto::v1::{
    CaptureFrame, ComponentStats, EnvSteps, EpisodeSummary, GameVariables, RolloutChunk, Step, WeaponShare,
};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

use segdoom_inference::inbox::{WeightsSlot, query_latest};
use segdoom_inference::{Acting, Choice, Client, InferenceMode, LstmRows, PolicyKind};

use crate::config::ActorConfig;
use crate::env::{EnvConfig, EnvObs, EpisodeStats};
use crate::segment::{SegmentClient, SsSource};
use crate::vec_env::{Outcome, VecEnv};
use crate::{Error, Result};

/// What an actor did, returned when it stops.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActorReport {
    /// Agent steps of the environment that played fewest.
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
    /// The learner epoch of the weights acting at the end.
    pub epoch: u64,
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

/// One environment as the loop sees it.
struct EnvState {
    /// The observation to act on next (while not in flight).
    obs: EnvObs,
    /// In flight: the observation acted on, the choice and the acting
    /// `(epoch, version)`.
    acted: Option<(EnvObs, Choice, (u64, u64))>,
    /// When the step in flight was handed over (None once given up on).
    dispatched: Option<Instant>,
    /// A recurrent policy's LSTM state before the step in flight (as the
    /// acting policy stored it: not reset by that step's episode start).
    acted_state: Option<LstmRows>,
    /// Steps not yet published.
    pending: Vec<Step>,
    /// A recurrent policy's LSTM state before the first of `pending` (what
    /// the chunk's `EnvSteps.lstm_hidden` / `lstm_cell` carry).
    pending_state: Option<LstmRows>,
    /// The next step starts a trajectory.
    episode_start: bool,
    /// Index of the running episode.
    episode: u64,
    /// Steps of the running episode so far.
    episode_steps: u32,
    /// Steps finished.
    steps: u64,
}

/// The publishers of one actor.
struct Outbox {
    rollouts: zenoh::pubsub::Publisher<'static>,
    episodes: zenoh::pubsub::Publisher<'static>,
    /// Liveliness and stats.
    stats: Presence,
    /// With `capture` on.
    capture: Option<zenoh::pubsub::Publisher<'static>>,
}

/// The actor loop's state.
struct ActorLoop<'a> {
    config: &'a ActorConfig,
    session: &'a zenoh::Session,
    run: RunId,
    id: ComponentId,
    out: Outbox,
    envs: VecEnv,
    acting: Acting,
    states: Vec<EnvState>,
    sequence: u64,
    chunk_version: u64,
    /// The learner epoch of every unpublished step: a chunk never mixes two.
    chunk_epoch: u64,
    report: ActorReport,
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

    // Refuses to start while another live actor has this id on the run.
    let presence = Presence::declare(session, &run, ComponentKind::Actor, &id).map_err(bus_err)?;
    let out = Outbox {
        rollouts: session
            .declare_publisher(keys::rollout(&run, &id).map_err(bus_err)?)
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(bus_err)?,
        episodes: session.declare_publisher(keys::episode(&run, &id).map_err(bus_err)?).wait().map_err(bus_err)?,
        stats: presence,
        // Episode logs are meant to be complete: a slow recorder slows the
        // actor rather than losing frames.
        capture: if config.capture {
            Some(
                session
                    .declare_publisher(keys::capture(&run, &id).map_err(bus_err)?)
                    .congestion_control(CongestionControl::Block)
                    .wait()
                    .map_err(bus_err)?,
            )
        } else {
            None
        },
    };
    let slot = WeightsSlot::default();
    let inbox = slot.clone();
    let _weights = session
        .declare_subscriber(keys::weights(&run).map_err(bus_err)?)
        .callback(move |sample| inbox.put(sample.payload().to_bytes().into_owned()))
        .wait()
        .map_err(bus_err)?;

    tch::set_num_threads(config.acting_threads() as i32);
    tracing::info!(actor = %id, run = %run, envs = config.envs, "starting environments");
    let mut env = config.env.clone();
    if let EnvConfig::Doom(d) = &mut env {
        d.capture = config.capture;
        if d.ss_source == SsSource::Model {
            let timeout = Duration::from_secs_f64(d.segment_timeout_s);
            d.segmenter = Some(SegmentClient::new(session, &run, id.as_str(), timeout, 3)?);
            tracing::info!(key = %keys::segment(&run).map_err(bus_err)?, "SS masks come from the segmentation service");
        }
    }
    let (envs, first) = VecEnv::start(&env, config.envs as usize, config.seed, config.max_restarts)?;
    let mut acting = Acting::new(
        config.policy,
        &envs.spec().clone().with_lstm(config.lstm_hidden),
        &config.device,
        config.seed,
        config.deterministic,
    )?;
    acting.set_precision(config.act_precision)?;
    if config.inference == InferenceMode::Central {
        let timeout = Duration::from_secs_f64(config.inference_timeout_s);
        acting.use_central(Client::new(session, &run, id.as_str(), timeout, 3)?);
        tracing::info!(key = %keys::act(&run).map_err(bus_err)?, "forward passes run on the central inference service");
    }
    if config.policy == PolicyKind::Network {
        tracing::info!(
            seed = config.seed,
            "acting with the seeded initial network (policy version 0) until weights arrive"
        );
        match query_latest(session, &run, Duration::from_millis(config.weights_query_ms), (0, 0))?.first() {
            Some(latest) => {
                tracing::info!("the learner has weights: catching up");
                slot.put(latest.clone());
            }
            None => tracing::info!("no learner answered weights/latest; waiting for weights on the bus"),
        }
    } else {
        tracing::info!("acting with uniformly random actions");
    }
    let states = first
        .into_iter()
        .map(|obs| EnvState {
            obs,
            acted: None,
            dispatched: None,
            acted_state: None,
            pending: Vec::new(),
            pending_state: None,
            episode_start: true,
            episode: 0,
            episode_steps: 0,
            steps: 0,
        })
        .collect();
    let mut actor = ActorLoop {
        config,
        session,
        run,
        id,
        out,
        envs,
        acting,
        states,
        sequence: 0,
        chunk_version: 0,
        chunk_epoch: 0,
        report: ActorReport::default(),
    };
    actor.chunk_version = actor.acting.version();
    actor.chunk_epoch = actor.acting.epoch();
    actor.run(&slot, max_steps, shutdown)
}

impl ActorLoop<'_> {
    fn run(mut self, slot: &WeightsSlot, max_steps: Option<u64>, shutdown: &Shutdown) -> Result<ActorReport> {
        // The network batches the environments that are ready within this
        // wait; random actions need no batch.
        let batch_wait = match self.config.policy {
            PolicyKind::Network => Duration::from_secs_f64(self.config.batch_wait_ms.max(0.0) / 1000.0),
            PolicyKind::Random => Duration::ZERO,
        };
        let started = Instant::now();
        let mut last_stats = Instant::now();
        let mut first_ready: Option<Instant> = Some(Instant::now());
        let sync = self.config.rollout_steps.map(u64::from);
        let mut rollout_target = sync;
        if sync.is_some() && !self.wait_for_newer(slot, (0, 0), shutdown)? {
            return Ok(self.report);
        }
        let mut rollout_at = self.acting.at();
        loop {
            if let Some(bytes) = slot.take() {
                self.apply_weights(&bytes);
            }
            let stopping = shutdown.is_triggered();
            let has_budget =
                |s: &EnvState| max_steps.is_none_or(|m| s.steps < m) && rollout_target.is_none_or(|t| s.steps < t);
            let ready: Vec<usize> = (0..self.states.len())
                .filter(|&i| !stopping && self.states[i].acted.is_none() && has_budget(&self.states[i]))
                .collect();
            let in_flight = self.states.iter().filter(|s| s.acted.is_some()).count();
            if ready.is_empty() && in_flight == 0 {
                let more = !stopping && self.states.iter().all(|s| max_steps.is_none_or(|m| s.steps < m));
                if let (Some(n), Some(t)) = (sync, rollout_target)
                    && more
                {
                    // The rollout is complete: hand it over, wait for the update.
                    self.publish_chunk(true)?;
                    if !self.wait_for_newer(slot, rollout_at, shutdown)? {
                        break;
                    }
                    rollout_at = self.acting.at();
                    rollout_target = Some(t + n);
                    first_ready = Some(Instant::now());
                    continue;
                }
                break;
            }
            let waited = first_ready.map_or(Duration::ZERO, |t| t.elapsed());
            if !ready.is_empty() && (in_flight == 0 || waited >= batch_wait) {
                self.act(&ready)?;
                first_ready = None;
                continue;
            }
            let timeout = if ready.is_empty() { Duration::from_millis(100) } else { batch_wait - waited };
            if let Some((i, outcome)) = self.envs.next(timeout)? {
                self.finish_step(i, outcome)?;
                first_ready.get_or_insert_with(Instant::now);
                self.report.steps += 1;
                self.report.steps_per_env = self.states.iter().map(|s| s.steps).min().unwrap_or(0);
            }
            self.replace_hung()?;
            let pending: usize = self.states.iter().map(|s| s.pending.len()).sum();
            if pending >= self.config.chunk_steps as usize * self.states.len() {
                self.publish_chunk(false)?;
            }
            if last_stats.elapsed().as_secs_f64() >= self.config.stats_interval_s {
                last_stats = Instant::now();
                self.report.seconds = started.elapsed().as_secs_f64();
                self.publish_stats(true)?;
            }
        }
        self.report.seconds = started.elapsed().as_secs_f64();
        if self.states.iter().any(|s| !s.pending.is_empty()) {
            self.publish_chunk(false)?;
        }
        self.publish_stats(false)?;
        let report = self.report.clone();
        drop(self.envs);
        tracing::info!(
            steps = report.steps,
            steps_per_second = format!("{:.0}", report.steps_per_second()),
            episodes = report.episodes,
            chunks = report.chunks,
            "actor stopped"
        );
        Ok(report)
    }

    /// Replaces environments whose step has not returned within the timeout.
    fn replace_hung(&mut self) -> Result<()> {
        let limit = Duration::from_secs_f64(self.config.step_timeout_s.max(0.1));
        for i in 0..self.states.len() {
            if self.states[i].dispatched.is_some_and(|t| t.elapsed() > limit) {
                self.states[i].dispatched = None;
                let why = format!("no answer within {:.0} s", limit.as_secs_f64());
                tracing::warn!(env = i, "{why}: replacing the environment");
                self.envs.replace(i, why)?;
            }
        }
        Ok(())
    }

    fn apply_weights(&mut self, bytes: &[u8]) {
        match self.acting.apply(self.run.as_str(), bytes) {
            Ok(v) if self.config.policy == PolicyKind::Network => tracing::debug!(version = v, "new policy weights"),
            Ok(_) => {}
            Err(e) => {
                self.report.weights_rejected += 1;
                tracing::warn!(error = %e, "ignored a PolicyWeights message");
            }
        }
    }

    /// One batched choice for the ready environments, which then step.
    fn act(&mut self, ready: &[usize]) -> Result<()> {
        let refs: Vec<&EnvObs> = ready.iter().map(|&i| &self.states[i].obs).collect();
        let starts: Vec<bool> = ready.iter().map(|&i| self.states[i].episode_start).collect();
        // A recurrent policy's states before this step (None feed-forward).
        let before: Vec<Option<LstmRows>> = ready.iter().map(|&i| self.acting.lstm_state(i)).collect();
        let choices = self.acting.act(ready, &refs, &starts)?;
        for ((&i, choice), before) in ready.iter().zip(choices).zip(before) {
            self.envs.dispatch(i, choice.action)?;
            self.states[i].dispatched = Some(Instant::now());
            self.states[i].acted_state = before;
            let obs = std::mem::take(&mut self.states[i].obs);
            // The weights that chose it: under central inference the
            // service's, which may be newer than the ones applied here.
            self.states[i].acted = Some((obs, choice, choice.at));
        }
        Ok(())
    }

    fn finish_step(&mut self, i: usize, outcome: Outcome) -> Result<()> {
        // A step of a new learner epoch (the learner restarted): the steps
        // of the old one go out first, in a chunk of their own.
        if let Some(&(_, _, (epoch, _))) = self.states[i].acted.as_ref()
            && epoch != self.chunk_epoch
        {
            if self.states.iter().any(|s| !s.pending.is_empty()) {
                self.publish_chunk(false)?;
            }
            self.chunk_epoch = epoch;
        }
        let state = &mut self.states[i];
        state.dispatched = None;
        let Some((acted_on, choice, (_, version))) = state.acted.take() else {
            return Err(Error::Config(format!("environment {i} answered without an action")));
        };
        let acted_state = state.acted_state.take();
        state.steps += 1;
        match outcome {
            Outcome::Stepped(s) => {
                let s = *s;
                state.obs = s.next;
                // Without a final observation, bootstrap from the last one's value.
                let mut bootstrap_value = if s.truncated { choice.value } else { 0.0 };
                if let Some(f) = s.final_obs.filter(|_| s.truncated) {
                    // A recurrent policy: from the state after this step,
                    // not reset (sb3-contrib's terminal_lstm_state).
                    bootstrap_value =
                        self.acting.values_at(&[i], &[&f], &[false])?.first().copied().unwrap_or(choice.value);
                }
                let state = &mut self.states[i];
                let episode_start = std::mem::take(&mut state.episode_start);
                if let Some(publisher) = &self.out.capture {
                    let frame = capture_frame(
                        (&self.run, &self.id, i, state.episode, state.episode_steps),
                        &acted_on,
                        &choice,
                        (s.reward, s.vars.as_ref(), s.ended.is_some()),
                        (episode_start, version),
                    );
                    publisher.put(frame.encode_to_vec()).wait().map_err(bus_err)?;
                }
                state.episode_steps += 1;
                if state.pending.is_empty() {
                    state.pending_state = acted_state;
                }
                state.pending.push(Step {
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
                    episode_start,
                    bootstrap_value,
                });
                if let Some(ended) = s.ended {
                    state.episode_start = true;
                    state.episode_steps = 0;
                    let summary = summary(&self.run, &self.id, i, state.episode, &ended, version);
                    state.episode += 1;
                    self.report.episodes += 1;
                    self.out.episodes.put(summary.encode_to_vec()).wait().map_err(bus_err)?;
                }
            }
            Outcome::Restarted { error, obs: first } => {
                tracing::warn!(env = i, %error, "environment failed and was restarted; its episode is dropped");
                self.report.restarts += 1;
                self.report.episodes_dropped += 1;
                state.episode += 1;
                state.episode_steps = 0;
                // Drop the unpublished steps of the broken episode; steps of
                // it already published end without a successor, which the
                // next step's episode_start tells the learner.
                let keep = state.pending.iter().rposition(|s| s.episode_start).unwrap_or(0);
                state.pending.truncate(keep);
                state.episode_start = true;
                state.obs = first;
            }
        }
        Ok(())
    }

    /// Waits until weights newer than `at` (`(epoch, version)`) act (asking
    /// `weights/latest` again every second, in case a publication was missed);
    /// false on shutdown.
    fn wait_for_newer(&mut self, slot: &WeightsSlot, at: (u64, u64), shutdown: &Shutdown) -> Result<bool> {
        let mut asked = Instant::now();
        let mut logged = Instant::now();
        let version = at.1;
        while self.acting.at() <= at {
            if shutdown.is_triggered() {
                return Ok(false);
            }
            if let Some(bytes) = slot.take() {
                self.apply_weights(&bytes);
                continue;
            }
            if asked.elapsed() > Duration::from_secs(1) {
                asked = Instant::now();
                // Newest first; one that does not apply (an impostor's
                // u64::MAX, say) must not hide the learner's.
                for latest in query_latest(self.session, &self.run, Duration::from_millis(500), self.acting.at())? {
                    self.apply_weights(&latest);
                    if self.acting.at() > at {
                        break;
                    }
                }
            }
            if logged.elapsed() > Duration::from_secs(30) {
                logged = Instant::now();
                tracing::info!(version, "waiting for the learner's next weights");
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok(true)
    }

    /// Publishes every environment's unpublished steps as one chunk.
    fn publish_chunk(&mut self, rollout_end: bool) -> Result<()> {
        // The value after each env's last step: known for envs in flight (it
        // was computed to act), computed now for the others (a recurrent
        // policy's from the env's state after its last step, reset if the
        // observation begins an episode).
        let idle: Vec<usize> = (0..self.states.len()).filter(|&i| self.states[i].acted.is_none()).collect();
        let refs: Vec<&EnvObs> = idle.iter().map(|&i| &self.states[i].obs).collect();
        let starts: Vec<bool> = idle.iter().map(|&i| self.states[i].episode_start).collect();
        let idle_values = self.acting.values_at(&idle, &refs, &starts)?;
        let mut envs = Vec::with_capacity(self.states.len());
        for (i, state) in self.states.iter_mut().enumerate() {
            let (last, last_value) = match &state.acted {
                Some((obs, choice, _)) => (obs, choice.value),
                None => (&state.obs, idle.iter().position(|&j| j == i).map_or(0.0, |k| idle_values[k])),
            };
            // The state before the env's first step here: before its first
            // pending step, else before the step it will send next (in flight
            // or not yet taken). Feed-forward: none.
            let start = if !state.pending.is_empty() {
                state.pending_state.take()
            } else if state.acted.is_some() {
                state.acted_state.clone()
            } else {
                self.acting.lstm_state(i)
            };
            let LstmRows { h: lstm_hidden, c: lstm_cell } = start.unwrap_or_default();
            envs.push(EnvSteps {
                env_index: i as u32,
                steps: std::mem::take(&mut state.pending),
                last_value,
                last_frames: last.frames.clone(),
                last_vector_obs: last.vector.clone(),
                lstm_hidden,
                lstm_cell,
            });
        }
        let chunk = RolloutChunk {
            actor_id: self.id.to_string(),
            run_id: self.run.to_string(),
            sequence: self.sequence,
            policy_version: self.chunk_version,
            envs,
            rollout_end,
            epoch: self.chunk_epoch,
        };
        let bytes = chunk.encode_to_vec();
        self.report.rollout_bytes += bytes.len() as u64;
        self.report.chunks += 1;
        self.sequence += 1;
        self.chunk_version = self.acting.version();
        self.out.rollouts.put(bytes).wait().map_err(bus_err)
    }

    fn publish_stats(&mut self, log: bool) -> Result<()> {
        self.report.policy_version = self.acting.version();
        self.report.epoch = self.acting.epoch();
        let r = &self.report;
        self.out.stats.publish_stats(component_stats(&self.id, r).encode_to_vec()).map_err(bus_err)?;
        if log {
            tracing::info!(
                steps = r.steps,
                steps_per_second = format!("{:.0}", r.steps_per_second()),
                episodes = r.episodes,
                chunks = r.chunks,
                policy_version = r.policy_version,
                "acting"
            );
        }
        Ok(())
    }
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
        online_miou: e.online_miou.map(|m| m as f32),
    }
}

/// One step for episode logs: the frames acted on, the action, what followed.
fn capture_frame(
    (run, id, env, episode, step): (&RunId, &ComponentId, usize, u64, u32),
    acted_on: &EnvObs,
    choice: &Choice,
    (reward, vars, episode_end): (f64, Option<&GameVariables>, bool),
    (episode_start, policy_version): (bool, u64),
) -> CaptureFrame {
    let mut frames = acted_on.capture.iter().cloned();
    CaptureFrame {
        actor_id: id.to_string(),
        run_id: run.to_string(),
        env_index: env as u32,
        episode,
        step,
        rgb: frames.next(),
        ss: frames.next(),
        action: choice.action as u32,
        reward: reward as f32,
        game_variables: vars.cloned(),
        episode_start,
        episode_end,
        timestamp_ns: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64),
        observation_variables: acted_on.capture_vars.clone(),
        policy_version,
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
        ("epoch", r.epoch as f64),
    ];
    ComponentStats::now(id.as_str(), ComponentKind::Actor.as_str(), &values)
}

#[cfg(test)]
mod tests;
