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

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prost::Message;
use prost::bytes::Bytes;
use segdoom_codec::check::{Reason, Rejection};
use segdoom_common::keys::{self, ComponentId, ComponentKind, RunId};
use segdoom_common::presence::{Latest, Presence};
use segdoom_common::queue::byte_queue;
use segdoom_common::shutdown::Shutdown;
use segdoom_policy::Policy;
use segdoom_proto::v1::ComponentStats;
use zenoh::Wait;

use crate::checkpoint::{self, State};
use crate::intake::{Counts, Learner, check_episode};
use crate::metrics::Metrics;
pub use crate::metrics::{EpisodeMeans, Progress};
use crate::{Error, Result};
use segdoom_torchkit::adam::Adam;

// The config and the job moved to `crate::config`; these keep the old paths
// (`segdoom_learner::service::{LearnerConfig, ...}`) working until callers move.
pub use crate::config::{Job, LEARNER_ID, LearnerConfig, Mode};

fn bus_err(e: impl std::fmt::Display) -> Error {
    Error::Bus(e.to_string())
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

/// Where a run's files go by default: `runs/<run>`.
pub fn default_run_dir(run: &RunId) -> PathBuf {
    PathBuf::from("runs").join(run.as_str())
}

#[cfg(test)]
mod tests;
