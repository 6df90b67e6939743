//! Evaluation: play N episodes with a trained checkpoint (or a random
//! policy) and report frags, the thesis' evaluation score (DESIGN.md section 5:
//! 400 episodes, deterministic policy, score = final frag count).
//!
//! The same actor role as in training plays, on the caller's session under
//! a run of its own; a checkpoint's weights are served on `weights/latest`
//! by the learner's own [`Latest`], so nothing here is a second code path.
//! [`run`] is `segdoom eval` around it: the config, an in-process
//! segmentation service for `--segmenter`, and the printed summary.

use std::path::{Path, PathBuf};
use std::sync::mpsc::channel;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};
use segdoom_actor::config::ActorConfig;
use segdoom_common::bus::{BusArgs, Mode, free_loopback_endpoint};
use segdoom_common::keys::{self, RunId};
use segdoom_common::presence::Latest;
use segdoom_common::shutdown::{Shutdown, trigger_on_signals};
use segdoom_inference::PolicyKind;
use segdoom_learner::metrics::EpisodeCsv;
use segdoom_proto::v1::EpisodeSummary;
use serde::Serialize;
use zenoh::Wait;

use crate::args::{RunArgs, WadArgs};
use crate::config::{DEFAULT_PRESET, Maps, Source};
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

/// What `segdoom eval` was asked for: its flags.
#[derive(Debug, Clone, Default)]
pub struct EvalRequest {
    /// The run config, the run and the bus.
    pub run: RunArgs,
    /// A run directory whose checkpoint plays (its config.toml is the
    /// default config).
    pub checkpoint: Option<PathBuf>,
    /// Play uniformly random actions.
    pub random: bool,
    /// The built-in bots' baseline instead of an agent.
    pub bots_only: bool,
    /// Act on masks predicted by this segmentation model, served in-process.
    pub segmenter: Option<PathBuf>,
    /// The backbone of a torchvision export given as `segmenter`.
    pub segmenter_backbone: Option<segdoom_segmenter::model::Backbone>,
    /// Episodes to play.
    pub episodes: u64,
    /// Environments in parallel [default: the config's].
    pub envs: Option<u32>,
    /// Sample actions instead of taking the most likely one.
    pub stochastic: bool,
    /// Seed of the games and of sampling.
    pub seed: u64,
    /// One row per episode goes here (CSV).
    pub out: Option<PathBuf>,
    /// Record the evaluation into MCAP episode logs here.
    pub record: Option<PathBuf>,
    /// Print the summary as JSON instead of a table.
    pub json: bool,
    /// Where to play.
    pub wad: WadArgs,
}

/// A runtime for zenoh's I/O while the evaluation plays on this thread.
fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|source| Error::Io { what: "cannot start the async runtime".into(), source })
}

fn json(value: &impl Serialize) -> Result<String> {
    serde_json::to_string_pretty(value).map_err(|e| Error::Run(format!("cannot write the summary as JSON: {e}")))
}

/// Runs `segdoom eval`: plays the episodes and prints the summary.
pub fn run(args: &EvalRequest) -> Result<()> {
    if args.bots_only {
        return run_bots(args);
    }
    if args.checkpoint.is_none() && !args.random {
        return Err(Error::Run(
            "say what plays: --checkpoint RUN_DIR (a trained policy), --random or --bots-only".into(),
        ));
    }
    let default = match &args.checkpoint {
        Some(dir) => Source::File(dir.join("config.toml")),
        None => Source::Preset(DEFAULT_PRESET.into()),
    };
    let mut wad = Ok(());
    let loaded = args.run.load(default, Maps::Needed, |c| {
        if let Some(n) = args.envs {
            c.actor.envs = n;
        }
        c.actor.seed = args.seed;
        c.actor.deterministic = !args.stochastic;
        c.actor.policy = if args.random { PolicyKind::Random } else { PolicyKind::Network };
        wad = args.wad.apply(c);
        if args.segmenter.is_some()
            && let segdoom_actor::env::EnvConfig::Doom(d) = &mut c.actor.env
        {
            d.ss_source = segdoom_actor::segment::SsSource::Model;
        }
    })?;
    wad?;
    let segmenter = match &args.segmenter {
        Some(given) => {
            let segdoom_actor::env::EnvConfig::Doom(d) = &loaded.config.actor.env else {
                return Err(Error::Run(format!(
                    "--segmenter predicts ViZDoom masks, and this config plays {:?}",
                    loaded.config.run
                )));
            };
            if d.representation == segdoom_policy::spec::Representation::Rgb {
                return Err(Error::Run(
                    "--segmenter: this policy sees RGB only (representation = \"rgb\"); predicted masks change nothing"
                        .into(),
                ));
            }
            let device = segdoom_policy::parse_device(&loaded.config.actor.device)?;
            Some(segdoom_segmenter::jobs::load(given, args.segmenter_backbone, device, false)?)
        }
        None => None,
    };
    // Its own loopback router unless the command line says where the bus
    // is (the run's [bus] is where it trained, maybe a router long gone).
    let mut bus = args.run.bus.as_role(segdoom_common::tls::Role::Actor);
    if bus.connect.is_empty() && bus.listen.is_empty() && bus.zenoh_config.is_none() && bus.tls.is_none() {
        bus = BusArgs {
            mode: Some(Mode::Router),
            listen: vec![free_loopback_endpoint()?],
            no_multicast_scouting: true,
            ..bus
        };
    }
    let runtime = runtime()?;
    let _guard = runtime.enter();
    let session = runtime.block_on(bus.open())?;
    let (trigger, shutdown) = Shutdown::new();
    runtime.block_on(async { trigger_on_signals(trigger) });
    let job = EvalJob {
        actor: loaded.config.actor.clone(),
        checkpoint: args.checkpoint.as_deref(),
        episodes: args.episodes,
        out: args.out.as_deref(),
        progress: !args.json,
        record: args.record.as_deref(),
    };
    // The model moves onto the service's thread (tch modules are Send, not Sync).
    let eps = match segmenter {
        None => evaluate(&job, &session, &shutdown),
        Some(model) => {
            let (stop_service, service_shutdown) = Shutdown::new();
            let config = segdoom_segmenter::serve::ServeConfig {
                run: RunId::new(eval_run())?,
                id: segdoom_common::keys::ComponentId::new("eval".to_string())?,
                // Only this evaluation's envs ask, one frame each per step:
                // a batch of all of them is complete, and waiting for more
                // would add max_wait to every step.
                max_batch: (loaded.config.actor.envs as usize).max(1),
                max_wait: Duration::from_millis(5),
                stats_interval_s: 10.0,
                max_requests: None,
            };
            std::thread::scope(|s| {
                let (session, service_shutdown) = (&session, &service_shutdown);
                let service =
                    s.spawn(move || segdoom_segmenter::serve::serve(session, &model, &config, service_shutdown));
                let eps = evaluate(&job, session, &shutdown);
                stop_service.trigger();
                let report =
                    service.join().map_err(|_| Error::Run("the segmentation service thread panicked".into()))??;
                tracing::info!(frames = report.frames, mean_batch = report.mean_batch, "segmentation service stopped");
                Ok::<_, Error>(eps)
            })?
        }
    };
    let _ = runtime.block_on(async { session.close().await });
    let eps = eps?;
    let policy = match &args.checkpoint {
        Some(d) => format!("checkpoint {}", d.display()),
        None => "random".into(),
    };
    let s = EvalSummary::of(policy, &eps);
    if args.json {
        println!("{}", json(&s)?);
    } else {
        println!("policy            {}", s.policy);
        if let segdoom_actor::env::EnvConfig::Doom(d) = &loaded.portable.actor.env {
            let wad = d.game.wad.as_ref().map_or("vizdoom's multi_deathmatch.wad".into(), |w| w.display().to_string());
            println!("map               {wad} {}", d.game.map);
        }
        println!("episodes          {}", s.episodes);
        println!("frags / episode   {:.2} ± {:.2} (standard error)", s.frags_mean, s.frags_stderr);
        println!("deaths / episode  {:.2}", s.deaths_mean);
        println!("damage / episode  {:.1}", s.damage_mean);
        println!("return / episode  {:.2}", s.return_mean);
        println!("shotgun share     {:.1} %", 100.0 * s.shotgun_share);
        if let Some(m) = s.online_miou {
            println!("online mIoU       {:.3} (served masks against the ground truth)", m);
        }
    }
    Ok(())
}

/// `segdoom eval --bots-only`: the bot-only baseline on the config's game.
fn run_bots(args: &EvalRequest) -> Result<()> {
    let mut wad = Ok(());
    let loaded = args.run.load(Source::Preset(DEFAULT_PRESET.into()), Maps::Needed, |c| {
        if let Some(n) = args.envs {
            c.actor.envs = n;
        }
        wad = args.wad.apply(c);
    })?;
    wad?;
    let segdoom_actor::env::EnvConfig::Doom(d) = &loaded.config.actor.env else {
        return Err(Error::Run(format!(
            "--bots-only plays ViZDoom and the config plays {:?}: choose a ViZDoom preset or config",
            loaded.config.run
        )));
    };
    let (trigger, shutdown) = Shutdown::new();
    let runtime = runtime()?;
    runtime.block_on(async { trigger_on_signals(trigger) });
    let job = BotsJob {
        game: d.game.clone(),
        envs: loaded.config.actor.envs,
        episodes: args.episodes,
        seed: args.seed,
        out: args.out.as_deref(),
        progress: !args.json,
    };
    let eps = evaluate_bots(&job, &shutdown)?;
    let s = BotsSummary::of(&eps);
    if args.json {
        println!("{}", json(&s)?);
        return Ok(());
    }
    if let segdoom_actor::env::EnvConfig::Doom(d) = &loaded.portable.actor.env {
        let wad = d.game.wad.as_ref().map_or("vizdoom's multi_deathmatch.wad".into(), |w| w.display().to_string());
        println!("map               {wad} {}", d.game.map);
    }
    println!("policy            {BOTS} ZCajun bots, best bot's frags", BOTS = segdoom_actor::bots::BOTS);
    println!("episodes          {}", s.episodes);
    println!("frags / episode   {:.2} ± {:.2} (standard error)", s.frags_mean, s.frags_stderr);
    println!("best episode      {}", s.frags_max);
    let per_bot = s.bot_frags_mean.iter().map(|f| format!("{f:.2}")).collect::<Vec<_>>().join(" ");
    println!("each bot's mean   {per_bot}");
    println!("observer          {} frags, {} deaths (the protocol wants 0 and 0)", s.observer_frags, s.observer_deaths);
    Ok(())
}
