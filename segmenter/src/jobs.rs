//! The `segdoom segmenter train|eval` jobs and loading a model as the
//! commands name it: a dataset opened and logged, a progress bar, the
//! result printed as the thesis' IoU table or as JSON.

use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};
use segdoom_common::shutdown::{Shutdown, trigger_on_signals};
use tch::Device;

use crate::data::Dataset;
use crate::eval::{IouRow, confusion, table};
use crate::model::{Backbone, ModelSpec, Segmenter};
use crate::train::{TrainOptions, train};
use crate::{Error, Result};

/// A segmentation model from a file or a training run's directory (its
/// `best.safetensors`, else its `model.safetensors`); `backbone` for a
/// torchvision export, which carries none.
pub fn load(given: &Path, backbone: Option<Backbone>, device: Device, bf16: bool) -> Result<Segmenter> {
    let path = if given.is_dir() { given.join("best.safetensors") } else { given.to_path_buf() };
    let path = if path.exists() || !given.is_dir() { path } else { given.join("model.safetensors") };
    let mut model = Segmenter::load(&path, backbone.map(ModelSpec::new), device)?;
    if bf16 {
        model.use_bf16();
    }
    Ok(model)
}

/// Opens the episode logs of `paths` as a dataset and logs its size.
pub fn open_data(paths: &[PathBuf]) -> Result<Dataset> {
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

/// A runtime that turns Ctrl-C/SIGTERM into `Shutdown`; keep it alive while
/// the job runs.
fn signals() -> Result<(tokio::runtime::Runtime, Shutdown)> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| Error::Io(format!("cannot start the async runtime: {e}")))?;
    let (trigger, shutdown) = Shutdown::new();
    runtime.block_on(async { trigger_on_signals(trigger) });
    Ok((runtime, shutdown))
}

fn json(value: &impl serde::Serialize) -> Result<String> {
    serde_json::to_string_pretty(value).map_err(|e| Error::Io(format!("cannot write the report as JSON: {e}")))
}

/// What `segdoom segmenter train` was asked for.
#[derive(Debug, Clone)]
pub struct TrainJob {
    /// Episode logs (.mcap files or directories of them).
    pub data: Vec<PathBuf>,
    /// Output directory (models, metrics.csv, tb/, checkpoint/).
    pub out: PathBuf,
    /// Continue the run in `out` from its checkpoint.
    pub resume: bool,
    /// The backbone.
    pub backbone: Backbone,
    /// Network input `[rows, cols]` [default: the frames' own size].
    pub input: Option<[u32; 2]>,
    /// Channels per ASPP branch [default: the backbone's].
    pub head_channels: Option<u32>,
    /// Passes over the training frames.
    pub epochs: u32,
    /// Frames per step.
    pub batch: usize,
    /// Initial learning rate.
    pub lr: f64,
    /// Final learning rate, reached exponentially.
    pub lr_end: f64,
    /// Share of frames held out.
    pub val_fraction: f64,
    /// Seeds the split, shuffles and initial weights.
    pub seed: u64,
    /// Stop after this many minutes, with a checkpoint.
    pub max_minutes: Option<f64>,
    /// Start from these weights.
    pub init: Option<PathBuf>,
    /// Load every `init` weight but the final classifier.
    pub replace_head: bool,
    /// Where to train.
    pub device: Device,
    /// Print the final report as JSON instead of text and the IoU table.
    pub json: bool,
}

/// Runs `segdoom segmenter train`: trains until the last epoch, Ctrl-C or
/// `max_minutes`, and prints the report.
pub fn run_train(job: &TrainJob) -> Result<()> {
    let data = open_data(&job.data)?;
    let options = TrainOptions {
        spec: ModelSpec {
            input: job.input,
            head_channels: job.head_channels.unwrap_or(job.backbone.default_head_channels()),
            ..ModelSpec::new(job.backbone)
        },
        epochs: job.epochs,
        batch: job.batch,
        lr: job.lr,
        lr_end: job.lr_end,
        val_fraction: job.val_fraction,
        seed: job.seed,
        max_minutes: job.max_minutes,
        init: job.init.clone(),
        replace_head: job.replace_head,
    };
    let (_runtime, shutdown) = signals()?;
    let progress =
        if job.json { ProgressBar::hidden() } else { bar(0, "{elapsed_precise} [{bar:30}] {pos}/{len} steps {msg}") };
    let mut last_miou = None;
    let report = train(&data, &job.out, &options, job.resume, job.device, &shutdown, &mut |p| {
        progress.set_length(p.total_steps);
        progress.set_position(p.step);
        if p.val_miou.is_some() {
            last_miou = p.val_miou;
        }
        let miou = last_miou.map_or(String::new(), |m| format!(", held-out mIoU {m:.3}"));
        progress.set_message(format!("epoch {} loss {:.4} lr {:.1e}{miou}", p.epoch, p.loss, p.lr));
    })?;
    progress.finish_and_clear();
    if job.json {
        println!("{}", json(&report)?);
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
    println!("model: {}", job.out.join("model.safetensors").display());
    Ok(())
}

/// Which frames `segdoom segmenter eval` scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// Every frame.
    All,
    /// The held-out side of the training split.
    Val,
    /// The training side.
    Train,
}

impl Split {
    /// `all`, `val` or `train`, as the command line spells it.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "all" => Ok(Self::All),
            "val" => Ok(Self::Val),
            "train" => Ok(Self::Train),
            other => Err(Error::Config(format!("split {other:?}: all, val or train"))),
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::All => "all",
            Self::Val => "val",
            Self::Train => "train",
        }
    }
}

/// What `segdoom segmenter eval` was asked for.
#[derive(Debug, Clone)]
pub struct EvalJob {
    /// Episode logs with RGB and ground-truth masks.
    pub data: Vec<PathBuf>,
    /// Which frames.
    pub split: Split,
    /// The split's held-out share (as in training).
    pub val_fraction: f64,
    /// The split's seed (as in training).
    pub seed: u64,
    /// Frames per forward pass.
    pub batch: usize,
    /// The row's name in the table [default: the first data path's name].
    pub name: Option<String>,
    /// Print JSON (per-class IoU, null for NaN) instead of the table.
    pub json: bool,
}

/// Runs `segdoom segmenter eval`: per-class IoU and mIoU of `model`, printed
/// beside the thesis' Map 1 row.
pub fn run_eval(model: &Segmenter, job: &EvalJob) -> Result<()> {
    let data = open_data(&job.data)?;
    let indices: Vec<usize> = match job.split {
        Split::All => (0..data.len()).collect(),
        side => {
            let (train, val) = data.split(job.val_fraction, job.seed);
            if side == Split::Val { val } else { train }
        }
    };
    if indices.is_empty() {
        return Err(Error::Config(format!("no frames on the {} side of the split", job.split.name())));
    }
    let progress = if job.json {
        ProgressBar::hidden()
    } else {
        bar(indices.len() as u64, "{elapsed_precise} [{bar:30}] {pos}/{len} frames")
    };
    let c = confusion(model, &data, &indices, job.batch, &mut |n| progress.set_position(n as u64))?;
    progress.finish_and_clear();
    let name = job
        .name
        .clone()
        .unwrap_or_else(|| job.data[0].file_stem().map_or_else(|| "data".into(), |s| s.to_string_lossy().into_owned()));
    let row = IouRow::new(&name, indices.len(), &c);
    if job.json {
        println!("{}", json(&row)?);
    } else {
        print!("{}", table(&[row, IouRow::thesis_map1()]));
    }
    Ok(())
}
