//! The learner's intake: rollout chunks from the bus checked and kept per
//! actor environment stream, what was refused or dropped counted by reason,
//! and the PPO update on what was kept (the learner process around it and
//! its rules are in [`crate::service`]).

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::path::Path;
use std::time::{Duration, Instant};

use prost::bytes::Bytes;
use segdoom_codec::check::{Limits, Reason, Rejection, check_chunk_bytes};
use segdoom_common::keys::{self, RunId};
use segdoom_policy::{NetworkSpec, Policy, SplitMix64};
use segdoom_proto::v1::{EpisodeSummary, Step};
use segdoom_torchkit::adam::Adam;
use tch::Tensor;

use crate::Result;
use crate::buffer::{Carry, KnownState, Rollout};
use crate::checkpoint::{self, State};
use crate::config::{Job, LearnerConfig, Mode};
use crate::metrics::{EpisodeWindow, Progress};
use crate::update::{Decoding, update};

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

pub(crate) struct Learner<'a> {
    config: &'a LearnerConfig,
    config_toml: &'a str,
    spec: &'a NetworkSpec,
    run_dir: &'a Path,
    pub(crate) policy: Policy,
    rng: SplitMix64,
    /// (actor, env) -> this rollout's steps.
    streams: BTreeMap<(String, u32), StreamBuf>,
    /// Recurrent: float32 copies of the weights of the last versions
    /// published, oldest first (the newest is the current policy's), to
    /// replay LSTM states with each step's own behaviour weights.
    behaviour: VecDeque<(u64, Policy)>,
    next_sequence: HashMap<String, u64>,
    /// Actors whose rollout for the current version is complete.
    pub(crate) done: BTreeSet<String>,
    pub(crate) window: EpisodeWindow,
    /// This learner's epoch: its checkpoint's plus one. Only samples acted
    /// with its own weights train.
    pub(crate) epoch: u64,
    /// What chunks from the bus may hold.
    limits: Limits,
    /// Frames decode into this while they are checked.
    scratch: Vec<u8>,
    pub(crate) counts: Counts,
}

/// What the learner refused or dropped, by reason (its `ComponentStats`).
#[derive(Debug, Default)]
pub(crate) struct Counts {
    /// Messages refused whole.
    pub(crate) rejected: BTreeMap<Reason, u64>,
    /// Samples of another policy version than training needs.
    pub(crate) dropped_stale: u64,
    /// Samples of a partial rollout cut by a sequence gap.
    pub(crate) dropped_gap: u64,
    /// Samples of a partial rollout whose actor left.
    pub(crate) dropped_left: u64,
    /// Samples of a rollout too small to update on (one, with batch norm).
    pub(crate) dropped_small: u64,
    /// Samples of chunks that came again (a sequence number already seen).
    pub(crate) dropped_replayed: u64,
    /// Samples acted with another learner epoch's weights.
    pub(crate) dropped_epoch: u64,
    /// Samples of partial rollouts of actors late at the sync deadline.
    pub(crate) dropped_late: u64,
    /// Gradient steps skipped for a non-finite loss or gradient.
    pub(crate) skipped_steps: u64,
    /// Updates taken back for leaving non-finite weights.
    pub(crate) rolled_back: u64,
    /// When each reason was last logged.
    logged: HashMap<Reason, Instant>,
    /// The learner's epoch, for its stats.
    pub(crate) epoch: u64,
    /// Messages refused for want of queue room.
    pub(crate) queue_full: u64,
}

impl Counts {
    /// Messages refused so far, for any reason.
    pub(crate) fn refused(&self) -> u64 {
        self.rejected.values().sum()
    }

    /// Counts a refused message, logging each reason at most every 10 s: a
    /// hostile bus must not flood the log either.
    pub(crate) fn reject(&mut self, r: &Rejection, what: &str) {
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
pub(crate) fn check_episode(bytes: &[u8], run: &RunId) -> std::result::Result<EpisodeSummary, Rejection> {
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
    pub(crate) fn new(job: &Job<'a>, policy: Policy, state: &State) -> Self {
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
    pub(crate) fn train(&mut self, adam: &mut Adam, progress: &mut Progress, dev: tch::Device) -> Result<bool> {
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
    pub(crate) fn accept(&mut self, key: &str, bytes: impl Into<Bytes>, version: u64, live: &BTreeSet<String>) -> u64 {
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
    pub(crate) fn drop_gone(&mut self, live: &BTreeSet<String>) -> u64 {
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
    pub(crate) fn sync_ready(&mut self, live: &BTreeSet<String>, late: bool) -> (bool, u64) {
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
    pub(crate) fn async_ready(&self, live: &BTreeSet<String>) -> bool {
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
    pub(crate) fn rollout(&mut self, version: u64) -> Result<(Rollout, u64, f64)> {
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

    pub(crate) fn save(&self, adam: &Adam, p: &Progress) -> Result<()> {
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

#[cfg(test)]
pub(crate) mod tests;
