//! The roles as standalone services: `segdoom actor`, `segdoom learner`,
//! `segdoom router`, and `segdoom status` to see them.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use segdoom_cluster::args::RunArgs;
use segdoom_cluster::config::{Maps, Source};
use segdoom_common::keys::{self, ComponentId, ComponentKind, RunId};
use segdoom_common::shutdown::Shutdown;
use segdoom_common::tls::Role;

/// How long a role keeps trying to reach its router before it gives up.
pub const BUS_PATIENCE: Duration = Duration::from_secs(60);

/// A runtime for one role: two workers (zenoh's I/O), the role's own work
/// runs on a blocking thread.
pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

use segdoom_common::shutdown::stop_signals;

/// `segdoom actor` arguments.
#[derive(Debug, clap::Args)]
pub struct ActorArgs {
    #[command(flatten)]
    run: RunArgs,
    /// This actor's id in its keys [default: SEGDOOM_ACTOR_ID, else the host
    /// name and a short random suffix]. Its seed derives from the run's and
    /// the id: replicas never play the same games, an id replays its games.
    #[arg(long)]
    id: Option<String>,
    /// Environments in this process [default: the config's, or 4].
    #[arg(long)]
    envs: Option<u32>,
    /// Stop after this many steps per environment [default: run until Ctrl-C].
    #[arg(long)]
    steps: Option<u64>,
    /// The run's seed, from which this actor's derives [default: the config's, or 0].
    #[arg(long)]
    seed: Option<u64>,
    /// Stop when standard input closes (how `segdoom train` stops its roles,
    /// and why they stop if it dies).
    #[arg(long, hide = true)]
    stop_on_stdin_eof: bool,
}

/// Runs the actor until `--steps` or Ctrl-C/SIGTERM.
pub fn actor(args: ActorArgs) -> anyhow::Result<()> {
    // Without a config: every default (4 deathmatches on vizdoom's bundled map).
    let loaded = args.run.load(Source::Defaults, Maps::Needed, |c| {
        if let Some(n) = args.envs {
            c.actor.envs = n;
        }
        if let Some(s) = args.seed {
            c.actor.seed = s;
        }
    })?;
    let id = match args.id.clone().or_else(|| loaded.config.actor.id.clone()) {
        Some(id) => ComponentId::new(id)?,
        None => keys::default_actor_id()?,
    };
    let config = segdoom_cluster::role::actor(&loaded.config, &id);
    let bus = args.run.bus(&loaded.config).as_role(Role::Actor);
    let runtime = runtime()?;
    let report = runtime.block_on(async {
        let session = bus.open_patiently(BUS_PATIENCE).await?;
        let (trigger, shutdown) = Shutdown::new();
        stop_signals(trigger, args.stop_on_stdin_eof);
        let steps = args.steps;
        let (report, session) = tokio::task::spawn_blocking(move || {
            (segdoom_cluster::role::run_actor(&config, &session, steps, &shutdown), session)
        })
        .await
        .context("the actor thread panicked")?;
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

/// Where a training run's files go, shared by `learner` and `train`.
#[derive(Debug, clap::Args)]
pub struct RunDirArgs {
    /// Where checkpoints, metrics and TensorBoard files go [default: runs/<run>].
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
    /// Continue from the run directory's checkpoint (same step count).
    #[arg(long)]
    pub resume: bool,
    /// Stop after this many environment steps [default: the config's total_steps].
    #[arg(long)]
    pub total_steps: Option<u64>,
}

/// `segdoom learner` arguments.
#[derive(Debug, clap::Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    run: RunArgs,
    #[command(flatten)]
    dir: RunDirArgs,
    /// Stop when standard input closes (how `segdoom train` stops its roles).
    #[arg(long, hide = true)]
    stop_on_stdin_eof: bool,
}

/// How often a standalone learner logs its progress.
const PROGRESS_EVERY: Duration = Duration::from_secs(30);

/// Runs the learner until `total_steps` or Ctrl-C/SIGTERM; leaves a checkpoint.
pub fn learner(args: LearnerArgs) -> anyhow::Result<()> {
    let loaded =
        args.run.load(args.run.resume_source(args.dir.run_dir.as_deref(), args.dir.resume), Maps::NotNeeded, |c| {
            if let Some(n) = args.dir.total_steps {
                c.learner.ppo.total_steps = n;
            }
        })?;
    let run = RunId::new(loaded.config.run.clone())?;
    let run_dir = args.dir.run_dir.clone().unwrap_or_else(|| segdoom_learner::service::default_run_dir(&run));
    let toml = segdoom_cluster::launch::prepare_run_dir(&loaded, &run_dir, args.dir.resume)?;
    let role = segdoom_cluster::role::learner(&loaded.config, toml, run_dir.clone(), args.dir.resume)?;
    let mut bus = args.run.bus(&loaded.config).as_role(Role::Learner);
    // zenoh drops what is far beyond the learner's limit before it fills
    // memory; up to twice the limit arrives, to be refused and counted.
    bus.max_message_bytes = Some((loaded.config.learner.max_message_mib as usize) << 21);
    let runtime = runtime()?;
    let progress = runtime.block_on(async {
        let session = bus.open_patiently(BUS_PATIENCE).await?;
        let (trigger, shutdown) = Shutdown::new();
        stop_signals(trigger, args.stop_on_stdin_eof);
        tracing::info!(run = %role.run, dir = %role.run_dir.display(), total_steps = role.config.ppo.total_steps, "learner starting");
        let (progress, session) = tokio::task::spawn_blocking(move || {
            // `docker compose logs -f learner` has no terminal: plain lines
            // with what a bar would show, and samples/s between them.
            let mut lines = segdoom_cluster::progress::Lines::new(PROGRESS_EVERY);
            let total = role.config.ppo.total_steps;
            let p = segdoom_cluster::role::run_learner(&role, &session, &shutdown, &mut |p| {
                lines.sample(&segdoom_cluster::progress::Sample {
                    steps: p.steps,
                    total,
                    updates: p.updates,
                    version: p.version,
                    ep_rew_mean: p.ep_rew_mean,
                    frags: None,
                });
            });
            (p, session)
        })
        .await
        .context("the learner thread panicked")?;
        let _ = session.close().await;
        anyhow::Ok(progress?)
    })?;
    tracing::info!(
        steps = progress.steps,
        updates = progress.updates,
        ep_rew_mean = progress.ep_rew_mean.map_or("-".into(), |r| format!("{r:.2}")),
        metrics = %run_dir.join("metrics.csv").display(),
        "training stopped"
    );
    Ok(())
}

/// `segdoom router` arguments.
#[derive(Debug, clap::Args)]
pub struct RouterArgs {
    #[command(flatten)]
    bus: segdoom_common::bus::BusArgs,
    /// Stop when standard input closes.
    #[arg(long, hide = true)]
    stop_on_stdin_eof: bool,
}

/// Routes until Ctrl-C/SIGTERM.
pub fn router(args: RouterArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let (trigger, shutdown) = Shutdown::new();
        stop_signals(trigger, args.stop_on_stdin_eof);
        segdoom_cluster::router::run(&args.bus, shutdown).await
    })?;
    Ok(())
}

/// `segdoom status` arguments.
#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    /// The run to show.
    #[arg(long, default_value = "default")]
    run: String,
    /// Exit 0 once at least one role of each of these kinds is live (and
    /// non-zero at --timeout): what a healthcheck or a script waits on.
    #[arg(long, value_enum, num_args = 1..)]
    wait: Vec<ComponentKind>,
    /// Seconds to wait for the router and the roles.
    #[arg(long, default_value_t = 10.0)]
    timeout: f64,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    bus: segdoom_common::bus::BusArgs,
}

/// Prints the live roles of a run.
pub fn status(args: StatusArgs) -> anyhow::Result<()> {
    let run = RunId::new(args.run.clone())?;
    if !(args.timeout > 0.0 && args.timeout <= 86_400.0) {
        anyhow::bail!("--timeout {}: give a number of seconds from 0 to 86400", args.timeout);
    }
    let status = segdoom_cluster::status::wait_for(&args.bus, &run, &args.wait, Duration::from_secs_f64(args.timeout))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&status)?);
    } else {
        print!("{}", status.table());
    }
    Ok(())
}
