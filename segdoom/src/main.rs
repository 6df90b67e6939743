//! The `segdoom` command: parses arguments, starts tracing, and hands each
//! subcommand to its library; errors become one message and exit code 1 here.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

mod codec_cmd;
mod import_cmd;
mod log_cmd;
mod report_cmd;
mod roles_cmd;
mod segmenter_cmd;
mod train_cmd;

use segdoom_bench as bench;

/// segdoom: reinforcement learning in ViZDoom deathmatches from semantic
/// segmentation, as a distributed actor-learner system over zenoh.
#[derive(Debug, Parser)]
#[command(name = "segdoom", version)]
struct Cli {
    /// More logging (-v debug, -vv trace); SEGDOOM_LOG=... overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    /// Log lines as text (colour only on a terminal) or JSON objects, one a
    /// line, for log collectors (the processes `segdoom train` starts log
    /// the same way).
    #[arg(long, value_enum, global = true, env = "SEGDOOM_LOG_FORMAT", default_value_t, value_name = "FORMAT")]
    log_format: segdoom_common::telemetry::LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Write the segdoom.v1 protobuf schema so other tools can decode our messages.
    Schema {
        /// Where to write the encoded google.protobuf.FileDescriptorSet.
        #[arg(long, value_name = "FILE")]
        descriptor_set: PathBuf,
    },
    /// Observation codecs: record real frames and benchmark the codecs on them.
    #[command(subcommand)]
    Codec(CodecCommand),
    /// Run an actor: k games in parallel threads, one batched policy, rollouts
    /// and episode summaries published on segdoom/<run>/..., weights read from
    /// the bus. Stops at --steps or on Ctrl-C/SIGTERM, closing every engine.
    Actor(roles_cmd::ActorArgs),
    /// Run the PPO learner of a run: rollouts in, updates, weights out on
    /// segdoom/<run>/weights; checkpoints and metrics in --run-dir. Ctrl-C
    /// leaves a resumable checkpoint.
    Learner(roles_cmd::LearnerArgs),
    /// Run a zenoh router (every run's roles connect to it); `zenohd` works
    /// as well. Listens on tcp/127.0.0.1:7447 unless --listen; with --tls it
    /// takes only certified roles and enforces who may put what.
    Router(roles_cmd::RouterArgs),
    /// Make the certificates for --tls: a CA and one certificate per role
    /// (router, learner, actor, segmenter, recorder, observer), valid for
    /// --hosts and loopback. Copy ca.pem and a role's .pem/.key to its hosts;
    /// keep ca.key elsewhere.
    Certs(CertsArgs),
    /// Show the live roles of a run (learner, actors, segmenters, recorders)
    /// with their latest stats; --wait ROLE... waits until they are up.
    Status(roles_cmd::StatusArgs),
    /// Train on this machine: the learner and N actors as child processes,
    /// the same roles a cluster runs, on loopback behind one progress bar;
    /// Ctrl-C leaves a resumable checkpoint in the run directory.
    Train(train_cmd::TrainArgs),
    /// Evaluate: play N episodes with a run's checkpoint (deterministic, as the
    /// thesis scored agents) or a random policy, and report frags per episode.
    Eval(train_cmd::EvalArgs),
    /// Record everything a run publishes into MCAP episode logs (zstd chunks,
    /// Foxglove image channels, rotation); Ctrl-C finishes the file.
    Recorder(log_cmd::RecorderArgs),
    /// Use a recording: back onto the bus, episode statistics, heatmaps,
    /// videos, segmentation datasets.
    Replay(log_cmd::ReplayArgs),
    /// Semantic segmentation: train DeepLabV3 on recordings, score it (mIoU),
    /// and serve batched masks to actors (`ss_source = "model"`).
    #[command(subcommand)]
    Segmenter(segmenter_cmd::SegmenterCommand),
    /// Benchmarks with their baselines measured in the same run.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Bring in agents trained elsewhere: `import sb3 MODEL.zip --out RUN`
    /// turns a Stable-Baselines3 PPO agent with the thesis network (the
    /// thesis' published ones) into a run `segdoom eval --checkpoint RUN` plays.
    #[command(subcommand)]
    Import(import_cmd::ImportCommand),
    /// The thesis' tables and figures from a pipeline directory
    /// (`scripts/reproduce --out DIR` fills it): tables/{frags,weapons,miou,
    /// memory}.{md,csv} with the thesis' numbers beside ours,
    /// figures/box-map{1,2,3}.png and figures/heatmaps.png, and a README.md
    /// index naming every cell whose input is missing.
    Report(report_cmd::ReportArgs),
}

/// `segdoom certs` arguments.
#[derive(Debug, clap::Args)]
struct CertsArgs {
    /// Where to write ca.pem, ca.key and <role>.pem/<role>.key.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Host names or addresses roles reach each other at (the router's
    /// above all); comma-separated or repeated. Loopback is always included.
    #[arg(long, value_name = "HOST")]
    hosts: Vec<String>,
    /// Replace certificates already in DIR (every role then needs the new ones).
    #[arg(long)]
    force: bool,
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Agent steps/s of the actor (random policy, and the thesis network on each
    /// representation) beside the raw vizdoom Python loop, and bytes on the
    /// wire per agent step.
    Actor(bench::actor::ActorBenchArgs),
    /// The compressed rollout buffer's memory on real Map 1 play against raw
    /// uint8 and SB3's float32 buffer, and PPO update samples/s against SB3's
    /// PPO.train() on the same samples.
    Learner(bench::learner::LearnerBenchArgs),
    /// End-to-end env frames/s of `segdoom train` on the thesis SS preset
    /// beside SB3's PPO with 4 SubprocVecEnv ViZDoom envs, same rollout,
    /// batch, epochs and threads.
    Train(bench::train::TrainBenchArgs),
    /// Bytes per recorded agent step against the thesis' .npz of the same
    /// frames, and recorder messages/s and MB/s against 8 actors' output.
    Recorder(bench::recorder::RecorderBenchArgs),
    /// Segmentation service frames/s at batch 1, 4, 16 and 32 (forward passes
    /// and the dynamic-batching service with that many concurrent clients),
    /// and actor steps/s with served masks against ground-truth SS.
    Segmenter(bench::segmenter::SegmenterBenchArgs),
}

#[derive(Debug, Subcommand)]
enum CodecCommand {
    /// Record frames (RGB and ground-truth SS) of a real deathmatch into an .npz.
    Record(codec_cmd::RecordArgs),
    /// Bytes per frame and frames/s of every codec, beside the thesis' numpy RLE
    /// and sb3-extra-buffers measured in the same run on the same frames.
    Bench(bench::codec::BenchArgs),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Schema { descriptor_set } => {
            std::fs::write(&descriptor_set, segdoom_proto::FILE_DESCRIPTOR_SET)
                .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", descriptor_set.display()))?;
            tracing::info!(path = %descriptor_set.display(), package = segdoom_proto::PACKAGE, "wrote descriptor set");
            Ok(())
        }
        Command::Codec(CodecCommand::Record(args)) => codec_cmd::record(args),
        Command::Codec(CodecCommand::Bench(args)) => bench::codec::bench(args),
        Command::Actor(args) => roles_cmd::actor(args),
        Command::Learner(args) => roles_cmd::learner(args),
        Command::Router(args) => roles_cmd::router(args),
        Command::Certs(a) => {
            let w = segdoom_cluster::certs::make(&a.out, &a.hosts, a.force)?;
            tracing::info!(dir = %a.out.display(), files = w.files.len(), names = ?w.names, "wrote certificates");
            Ok(())
        }
        Command::Status(args) => roles_cmd::status(args),
        Command::Train(args) => train_cmd::train(args),
        Command::Eval(args) => train_cmd::eval(args),
        Command::Recorder(args) => log_cmd::recorder(args),
        Command::Replay(args) => log_cmd::replay(args),
        Command::Segmenter(c) => segmenter_cmd::segmenter(c),
        Command::Import(c) => import_cmd::import(c),
        Command::Report(args) => report_cmd::report(args),
        Command::Bench(BenchCommand::Actor(args)) => bench::actor::actor(args),
        Command::Bench(BenchCommand::Learner(args)) => bench::learner::learner(args),
        Command::Bench(BenchCommand::Train(args)) => {
            bench::train::train(args, &std::env::current_exe().context("the segdoom binary")?)
        }
        Command::Bench(BenchCommand::Recorder(args)) => bench::recorder::recorder(args),
        Command::Bench(BenchCommand::Segmenter(args)) => bench::segmenter::segmenter(args),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    segdoom_common::telemetry::init_with(cli.verbose, cli.log_format);
    // Before any tensor: every role runs libtorch in this process.
    match segdoom_common::alloc::keep_large_allocations() {
        Some(segdoom_common::alloc::LARGE) => {}
        Some(t) => {
            tracing::info!(mmap_threshold = t, "glibc took a lower mmap threshold; larger tensors page-fault anew")
        }
        None => tracing::info!("the allocator kept its mmap threshold; large tensors page-fault on every step"),
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // The one place an error reaches the user: a plain message, no log
            // decoration, so it reads as what to do next.
            #[allow(clippy::print_stderr)]
            {
                eprintln!("error: {e:#}");
            }
            ExitCode::FAILURE
        }
    }
}
