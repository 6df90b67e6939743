//! The roles as standalone services: `segdoom actor`, `segdoom learner`,
//! `segdoom router`, and `segdoom status` to see them.

use std::path::PathBuf;

use segdoom_cluster::args::RunArgs;
use segdoom_cluster::process::{self, Process};
use segdoom_cluster::role::{self, ActorFlags, LearnerFlags};
use segdoom_common::keys::ComponentKind;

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
    let flags = ActorFlags { id: args.id, envs: args.envs, seed: args.seed, steps: args.steps };
    let process = Process { stop_on_stdin_eof: args.stop_on_stdin_eof, json: false };
    Ok(process::main(role::resolve_actor(&args.run, &flags)?, process)?)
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

/// Runs the learner until `total_steps` or Ctrl-C/SIGTERM; leaves a checkpoint.
pub fn learner(args: LearnerArgs) -> anyhow::Result<()> {
    let flags = LearnerFlags { run_dir: args.dir.run_dir, resume: args.dir.resume, total_steps: args.dir.total_steps };
    let process = Process { stop_on_stdin_eof: args.stop_on_stdin_eof, json: false };
    Ok(process::main(role::resolve_learner(&args.run, &flags)?, process)?)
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
    Ok(segdoom_cluster::router::main(&args.bus, args.stop_on_stdin_eof)?)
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
    Ok(segdoom_cluster::status::show(&args.bus, &args.run, &args.wait, args.timeout, args.json)?)
}
