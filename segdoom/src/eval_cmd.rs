//! `segdoom eval`: play N episodes with a trained checkpoint (or a random
//! policy) and report frags, the thesis' evaluation score (DESIGN.md section 5:
//! 400 episodes, deterministic policy, score = final frag count).
//!
//! The same actor service as in training plays, on a loopback session of its
//! own; a checkpoint's weights are served on `weights/latest` the way the
//! learner serves them, so nothing here is a second code path.

use std::path::{Path, PathBuf};
use std::sync::mpsc::channel;
use std::time::Duration;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use segdoom_actor::acting::PolicyKind;
use segdoom_actor::service::ActorConfig;
use segdoom_common::bus::BusArgs;
use segdoom_common::keys::{self, RunId};
use segdoom_common::shutdown::{Shutdown, trigger_on_signals};
use segdoom_learner::metrics::EpisodeCsv;
use segdoom_proto::v1::EpisodeSummary;
use serde::Serialize;
use zenoh::Wait;

use crate::train_cmd;

/// `segdoom eval` arguments.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// The run's config (the file `segdoom train` took; its `[actor]` part plays).
    #[arg(long, value_name = "FILE", conflicts_with = "preset")]
    config: Option<PathBuf>,
    /// A built-in preset instead of --config (see `segdoom train --help`).
    #[arg(long)]
    preset: Option<String>,
    /// A run directory whose checkpoint plays; its config.toml is used when
    /// neither --config nor --preset is given.
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "random")]
    checkpoint: Option<PathBuf>,
    /// Play uniformly random actions (the baseline every agent must beat).
    #[arg(long)]
    random: bool,
    /// Episodes to play (the thesis used 400).
    #[arg(long, default_value_t = 20)]
    episodes: u64,
    /// Environments in parallel [default: the config's].
    #[arg(long)]
    envs: Option<u32>,
    /// Sample actions from the policy instead of taking the most likely one
    /// (the thesis evaluated deterministically).
    #[arg(long)]
    stochastic: bool,
    /// Seed of the games and of sampling.
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    /// Write one row per episode here (CSV, the columns of episodes.csv).
    #[arg(long, value_name = "CSV")]
    out: Option<PathBuf>,
    /// Record the evaluation into MCAP episode logs in this directory
    /// (capture on: RGB, masks, actions, positions; `segdoom replay` reads them).
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
    /// Print the summary as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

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
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
}

impl EvalSummary {
    fn of(policy: String, eps: &[EpisodeSummary]) -> Self {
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
        }
    }
}

/// Plays `job.episodes` episodes on `session` and returns their summaries.
pub fn evaluate(
    job: &EvalJob<'_>,
    session: &zenoh::Session,
    shutdown: &Shutdown,
) -> anyhow::Result<Vec<EpisodeSummary>> {
    if job.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let mut actor = job.actor.clone();
    // A run of its own, so a training run on the same bus never sees it.
    actor.run = format!("eval-{}", std::process::id());
    actor.id = Some("eval".into());
    actor.rollout_steps = None;
    actor.capture |= job.record.is_some();
    let run = RunId::new(actor.run.clone())?;
    let weights = match job.checkpoint {
        Some(dir) => {
            let (policy, _, state) = segdoom_learner::checkpoint::load(dir, tch::Device::Cpu)?;
            let spec = actor.env.spec().context("the environment")?;
            if policy.spec() != &spec {
                bail!(
                    "the checkpoint in {} is for {:?}, the config's environment needs {spec:?}",
                    dir.display(),
                    policy.spec()
                );
            }
            tracing::info!(version = state.version, steps = state.steps, "evaluating the checkpoint");
            Some(policy.to_weights_message(run.as_str(), state.version)?)
        }
        None => None,
    };
    let _queryable = match weights {
        Some(bytes) => Some(
            session
                .declare_queryable(keys::weights_latest(&run)?)
                .callback(move |q| {
                    let _ = q.reply(q.key_expr().clone(), bytes.clone()).wait();
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("cannot serve the checkpoint's weights: {e}"))?,
        ),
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
        .map_err(|e| anyhow::anyhow!("cannot subscribe to episode summaries: {e}"))?;
    let mut csv = job.out.map(EpisodeCsv::append).transpose()?;
    let bar = if job.progress { ProgressBar::new(job.episodes) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} episodes {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let (stop_actor, actor_shutdown) = Shutdown::new();
    let (stop_recorder, recorder_shutdown) = Shutdown::new();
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
            Some(segdoom_eplog::write::LogWriter::create(dir, run.as_str(), options)?)
        }
        None => None,
    };
    let key = format!("segdoom/{run}/**");
    let mut done = Vec::new();
    let report = std::thread::scope(|s| {
        let rec = recorder.map(|w| {
            s.spawn(|| {
                segdoom_eplog::recorder::record(session, &key, w, &recorder_shutdown, Duration::from_secs(1), None)
            })
        });
        // The recorder subscribes before the first frame.
        std::thread::sleep(Duration::from_millis(if rec.is_some() { 300 } else { 0 }));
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
        let r = handle.join().map_err(|_| anyhow::anyhow!("the actor thread panicked"));
        std::thread::sleep(Duration::from_millis(300));
        stop_recorder.trigger();
        if let Some(rec) = rec {
            let written = rec.join().map_err(|_| anyhow::anyhow!("the recorder thread panicked"))??;
            tracing::info!(files = ?written.written.files, messages = written.written.messages, "recorded");
        }
        r
    });
    bar.finish_and_clear();
    report??;
    if (done.len() as u64) < job.episodes && !shutdown.is_triggered() {
        bail!("the actor stopped after {} of {} episodes", done.len(), job.episodes);
    }
    Ok(done)
}

/// Runs `segdoom eval`.
pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let config_path = match (&args.config, &args.checkpoint) {
        (None, Some(dir)) if args.preset.is_none() => Some(dir.join("config.toml")),
        (c, _) => c.clone(),
    };
    if args.checkpoint.is_none() && !args.random {
        bail!("say what plays: --checkpoint RUN_DIR (a trained policy) or --random");
    }
    let (config, _) = train_cmd::load_config(config_path.as_deref(), args.preset.as_deref())?;
    let mut actor = config.actor;
    if let Some(n) = args.envs {
        actor.envs = n;
    }
    actor.seed = args.seed;
    actor.deterministic = !args.stochastic;
    actor.policy = if args.random { PolicyKind::Random } else { PolicyKind::Network };
    segdoom_common::config::Validate::validate(&actor)?;
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let _guard = runtime.enter();
    let endpoint = train_cmd::loopback_endpoint()?;
    let session = runtime.block_on(BusArgs::loopback(vec![endpoint], vec![]).open())?;
    let (trigger, shutdown) = Shutdown::new();
    runtime.block_on(async { trigger_on_signals(trigger) });
    let job = EvalJob {
        actor,
        checkpoint: args.checkpoint.as_deref(),
        episodes: args.episodes,
        out: args.out.as_deref(),
        progress: !args.json,
        record: args.record.as_deref(),
    };
    let eps = evaluate(&job, &session, &shutdown);
    let _ = runtime.block_on(async { session.close().await });
    let eps = eps?;
    let policy = match &args.checkpoint {
        Some(d) => format!("checkpoint {}", d.display()),
        None => "random".into(),
    };
    let s = EvalSummary::of(policy, &eps);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        println!("policy            {}", s.policy);
        println!("episodes          {}", s.episodes);
        println!("frags / episode   {:.2} ± {:.2} (standard error)", s.frags_mean, s.frags_stderr);
        println!("deaths / episode  {:.2}", s.deaths_mean);
        println!("damage / episode  {:.1}", s.damage_mean);
        println!("return / episode  {:.2}", s.return_mean);
        println!("shotgun share     {:.1} %", 100.0 * s.shotgun_share);
    }
    Ok(())
}
