//! `segdoom train` (the local launcher: a learner and N actor processes on
//! loopback) and `segdoom eval` (episodes with a checkpoint or a random policy).

use std::path::PathBuf;

use anyhow::Context;
use segdoom_cluster::args::{RunArgs, WadArgs};
use segdoom_cluster::eval::EvalRequest;
use segdoom_cluster::launch::TrainFlags;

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
    let flags = TrainFlags {
        run_dir: args.dir.run_dir,
        resume: args.dir.resume,
        total_steps: args.dir.total_steps,
        actors: args.actors,
    };
    // The roles run as this binary's `learner` and `actor` subcommands.
    let exe = std::env::current_exe().context("the segdoom binary")?;
    segdoom_cluster::launch::main(&args.run, &flags, &args.wad, exe)?;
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
    let request = EvalRequest {
        run: args.run,
        checkpoint: args.checkpoint,
        random: args.random,
        bots_only: args.bots_only,
        segmenter: args.segmenter,
        segmenter_backbone: args.segmenter_backbone,
        episodes: args.episodes,
        envs: args.envs,
        stochastic: args.stochastic,
        seed: args.seed,
        out: args.out,
        record: args.record,
        json: args.json,
        wad: args.wad,
    };
    Ok(segdoom_cluster::eval::run(&request)?)
}
