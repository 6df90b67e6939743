//! `segdoom segmenter`: train DeepLabV3 on episode-log datasets, score it
//! (per-class IoU, the thesis' table), and serve batched masks to actors.

use std::path::PathBuf;

use anyhow::bail;
use segdoom_bench::DeviceArgs;
use segdoom_cluster::args::RunArgs;
use segdoom_cluster::process::{self, Process};
use segdoom_cluster::role::{self, SegmenterFlags};
use segdoom_segmenter::jobs::{self, EvalJob, Split, TrainJob};
use segdoom_segmenter::model::{Backbone, Segmenter};

/// `segdoom segmenter` jobs.
#[derive(Debug, clap::Subcommand)]
pub enum SegmenterCommand {
    /// Train DeepLabV3 on recorded frames (RGB + ground-truth SS), the thesis
    /// recipe by default: rows 0-119, ImageNet mean/std, Adam 1e-4 decaying
    /// exponentially to 1e-5, batch 32, cross-entropy, 90/10 split, 20
    /// epochs, a checkpoint per epoch. Ctrl-C (or --max-minutes) stops with a
    /// checkpoint that --resume continues.
    Train(TrainArgs),
    /// Per-class IoU and mIoU of a model on recorded frames, in the layout of
    /// the thesis' IoU table (classes absent from prediction and truth: NaN).
    Eval(EvalArgs),
    /// Serve masks on segdoom/<run>/segment to every actor with
    /// `ss_source = "model"`, batching their requests dynamically.
    Serve(ServeArgs),
}

/// Where a model comes from.
#[derive(Debug, clap::Args)]
pub struct ModelArgs {
    /// A model file: `model.safetensors`/`best.safetensors` of a training run
    /// (or the run directory itself: its `best.safetensors`, else its
    /// `model.safetensors`), or a torchvision export
    /// (python/segmenter/export_torchvision.py) with --backbone.
    /// (`segmenter serve` also takes it from the run config's `[segmenter]`.)
    #[arg(long, value_name = "FILE|DIR")]
    model: Option<PathBuf>,
    /// The backbone of a torchvision export (segdoom files carry theirs).
    #[arg(long, value_enum)]
    backbone: Option<Backbone>,
    #[command(flatten)]
    device: DeviceArgs,
    /// Compute in bfloat16 (weights converted on load): ~2x the frames/s on
    /// CPUs with AMX and on GPUs; masks may differ from float32's where two
    /// classes are nearly tied.
    #[arg(long)]
    bf16: bool,
}

impl ModelArgs {
    /// Loads `--model` on `--device`, in bfloat16 with `--bf16`.
    fn load(&self) -> anyhow::Result<Segmenter> {
        let Some(given) = self.model.as_deref() else {
            bail!("say which model: --model FILE|DIR (or `model` in the run config's [segmenter])");
        };
        Ok(jobs::load(given, self.backbone, self.device.apply()?, self.bf16)?)
    }
}

/// `segdoom segmenter train` arguments.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Episode logs (.mcap files or directories of them) with RGB and
    /// ground-truth masks: `segdoom eval --record DIR`, `segdoom recorder`,
    /// or `segdoom replay dataset`.
    #[arg(long, required = true, num_args = 1.., value_name = "MCAP|DIR")]
    data: Vec<PathBuf>,
    /// Output directory (models, metrics.csv, tb/, checkpoint/).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Continue the run in --out from its checkpoint, with the options it
    /// started with (all training flags but --max-minutes are ignored) on
    /// the same --data.
    #[arg(long)]
    resume: bool,
    /// Backbone (thesis: resnet101; mobilenet_v3_large is torchvision's light
    /// one; small, a five-layer dilated CNN, is what trains in minutes on a CPU).
    #[arg(long, value_enum, default_value = "resnet101")]
    backbone: Backbone,
    /// Network input ROWSxCOLS: the rows above the status bar are resized to
    /// this (e.g. 60x128 trains four times faster than 120x256) [default:
    /// the frames' own size].
    #[arg(long, value_name = "ROWSxCOLS", value_parser = parse_size)]
    input: Option<[u32; 2]>,
    /// Channels per ASPP branch [default: 256, torchvision's; 64 for small].
    #[arg(long)]
    head_channels: Option<u32>,
    /// Passes over the training frames (thesis: 20).
    #[arg(long, default_value_t = 20)]
    epochs: u32,
    /// Frames per step (thesis: 32).
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Initial learning rate (thesis: 1e-4).
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// Final learning rate, reached exponentially (thesis: ~1e-5).
    #[arg(long, default_value_t = 1e-5)]
    lr_end: f64,
    /// Share of frames held out, in blocks of 50 consecutive frames (thesis: 0.1).
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    /// Seeds the split, shuffles and initial weights.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Stop after this many minutes, with a checkpoint (--resume continues).
    #[arg(long)]
    max_minutes: Option<f64>,
    /// Start from these weights (a torchvision export of the same backbone,
    /// e.g. pretrained ones you converted, or a segdoom model).
    #[arg(long, value_name = "FILE")]
    init: Option<PathBuf>,
    /// Load every --init weight by name but the final classifier, which
    /// starts fresh for segdoom's 13 classes: for torchvision's COCO models
    /// (21 classes), exported by python/segmenter/export_torchvision.py
    /// --classes 21 --weights FILE.pth.
    #[arg(long, requires = "init")]
    replace_head: bool,
    #[command(flatten)]
    device: DeviceArgs,
    /// Print the final report as JSON.
    #[arg(long)]
    json: bool,
}

fn parse_size(s: &str) -> Result<[u32; 2], String> {
    let (h, w) = s.split_once('x').ok_or_else(|| format!("{s:?}: write ROWSxCOLS, e.g. 60x128"))?;
    let parse = |v: &str| v.trim().parse::<u32>().ok().filter(|&n| (8..=2048).contains(&n));
    match (parse(h), parse(w)) {
        (Some(h), Some(w)) => Ok([h, w]),
        _ => Err(format!("{s:?}: rows and columns must be whole numbers from 8 to 2048")),
    }
}

/// Runs `segdoom segmenter ...`.
pub fn segmenter(command: SegmenterCommand) -> anyhow::Result<()> {
    match command {
        SegmenterCommand::Train(a) => train_cmd(a),
        SegmenterCommand::Eval(a) => eval_cmd(a),
        SegmenterCommand::Serve(a) => serve_cmd(a),
    }
}

fn train_cmd(a: TrainArgs) -> anyhow::Result<()> {
    let job = TrainJob {
        device: a.device.apply()?,
        data: a.data,
        out: a.out,
        resume: a.resume,
        backbone: a.backbone,
        input: a.input,
        head_channels: a.head_channels,
        epochs: a.epochs,
        batch: a.batch,
        lr: a.lr,
        lr_end: a.lr_end,
        val_fraction: a.val_fraction,
        seed: a.seed,
        max_minutes: a.max_minutes,
        init: a.init,
        replace_head: a.replace_head,
        json: a.json,
    };
    Ok(jobs::run_train(&job)?)
}

/// `segdoom segmenter eval` arguments.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Episode logs with RGB and ground-truth masks (.mcap files or directories).
    #[arg(long, required = true, num_args = 1.., value_name = "MCAP|DIR")]
    data: Vec<PathBuf>,
    /// Which frames: all, or the held-out (val) / training (train) side of the
    /// split `segmenter train` made with --val-fraction and --seed.
    #[arg(long, default_value = "all", value_parser = ["all", "val", "train"])]
    split: String,
    /// The split's held-out share (as in training).
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    /// The split's seed (as in training).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// The row's name in the table [default: the first data path's name].
    #[arg(long)]
    name: Option<String>,
    /// Print JSON (per-class IoU, null for NaN) instead of the table.
    #[arg(long)]
    json: bool,
}

fn eval_cmd(a: EvalArgs) -> anyhow::Result<()> {
    let model = a.model.load()?;
    let job = EvalJob {
        data: a.data,
        split: Split::parse(&a.split)?,
        val_fraction: a.val_fraction,
        seed: a.seed,
        batch: a.batch,
        name: a.name,
        json: a.json,
    };
    Ok(jobs::run_eval(&model, &job)?)
}

/// `segdoom segmenter serve` arguments.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// The run config (its `run` and `[segmenter]`), the run whose actors it
    /// serves (segdoom/<run>/segment; --run), and the bus.
    #[command(flatten)]
    run: RunArgs,
    /// This service's id in stats.
    #[arg(long, default_value = "segmenter")]
    id: String,
    /// Frames per forward pass at most [default: the config's, or 32].
    #[arg(long)]
    max_batch: Option<usize>,
    /// Milliseconds a batch waits for more requests after its first
    /// [default: the config's, or 5].
    #[arg(long)]
    max_wait_ms: Option<f64>,
    /// MiB of requests waiting to be decoded at most (their encoded bytes):
    /// a request that does not fit is answered at once with "segmenter
    /// overloaded: queue full" and counted (rejected_queue_full) [default:
    /// 256].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=65536))]
    queue_mib: Option<u32>,
    /// Milliseconds a request may wait for its batch: one older than this is
    /// answered with "segmenter overloaded: deadline passed" instead of being
    /// computed (rejected_expired). Keep it below the actors'
    /// segment_timeout_s (5 s by default) [default: 4000].
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=600_000))]
    request_timeout_ms: Option<u64>,
    /// Seconds between stats (logged, and published on segdoom/<run>/stats/<id>).
    #[arg(long, default_value_t = 10.0)]
    stats_interval_s: f64,
    /// Stop after this many requests (for benchmarks and tests).
    #[arg(long)]
    max_requests: Option<u64>,
    /// Print the final report as JSON on exit.
    #[arg(long)]
    json: bool,
}

fn serve_cmd(a: ServeArgs) -> anyhow::Result<()> {
    let flags = SegmenterFlags {
        device: a.model.device.apply()?,
        model: a.model.model,
        backbone: a.model.backbone,
        bf16: a.model.bf16,
        id: a.id,
        max_batch: a.max_batch,
        max_wait_ms: a.max_wait_ms,
        queue_mib: a.queue_mib,
        request_timeout_ms: a.request_timeout_ms,
        stats_interval_s: a.stats_interval_s,
        max_requests: a.max_requests,
    };
    let process = Process { stop_on_stdin_eof: false, json: a.json };
    Ok(process::main(role::resolve_segmenter(&a.run, &flags)?, process)?)
}
