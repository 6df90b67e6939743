//! `segdoom actor`: one actor process on the bus.

use std::path::PathBuf;

use anyhow::Context;
use segdoom_actor::service::{ActorConfig, ActorReport};
use segdoom_common::bus::BusArgs;
use segdoom_common::config::{Validate, load_toml};
use segdoom_common::shutdown::{Shutdown, trigger_on_signals};

/// `segdoom actor` arguments.
#[derive(Debug, clap::Args)]
pub struct ActorArgs {
    /// Actor config (TOML; see ARCHITECTURE.md). Without one: 4 deathmatches on
    /// vizdoom's bundled map, SS observations, the thesis game and reward.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Run id: the actor's keys are segdoom/<run>/... [default: the config's, or "default"].
    #[arg(long)]
    run: Option<String>,
    /// This actor's id in its keys [default: actor-<pid>].
    #[arg(long)]
    id: Option<String>,
    /// Environments in this process [default: the config's, or 4].
    #[arg(long)]
    envs: Option<u32>,
    /// Stop after this many steps per environment [default: run until Ctrl-C].
    #[arg(long)]
    steps: Option<u64>,
    /// Seed of the environments and the initial network [default: the config's, or 0].
    #[arg(long)]
    seed: Option<u64>,
    /// Stop when standard input closes (how `segdoom train` stops its actors,
    /// and why they stop if it dies).
    #[arg(long, hide = true)]
    stop_on_stdin_eof: bool,
    #[command(flatten)]
    bus: BusArgs,
}

/// Builds the config from the file and the flags.
pub fn config(args: &ActorArgs) -> anyhow::Result<ActorConfig> {
    let mut config = match &args.config {
        Some(path) => load_toml::<ActorConfig>(path)?,
        None => ActorConfig::default(),
    };
    if let Some(run) = &args.run {
        config.run.clone_from(run);
    }
    if args.id.is_some() {
        config.id.clone_from(&args.id);
    }
    if let Some(envs) = args.envs {
        config.envs = envs;
    }
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    config.validate()?;
    Ok(config)
}

/// Runs the actor until `--steps` or Ctrl-C/SIGTERM.
pub fn actor(args: ActorArgs) -> anyhow::Result<()> {
    let config = config(&args)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let report: ActorReport = runtime.block_on(async {
        let session = args.bus.open().await?;
        let (trigger, shutdown) = Shutdown::new();
        if args.stop_on_stdin_eof {
            let t = trigger.clone();
            std::thread::spawn(move || {
                let _ = std::io::copy(&mut std::io::stdin(), &mut std::io::sink());
                tracing::info!("standard input closed: stopping");
                t.trigger();
            });
        }
        trigger_on_signals(trigger);
        let steps = args.steps;
        let report = tokio::task::spawn_blocking(move || {
            let r = segdoom_actor::service::run(&config, &session, steps, &shutdown);
            (r, session)
        })
        .await
        .context("the actor thread panicked")?;
        let (report, session) = report;
        let _ = session.close().await;
        anyhow::Ok(report?)
    })?;
    tracing::info!(
        steps = report.steps,
        seconds = format!("{:.1}", report.seconds),
        steps_per_second = format!("{:.0}", report.steps_per_second()),
        bytes_per_step = format!("{:.0}", report.rollout_bytes as f64 / report.steps.max(1) as f64),
        restarts = report.restarts,
        weights_rejected = report.weights_rejected,
        "done"
    );
    Ok(())
}
