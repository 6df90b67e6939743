//! `segdoom train` (the local launcher: a learner and N actor processes on
//! loopback) and `segdoom eval` (episodes with a checkpoint or a random policy).

use std::path::PathBuf;

use anyhow::bail;
use segdoom_actor::acting::PolicyKind;
use segdoom_cluster::args::{RunArgs, WadArgs};
use segdoom_cluster::config::{DEFAULT_PRESET, Maps, Source};
use segdoom_cluster::eval::{BotsJob, BotsSummary, EvalJob, EvalSummary, evaluate, evaluate_bots};
use segdoom_common::bus::{BusArgs, Mode, free_loopback_endpoint};
use segdoom_common::shutdown::{Shutdown, trigger_on_signals};

/// `segdoom train` arguments.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    #[command(flatten)]
    run: RunArgs,
    #[command(flatten)]
    dir: crate::roles_cmd::RunDirArgs,
    #[command(flatten)]
    wad: WadArgs,
    /// Actor processes [default: the config's train.actors].
    #[arg(long)]
    actors: Option<u32>,
}

/// Runs training to `total_steps` or Ctrl-C, leaving a checkpoint either way.
pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    let mut wad = Ok(());
    let loaded =
        args.run.load(args.run.resume_source(args.dir.run_dir.as_deref(), args.dir.resume), Maps::Needed, |c| {
            if let Some(n) = args.actors {
                c.train.actors = n;
            }
            if let Some(n) = args.dir.total_steps {
                c.learner.ppo.total_steps = n;
            }
            wad = args.wad.apply(c);
        })?;
    wad?;
    // The launcher's router takes the command line's bus flags only: the
    // run config's [bus] is how roles reach a cluster's router.
    let job = segdoom_cluster::launch::TrainJob {
        loaded,
        run_dir: args.dir.run_dir,
        resume: args.dir.resume,
        bus: args.run.bus,
    };
    let r = segdoom_cluster::launch::train(job)?;
    tracing::info!(
        steps = r.steps,
        updates = r.updates,
        ep_rew_mean = r.ep_rew_mean.map_or("-".into(), |x| format!("{x:.2}")),
        metrics = %r.run_dir.join("metrics.csv").display(),
        checkpoint = %segdoom_learner::checkpoint::dir(&r.run_dir).display(),
        "training stopped"
    );
    Ok(())
}

/// `segdoom eval` arguments.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    run: RunArgs,
    /// A run directory whose checkpoint plays; its config.toml is used when
    /// neither --config nor --preset is given.
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "random")]
    checkpoint: Option<PathBuf>,
    /// Play uniformly random actions (the baseline every agent must beat).
    #[arg(long)]
    random: bool,
    /// The thesis' non-neural baseline: 9 built-in ZCajun bots play each
    /// other, watched by a passive, invulnerable observer; the score is the
    /// best bot's frags (the thesis took 4,000 episodes per map). The CSV
    /// gets `frags` (the best bot's) and `bot1_frags` ... `bot9_frags`.
    #[arg(long, conflicts_with_all = ["checkpoint", "random", "stochastic", "record"])]
    bots_only: bool,
    /// Act on masks predicted by this segmentation model instead of the
    /// ground truth (the thesis' "RT" columns): it is served in-process on
    /// the evaluation's own bus by the code of `segmenter serve`, and the
    /// online mIoU against the ground truth is reported beside the frags. A
    /// training run's directory or model file, or a torchvision export with
    /// --segmenter-backbone.
    #[arg(long, value_name = "FILE|DIR", conflicts_with = "bots_only")]
    segmenter: Option<PathBuf>,
    /// The backbone of a torchvision export given to --segmenter (segdoom's
    /// own files carry theirs).
    #[arg(long, value_enum, requires = "segmenter")]
    segmenter_backbone: Option<segdoom_segmenter::model::Backbone>,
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
    /// Where to play: the thesis evaluated its Map 1 agents on every map.
    #[command(flatten)]
    wad: WadArgs,
}

/// Runs `segdoom eval`.
pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    if args.bots_only {
        return eval_bots(args);
    }
    if args.checkpoint.is_none() && !args.random {
        bail!("say what plays: --checkpoint RUN_DIR (a trained policy), --random or --bots-only");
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
                bail!("--segmenter predicts ViZDoom masks, and this config plays {:?}", loaded.config.run);
            };
            if d.representation == segdoom_policy::spec::Representation::Rgb {
                bail!(
                    "--segmenter: this policy sees RGB only (representation = \"rgb\"); predicted masks change nothing"
                );
            }
            let device = segdoom_policy::parse_device(&loaded.config.actor.device)?;
            Some(load_segmenter(given, args.segmenter_backbone, device, false)?)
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
    let runtime = crate::roles_cmd::runtime()?;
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
                run: segdoom_common::keys::RunId::new(segdoom_cluster::eval::eval_run())?,
                id: segdoom_common::keys::ComponentId::new("eval".to_string())?,
                // Only this evaluation's envs ask, one frame each per step:
                // a batch of all of them is complete, and waiting for more
                // would add max_wait to every step.
                max_batch: (loaded.config.actor.envs as usize).max(1),
                max_wait: std::time::Duration::from_millis(5),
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
                    service.join().map_err(|_| anyhow::anyhow!("the segmentation service thread panicked"))??;
                tracing::info!(frames = report.frames, mean_batch = report.mean_batch, "segmentation service stopped");
                anyhow::Ok(eps)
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
        println!("{}", serde_json::to_string_pretty(&s)?);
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
fn eval_bots(args: EvalArgs) -> anyhow::Result<()> {
    let mut wad = Ok(());
    let loaded = args.run.load(Source::Preset(DEFAULT_PRESET.into()), Maps::Needed, |c| {
        if let Some(n) = args.envs {
            c.actor.envs = n;
        }
        wad = args.wad.apply(c);
    })?;
    wad?;
    let segdoom_actor::env::EnvConfig::Doom(d) = &loaded.config.actor.env else {
        bail!(
            "--bots-only plays ViZDoom and the config plays {:?}: choose a ViZDoom preset or config",
            loaded.config.run
        );
    };
    let (trigger, shutdown) = Shutdown::new();
    let runtime = crate::roles_cmd::runtime()?;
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
        println!("{}", serde_json::to_string_pretty(&s)?);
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

/// A segmentation model from a file or a training run's directory (its
/// `best.safetensors`, else its `model.safetensors`); `backbone` for a
/// torchvision export, which carries none.
pub(crate) fn load_segmenter(
    given: &std::path::Path,
    backbone: Option<segdoom_segmenter::model::Backbone>,
    device: tch::Device,
    bf16: bool,
) -> anyhow::Result<segdoom_segmenter::model::Segmenter> {
    use segdoom_segmenter::model::{ModelSpec, Segmenter};
    let path = if given.is_dir() { given.join("best.safetensors") } else { given.to_path_buf() };
    let path = if path.exists() || !given.is_dir() { path } else { given.join("model.safetensors") };
    let mut model = Segmenter::load(&path, backbone.map(ModelSpec::new), device)?;
    if bf16 {
        model.use_bf16();
    }
    Ok(model)
}
