//! `segdoom segmenter`: train DeepLabV3 on episode-log datasets, score it
//! (per-class IoU, the thesis' table), and serve batched masks to actors.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use segdoom_bench::DeviceArgs;
use segdoom_cluster::args::RunArgs;
use segdoom_cluster::config::{Maps, Source};
use segdoom_common::keys::{ComponentId, RunId};
use segdoom_common::shutdown::{Shutdown, trigger_on_signals};
use segdoom_segmenter::data::Dataset;
use segdoom_segmenter::eval::{IouRow, confusion, table};
use segdoom_segmenter::model::{Backbone, ModelSpec, Segmenter};
use segdoom_segmenter::serve::{
    DEFAULT_QUEUE_MIB, DEFAULT_REQUEST_TIMEOUT, Limits, MAX_REQUEST_BYTES, ServeConfig, serve_with,
};
use segdoom_segmenter::train::{TrainOptions, train};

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
    /// Loads `--model`, else `fallback` (the run config's), in bfloat16 with
    /// `--bf16` or `bf16`.
    fn load(&self, fallback: Option<&std::path::Path>, bf16: bool) -> anyhow::Result<Segmenter> {
        let Some(given) = self.model.as_deref().or(fallback) else {
            bail!("say which model: --model FILE|DIR (or `model` in the run config's [segmenter])");
        };
        crate::train_cmd::load_segmenter(given, self.backbone, self.device.apply()?, self.bf16 || bf16)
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

fn open_data(paths: &[PathBuf]) -> anyhow::Result<Dataset> {
    let data = Dataset::open(paths)?;
    tracing::info!(
        frames = data.len(),
        episodes = data.episodes(),
        size = format!("{}x{}", data.width, data.height),
        encoded_mb = format!("{:.1}", data.encoded_bytes() as f64 / 1e6),
        "dataset"
    );
    Ok(data)
}

fn bar(len: u64, template: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()).progress_chars("=> "),
    );
    bar
}

fn signals() -> anyhow::Result<(tokio::runtime::Runtime, Shutdown)> {
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let (trigger, shutdown) = Shutdown::new();
    runtime.block_on(async { trigger_on_signals(trigger) });
    Ok((runtime, shutdown))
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
    let device = a.device.apply()?;
    let data = open_data(&a.data)?;
    let options = TrainOptions {
        spec: ModelSpec {
            input: a.input,
            head_channels: a.head_channels.unwrap_or(a.backbone.default_head_channels()),
            ..ModelSpec::new(a.backbone)
        },
        epochs: a.epochs,
        batch: a.batch,
        lr: a.lr,
        lr_end: a.lr_end,
        val_fraction: a.val_fraction,
        seed: a.seed,
        max_minutes: a.max_minutes,
        init: a.init.clone(),
        replace_head: a.replace_head,
    };
    let (_runtime, shutdown) = signals()?;
    let progress =
        if a.json { ProgressBar::hidden() } else { bar(0, "{elapsed_precise} [{bar:30}] {pos}/{len} steps {msg}") };
    let mut last_miou = None;
    let report = train(&data, &a.out, &options, a.resume, device, &shutdown, &mut |p| {
        progress.set_length(p.total_steps);
        progress.set_position(p.step);
        if p.val_miou.is_some() {
            last_miou = p.val_miou;
        }
        let miou = last_miou.map_or(String::new(), |m| format!(", held-out mIoU {m:.3}"));
        progress.set_message(format!("epoch {} loss {:.4} lr {:.1e}{miou}", p.epoch, p.loss, p.lr));
    })?;
    progress.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "{} steps, {} epochs, {:.0} s, {:.1} training frames/s ({} train / {} held-out frames){}",
        report.steps,
        report.epochs,
        report.seconds,
        report.frames_per_second,
        report.frames.0,
        report.frames.1,
        if report.stopped_early { "; stopped early, --resume continues" } else { "" }
    );
    if let Some(v) = &report.val {
        print!("{}", table(&[v.clone(), IouRow::thesis_map1()]));
    }
    println!("model: {}", a.out.join("model.safetensors").display());
    Ok(())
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
    let model = a.model.load(None, false)?;
    let data = open_data(&a.data)?;
    let indices: Vec<usize> = match a.split.as_str() {
        "all" => (0..data.len()).collect(),
        side => {
            let (train, val) = data.split(a.val_fraction, a.seed);
            if side == "val" { val } else { train }
        }
    };
    if indices.is_empty() {
        bail!("no frames on the {} side of the split", a.split);
    }
    let progress = if a.json {
        ProgressBar::hidden()
    } else {
        bar(indices.len() as u64, "{elapsed_precise} [{bar:30}] {pos}/{len} frames")
    };
    let c = confusion(&model, &data, &indices, a.batch, &mut |n| progress.set_position(n as u64))?;
    progress.finish_and_clear();
    let name = a
        .name
        .clone()
        .unwrap_or_else(|| a.data[0].file_stem().map_or_else(|| "data".into(), |s| s.to_string_lossy().into_owned()));
    let row = IouRow::new(&name, indices.len(), &c);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&row)?);
    } else {
        print!("{}", table(&[row, IouRow::thesis_map1()]));
    }
    Ok(())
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
    let loaded = a.run.load(Source::Defaults, Maps::NotNeeded, |_| {})?;
    let section = &loaded.config.segmenter;
    let max_wait_ms = a.max_wait_ms.or(section.max_wait_ms).unwrap_or(5.0);
    if !(0.0..=10_000.0).contains(&max_wait_ms) {
        bail!("--max-wait-ms {max_wait_ms}: use 0 to 10000");
    }
    let model = a.model.load(section.model.as_deref(), section.bf16)?;
    let config = ServeConfig {
        run: RunId::new(loaded.config.run.clone())?,
        id: ComponentId::new(a.id.clone())?,
        max_batch: a.max_batch.or(section.max_batch).unwrap_or(32).max(1),
        max_wait: Duration::from_secs_f64(max_wait_ms / 1e3),
        stats_interval_s: a.stats_interval_s,
        max_requests: a.max_requests,
    };
    let limits = Limits {
        queue_bytes: (a.queue_mib.or(section.queue_mib).unwrap_or(DEFAULT_QUEUE_MIB) as usize) << 20,
        request_timeout: a
            .request_timeout_ms
            .or(section.request_timeout_ms)
            .map_or(DEFAULT_REQUEST_TIMEOUT, Duration::from_millis),
    };
    if limits.request_timeout <= config.max_wait {
        tracing::warn!(
            request_timeout_ms = limits.request_timeout.as_millis() as u64,
            max_wait_ms,
            "requests time out before a batch stops waiting for more: most will be answered \"deadline passed\""
        );
    }
    let (runtime, shutdown) = signals()?;
    let _guard = runtime.enter();
    let mut bus = a.run.bus(&loaded.config).as_role(segdoom_common::tls::Role::Segmenter);
    // zenoh drops what is larger than any request worth decoding before it
    // fills memory (its default takes up to 1 GiB).
    bus.max_message_bytes = Some(MAX_REQUEST_BYTES);
    let session = runtime.block_on(bus.open_patiently(crate::roles_cmd::BUS_PATIENCE)).context("the bus")?;
    let report = serve_with(&session, &model, &config, &limits, &shutdown);
    let _ = runtime.block_on(async { session.close().await });
    let report = report?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        tracing::info!(
            requests = report.requests,
            frames = report.frames,
            errors = report.errors,
            rejected_queue_full = report.rejected_queue_full,
            expired = report.expired,
            mean_batch = format!("{:.1}", report.mean_batch),
            p50_ms = format!("{:.1}", report.latency_ms.p50),
            p99_ms = format!("{:.1}", report.latency_ms.p99),
            "segmentation service stopped"
        );
    }
    Ok(())
}
