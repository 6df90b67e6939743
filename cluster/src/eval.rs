//! Evaluation: play N episodes with a trained checkpoint (or a random
//! policy) and report frags, the thesis' evaluation score (DESIGN.md section 5:
//! 400 episodes, deterministic policy, score = final frag count).
//!
//! The same actor role as in training plays, on the caller's session under
//! a run of its own; a checkpoint's weights are served on `weights/latest`
//! by the learner's own [`Latest`], so nothing here is a second code path.

use std::path::Path;
use std::sync::mpsc::channel;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};
use segdoom_actor::service::ActorConfig;
use segdoom_common::keys::{self, RunId};
use segdoom_common::presence::Latest;
use segdoom_common::shutdown::Shutdown;
use segdoom_learner::metrics::EpisodeCsv;
use segdoom_proto::v1::EpisodeSummary;
use serde::Serialize;
use zenoh::Wait;

use crate::{Error, Result};

/// What an evaluation plays.
pub struct EvalJob<'a> {
    /// The actor settings (env, envs, device...).
    pub actor: ActorConfig,
    /// The checkpoint whose policy plays; `None` with `PolicyKind::Random`.
    pub checkpoint: Option<&'a Path>,
    /// Episodes to finish.
    pub episodes: u64,
    /// Rows go here as episodes finish.
    pub out: Option<&'a Path>,
    /// Show a progress bar.
    pub progress: bool,
    /// Record the games into MCAP files here.
    pub record: Option<&'a Path>,
}

/// Mean and spread of the evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EvalSummary {
    /// Which policy played.
    pub policy: String,
    /// Episodes finished.
    pub episodes: usize,
    /// Mean frags per episode (the thesis' score).
    pub frags_mean: f64,
    /// Standard error of that mean.
    pub frags_stderr: f64,
    /// Mean deaths per episode.
    pub deaths_mean: f64,
    /// Mean damage dealt per episode.
    pub damage_mean: f64,
    /// Mean return per episode.
    pub return_mean: f64,
    /// Share of steps with the shotgun selected.
    pub shotgun_share: f64,
    /// Mean online mIoU of the served masks against the ground truth, over
    /// the episodes that acted on predicted masks (none: `None`).
    pub online_miou: Option<f64>,
}

/// The run an evaluation plays under on its bus: its own, so a training run
/// on the same bus never sees it (and a segmentation service serves it).
pub fn eval_run() -> String {
    format!("eval-{}", std::process::id())
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
}

impl EvalSummary {
    /// The summary of `eps`, played by `policy`.
    pub fn of(policy: String, eps: &[EpisodeSummary]) -> Self {
        let col = |f: fn(&EpisodeSummary) -> f32| eps.iter().map(|e| f64::from(f(e))).collect::<Vec<f64>>();
        let frags = col(|e| e.frags);
        let m = mean(&frags);
        let var = if frags.len() > 1 {
            frags.iter().map(|f| (f - m).powi(2)).sum::<f64>() / (frags.len() - 1) as f64
        } else {
            f64::NAN
        };
        Self {
            policy,
            episodes: eps.len(),
            frags_mean: m,
            frags_stderr: (var / frags.len() as f64).sqrt(),
            deaths_mean: mean(&col(|e| e.deaths)),
            damage_mean: mean(&col(|e| e.damage)),
            return_mean: mean(&col(|e| e.total_reward)),
            shotgun_share: mean(&col(segdoom_learner::metrics::shotgun_share)),
            online_miou: {
                let m: Vec<f64> = eps.iter().filter_map(|e| e.online_miou.map(f64::from)).collect();
                (!m.is_empty()).then(|| mean(&m))
            },
        }
    }
}

/// Plays `job.episodes` episodes on `session` and returns their summaries.
pub fn evaluate(job: &EvalJob<'_>, session: &zenoh::Session, shutdown: &Shutdown) -> Result<Vec<EpisodeSummary>> {
    if job.episodes == 0 {
        return Err(Error::Run("--episodes must be at least 1".into()));
    }
    let mut actor = job.actor.clone();
    // A run of its own, so a training run on the same bus never sees it.
    actor.run = eval_run();
    actor.id = Some("eval".into());
    actor.rollout_steps = None;
    actor.capture |= job.record.is_some();
    // Evaluation plays the policy as it was trained, whatever the run acts
    // with (int8 acting changes a near-tie's most likely action now and then).
    actor.act_precision = segdoom_policy::ActPrecision::Float32;
    let run = RunId::new(actor.run.clone())?;
    let bus = |what: &'static str| move |e: segdoom_common::Error| Error::Run(format!("{what}: {e}"));
    let _weights = match job.checkpoint {
        Some(dir) => {
            let (policy, _, state) = segdoom_learner::checkpoint::load(dir, tch::Device::Cpu)?;
            let spec = actor.spec()?;
            if policy.spec() != &spec {
                return Err(Error::Run(format!(
                    "the checkpoint in {} is for {:?}, the config's environment needs {spec:?}",
                    dir.display(),
                    policy.spec()
                )));
            }
            tracing::info!(version = state.version, steps = state.steps, "evaluating the checkpoint");
            let served = Latest::declare(session, keys::weights(&run)?, keys::weights_latest(&run)?)
                .map_err(bus("cannot serve the checkpoint's weights"))?;
            served.put(policy.to_weights_message(run.as_str(), state.version, state.epoch)?).map_err(bus("weights"))?;
            Some(served)
        }
        None => None,
    };
    let (tx, episodes) = channel();
    let _sub = session
        .declare_subscriber(keys::episode_all(&run)?)
        .callback(move |s| {
            if let Ok(e) = segdoom_proto::decode::<EpisodeSummary>(&s.payload().to_bytes()) {
                let _ = tx.send(e);
            }
        })
        .wait()
        .map_err(|e| Error::Run(format!("cannot subscribe to episode summaries: {e}")))?;
    let mut csv = job.out.map(EpisodeCsv::append).transpose()?;
    let bar = if job.progress { ProgressBar::new(job.episodes) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} episodes {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let (stop_actor, actor_shutdown) = Shutdown::new();
    let (stop_recorder, recorder_shutdown) = Shutdown::new();
    // The recorder subscribes before the actor's first frame.
    let recorder = match job.record {
        Some(dir) => {
            let mut metadata = std::collections::BTreeMap::new();
            metadata.insert("run".to_string(), run.to_string());
            metadata.insert("config".to_string(), toml::to_string(&actor).unwrap_or_default());
            if let segdoom_actor::env::EnvConfig::Doom(d) = &actor.env
                && let Some(wad) = &d.game.wad
            {
                metadata.insert("map".to_string(), wad.display().to_string());
            }
            let options = segdoom_eplog::write::WriterOptions { metadata, ..Default::default() };
            let writer = segdoom_eplog::write::LogWriter::create(dir, run.as_str(), options)?;
            let sub = segdoom_eplog::recorder::Recorder::subscribe(session, keys::run_all(&run)?.as_str())?;
            Some((sub, writer))
        }
        None => None,
    };
    let mut done = Vec::new();
    let report = std::thread::scope(|s| -> Result<_> {
        let rec = recorder.map(|(sub, writer)| {
            s.spawn(|| sub.record(writer, &recorder_shutdown, Duration::from_secs(1), None, None))
        });
        let handle = s.spawn(|| segdoom_actor::service::run(&actor, session, None, &actor_shutdown));
        while (done.len() as u64) < job.episodes && !handle.is_finished() && !shutdown.is_triggered() {
            let Ok(e) = episodes.recv_timeout(Duration::from_millis(200)) else { continue };
            if let Some(c) = csv.as_mut() {
                c.record(0, &e)?;
            }
            done.push(e);
            let m = mean(&done.iter().map(|e| f64::from(e.frags)).collect::<Vec<_>>());
            bar.set_position(done.len() as u64);
            bar.set_message(format!("mean frags {m:.2}"));
        }
        stop_actor.trigger();
        let r = handle.join().map_err(|_| Error::Run("the actor thread panicked".into()));
        // The actor published on this session: its captures are queued
        // already, so the recorder can stop now and still write them all.
        stop_recorder.trigger();
        if let Some(rec) = rec {
            let written = rec.join().map_err(|_| Error::Run("the recorder thread panicked".into()))??;
            tracing::info!(files = ?written.written.files, messages = written.written.messages, "recorded");
        }
        r
    });
    bar.finish_and_clear();
    report??;
    if (done.len() as u64) < job.episodes && !shutdown.is_triggered() {
        return Err(Error::Run(format!("the actor stopped after {} of {} episodes", done.len(), job.episodes)));
    }
    Ok(done)
}

/// What a bot-only evaluation plays (`segdoom eval --bots-only`).
pub struct BotsJob<'a> {
    /// The game: map, timeout and engine arguments as the agents played.
    pub game: segdoom_actor::game::GameConfig,
    /// Engines in parallel, each on its own thread.
    pub envs: u32,
    /// Episodes to finish, over all engines.
    pub episodes: u64,
    /// Engine `i` plays seed `seed + i`.
    pub seed: u64,
    /// Rows go here as episodes finish.
    pub out: Option<&'a Path>,
    /// Show a progress bar.
    pub progress: bool,
}

/// The bot-only baseline's summary: the best bot's frags per episode, the
/// thesis' score for the "ZCajun bots" rows.
#[derive(Debug, Clone, Serialize)]
pub struct BotsSummary {
    /// Always "bots": the row's name in tables.
    pub policy: String,
    /// Episodes finished.
    pub episodes: usize,
    /// Mean of the best bot's frags per episode.
    pub frags_mean: f64,
    /// Standard error of that mean.
    pub frags_stderr: f64,
    /// The highest best-bot score seen in any episode.
    pub frags_max: f64,
    /// Mean frags of each bot (in player order), over the episodes.
    pub bot_frags_mean: Vec<f64>,
    /// Deaths of the observer over all episodes (0 when the protocol held).
    pub observer_deaths: f64,
    /// Frags of the observer over all episodes (0: it never shoots).
    pub observer_frags: f64,
}

fn mean_stderr(v: &[f64]) -> (f64, f64) {
    let m = mean(v);
    if v.len() < 2 {
        return (m, f64::NAN);
    }
    let var = v.iter().map(|f| (f - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64;
    (m, (var / v.len() as f64).sqrt())
}

impl BotsSummary {
    /// The summary of `eps`.
    pub fn of(eps: &[segdoom_actor::bots::BotEpisode]) -> Self {
        let best: Vec<f64> = eps.iter().map(segdoom_actor::bots::BotEpisode::best).collect();
        let (frags_mean, frags_stderr) = mean_stderr(&best);
        let bots = eps.iter().map(|e| e.bot_frags.len()).max().unwrap_or(0);
        Self {
            policy: "bots".into(),
            episodes: eps.len(),
            frags_mean,
            frags_stderr,
            frags_max: best.iter().copied().fold(f64::NAN, f64::max),
            bot_frags_mean: (0..bots)
                .map(|b| mean(&eps.iter().filter_map(|e| e.bot_frags.get(b).copied()).collect::<Vec<_>>()))
                .collect(),
            observer_deaths: eps.iter().map(|e| e.observer_deaths).sum(),
            observer_frags: eps.iter().map(|e| e.observer_frags).sum(),
        }
    }
}

/// One row per bot-only episode: `frags` is the best bot's, so tables read
/// agents' and bots' CSVs alike; then each bot's.
struct BotCsv {
    path: std::path::PathBuf,
    out: std::io::BufWriter<std::fs::File>,
}

impl BotCsv {
    fn create(path: &Path) -> Result<Self> {
        use std::io::Write;
        let io = |e: std::io::Error| Error::Run(format!("{}: {e}", path.display()));
        let mut out = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
        let bots = (1..=segdoom_actor::bots::BOTS).map(|b| format!("bot{b}_frags")).collect::<Vec<_>>().join(",");
        writeln!(out, "episode,env,frags,{bots},observer_frags,observer_deaths,players").map_err(io)?;
        Ok(Self { path: path.to_path_buf(), out })
    }

    fn record(&mut self, episode: usize, env: u32, e: &segdoom_actor::bots::BotEpisode) -> Result<()> {
        use std::io::Write;
        let bots = e.bot_frags.iter().map(f64::to_string).collect::<Vec<_>>().join(",");
        writeln!(
            self.out,
            "{episode},{env},{},{bots},{},{},{}",
            e.best(),
            e.observer_frags,
            e.observer_deaths,
            e.players
        )
        .and_then(|()| self.out.flush())
        .map_err(|err| Error::Run(format!("{}: {err}", self.path.display())))
    }
}

/// Plays `job.episodes` bot-only episodes on `job.envs` engines in parallel
/// and returns them in the order they finished.
pub fn evaluate_bots(job: &BotsJob<'_>, shutdown: &Shutdown) -> Result<Vec<segdoom_actor::bots::BotEpisode>> {
    use segdoom_actor::bots::{BOTS, BotMatch};
    use std::sync::atomic::{AtomicU64, Ordering};
    if job.episodes == 0 {
        return Err(Error::Run("--episodes must be at least 1".into()));
    }
    let envs = job.envs.clamp(1, u32::try_from(job.episodes).unwrap_or(u32::MAX));
    let mut csv = job.out.map(BotCsv::create).transpose()?;
    let bar = if job.progress { ProgressBar::new(job.episodes) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} bot-only episodes {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    // Episodes are claimed one at a time, so fast engines play more and the
    // total is exact.
    let claimed = AtomicU64::new(0);
    let (tx, rx) = channel::<(u32, Result<segdoom_actor::bots::BotEpisode>)>();
    let mut done = Vec::new();
    std::thread::scope(|s| -> Result<()> {
        for i in 0..envs {
            let tx = tx.clone();
            let (claimed, shutdown) = (&claimed, shutdown);
            let mut game = job.game.clone();
            game.seed = Some(job.seed.wrapping_add(u64::from(i)) as u32);
            s.spawn(move || {
                let mut m = match BotMatch::start(game) {
                    Ok(m) => m,
                    Err(e) => return drop(tx.send((i, Err(e.into())))),
                };
                while !shutdown.is_triggered() && claimed.fetch_add(1, Ordering::SeqCst) < job.episodes {
                    let r = m.play_episode().map_err(Error::from);
                    let failed = r.is_err();
                    if tx.send((i, r)).is_err() || failed {
                        return;
                    }
                }
            });
        }
        drop(tx);
        for (env, r) in rx {
            let e = r?;
            if e.players != BOTS + 1 {
                return Err(Error::Run(format!(
                    "{} of the {BOTS} bots joined the game: check the bots file (bots_cfg) and the engine's \
                     player limit",
                    e.players.saturating_sub(1)
                )));
            }
            if let Some(c) = csv.as_mut() {
                c.record(done.len(), env, &e)?;
            }
            done.push(e);
            let s = BotsSummary::of(&done);
            bar.set_position(done.len() as u64);
            bar.set_message(format!("best bot's mean frags {:.2}", s.frags_mean));
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    if (done.len() as u64) < job.episodes && !shutdown.is_triggered() {
        return Err(Error::Run(format!("the engines stopped after {} of {} episodes", done.len(), job.episodes)));
    }
    Ok(done)
}
