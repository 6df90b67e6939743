//! Training DeepLabV3 on episode-log datasets, the thesis recipe by default
//! (DESIGN.md section 5, "Segmentation model"): rows 0-119 with ImageNet
//! mean/std, Adam at 1e-4 decaying exponentially to 1e-5 over the run,
//! batch 32, pixel-wise cross-entropy, a 90/10 split, a checkpoint per epoch.
//!
//! The output directory holds `model.safetensors` (the latest weights, with
//! their spec), `best.safetensors` (the best held-out mIoU so far),
//! `metrics.csv` (one row per epoch), TensorBoard events under `tb/`, and
//! `checkpoint/` (weights, Adam's moments, counters) that `resume` continues
//! from where it stopped, mid-epoch included, on the same batches in the
//! same order (dropout's random draws are not restored).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Reduction, Tensor};

use segdoom_common::batches::minibatches;
use segdoom_common::classes::{CLASS_NAMES, Confusion};
use segdoom_common::shutdown::Shutdown;
use segdoom_torchkit::adam::Adam;
use segdoom_torchkit::tb::EventWriter;

use crate::data::{Dataset, shuffle};
use crate::model::{ModelSpec, Segmenter};
use crate::{Error, Result, write_atomic};

/// How to train.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainOptions {
    /// The network.
    pub spec: ModelSpec,
    /// Passes over the training frames (thesis: 20).
    pub epochs: u32,
    /// Frames per step (thesis: 32).
    pub batch: usize,
    /// Initial learning rate (thesis: 1e-4).
    pub lr: f64,
    /// Learning rate at the last step, reached exponentially (thesis: ~1e-5).
    pub lr_end: f64,
    /// Share of frames held out for evaluation (thesis: 0.1).
    pub val_fraction: f64,
    /// Seeds the split, the shuffles and the initial weights.
    pub seed: u64,
    /// Stop (with a checkpoint) after this many minutes of training.
    pub max_minutes: Option<f64>,
    /// Weights to start from (a torchvision export or a segdoom model).
    pub init: Option<PathBuf>,
    /// Start from every weight of `init` but its final classifier, which is
    /// made fresh for `spec.classes` (a torchvision model trained on COCO's
    /// 21 classes, as the thesis started from pretrained weights).
    #[serde(default)]
    pub replace_head: bool,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            spec: ModelSpec::new(crate::model::Backbone::Resnet101),
            epochs: 20,
            batch: 32,
            lr: 1e-4,
            lr_end: 1e-5,
            val_fraction: 0.1,
            seed: 0,
            max_minutes: None,
            init: None,
            replace_head: false,
        }
    }
}

impl TrainOptions {
    /// Checks the options before any work.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        if self.epochs == 0 {
            return bad("epochs = 0: train for at least one epoch (thesis: 20)".into());
        }
        if self.batch < 2 {
            return bad(format!("batch = {}: batch norm needs at least 2 frames per step (thesis: 32)", self.batch));
        }
        if self.replace_head && self.init.is_none() {
            return bad("--replace-head replaces the classifier of the --init weights: give --init FILE".into());
        }
        if !(self.lr > 0.0 && self.lr_end > 0.0) {
            return bad(format!("learning rates must be positive (lr {}, lr_end {})", self.lr, self.lr_end));
        }
        if !(0.0..0.9).contains(&self.val_fraction) {
            return bad(format!(
                "val_fraction = {}: hold out at least 0 and less than 0.9 of the frames (thesis: 0.1)",
                self.val_fraction
            ));
        }
        Ok(())
    }

    /// The learning rate at `step` of `total`: `lr * (lr_end / lr)^(step / total)`.
    pub fn lr_at(&self, step: u64, total: u64) -> f64 {
        self.lr * (self.lr_end / self.lr).powf(step as f64 / total.max(1) as f64)
    }
}

/// Where a run stands (`checkpoint/state.json`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Epochs completed.
    pub epoch: u32,
    /// Steps of the current epoch already done.
    pub batch_in_epoch: usize,
    /// Steps done in all.
    pub step: u64,
    /// Best held-out mIoU so far.
    pub best_miou: Option<f64>,
    /// Seconds trained over all sessions.
    pub seconds: f64,
    /// The options the run started with.
    pub options: Option<TrainOptions>,
    /// Frames of the dataset it trains on (a resume on other data would
    /// move frames across the split).
    #[serde(default)]
    pub frames: usize,
}

/// What a progress bar shows.
#[derive(Debug, Clone)]
pub struct Progress {
    /// Epoch (1-based) in progress.
    pub epoch: u32,
    /// Steps done.
    pub step: u64,
    /// Steps of the whole run.
    pub total_steps: u64,
    /// Mean training loss of the last step.
    pub loss: f64,
    /// Learning rate of the last step.
    pub lr: f64,
    /// Set at the end of an epoch: its held-out mIoU.
    pub val_miou: Option<f64>,
}

/// How a run ended.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    /// Steps done in all.
    pub steps: u64,
    /// Epochs completed.
    pub epochs: u32,
    /// Training frames, held-out frames.
    pub frames: (usize, usize),
    /// Seconds of this session.
    pub seconds: f64,
    /// Training frames per second of this session.
    pub frames_per_second: f64,
    /// Per-class IoU and mIoU on the held-out frames at the end.
    pub val: Option<crate::eval::IouRow>,
    /// Stopped early (time limit or shutdown) rather than after the last epoch.
    pub stopped_early: bool,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |e| Error::Io(format!("{}: {e}", path.display()))
}

/// Trains on `data` into `out`. With `resume`, continues the run in `out`
/// (its options win over `options`, except `max_minutes`).
pub fn train(
    data: &Dataset,
    out: &Path,
    options: &TrainOptions,
    resume: bool,
    device: Device,
    shutdown: &Shutdown,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<TrainReport> {
    options.validate()?;
    std::fs::create_dir_all(out).map_err(io(out))?;
    let ckpt = out.join("checkpoint");
    let (model, mut adam, mut state, opts) = if resume {
        let state: TrainState = read_json(&ckpt.join("state.json"))?;
        let mut opts = state.options.clone().ok_or_else(|| Error::Config("the checkpoint has no options".into()))?;
        opts.max_minutes = options.max_minutes;
        // Saved by another version, or edited: the same checks as a new run.
        opts.validate()?;
        let model = Segmenter::load(&ckpt.join("model.safetensors"), None, device)?;
        let mut adam = Adam::with_eps(opts.lr, 1e-8);
        let named = Tensor::read_safetensors(ckpt.join("optimizer.safetensors")).map_err(Error::Torch)?;
        adam.load_state(named, device).map_err(|e| Error::Io(e.to_string()))?;
        if state.frames != 0 && state.frames != data.len() {
            return Err(Error::Config(format!(
                "the run in {} trained on {} frames, --data has {}: resume on the same recordings",
                out.display(),
                state.frames,
                data.len()
            )));
        }
        tracing::info!(epoch = state.epoch, step = state.step, "resuming");
        (model, adam, state, opts)
    } else {
        if ckpt.join("state.json").exists() {
            return Err(Error::Config(format!(
                "{} already holds a training run: pass --resume to continue it, or choose another --out",
                out.display()
            )));
        }
        tch::manual_seed(options.seed as i64);
        let model = match &options.init {
            Some(p) if options.replace_head => {
                Segmenter::load_replacing_head(p, Some(options.spec.clone()), options.spec.classes, device)?
            }
            Some(p) => Segmenter::load(p, Some(options.spec.clone()), device)?,
            None => Segmenter::new(options.spec.clone(), device),
        };
        let state = TrainState { options: Some(options.clone()), frames: data.len(), ..TrainState::default() };
        // PyTorch's default eps: the thesis trained with torch.optim.Adam.
        (model, Adam::with_eps(options.lr, 1e-8), state, options.clone())
    };
    let (train_idx, val_idx) = data.split(opts.val_fraction, opts.seed);
    if train_idx.len() < 2 {
        return Err(Error::Data(format!(
            "{} training frames after the split: batch norm needs at least 2 (record more, or lower --val-fraction)",
            train_idx.len()
        )));
    }
    let per_epoch = minibatches(&train_idx, opts.batch, true).count() as u64;
    let total = per_epoch * opts.epochs as u64;
    tracing::info!(
        train = train_idx.len(),
        held_out = val_idx.len(),
        episodes = data.episodes(),
        steps = total,
        backbone = ?opts.spec.backbone,
        "training"
    );
    let mut tb = EventWriter::create(&out.join("tb")).map_err(io(out))?;
    let params: Vec<(String, Tensor)> = model.var_store().variables().into_iter().collect();
    let started = Instant::now();
    let seconds_before = state.seconds;
    let deadline = opts.max_minutes.map(|m| started + std::time::Duration::from_secs_f64(m * 60.0));
    let mut frames_seen = 0usize;
    let mut stopped_early = false;
    let mut last_val = None;
    'epochs: while state.epoch < opts.epochs {
        let mut order = train_idx.clone();
        shuffle(&mut order, opts.seed.wrapping_add(1 + state.epoch as u64));
        let (mut loss_sum, mut loss_n) = (0.0, 0usize);
        for chunk in minibatches(&order, opts.batch, true).skip(state.batch_in_epoch) {
            if shutdown.is_triggered() || deadline.is_some_and(|d| Instant::now() >= d) {
                stopped_early = true;
                break 'epochs;
            }
            adam.lr = opts.lr_at(state.step, total);
            let loss = step(&model, data, chunk, &params, &mut adam)?;
            state.step += 1;
            state.batch_in_epoch += 1;
            frames_seen += chunk.len();
            loss_sum += loss;
            loss_n += 1;
            if state.step % 10 == 0 || state.step == 1 {
                tb.scalars(state.step as i64, &[("train/loss", loss), ("train/lr", adam.lr)]).map_err(io(out))?;
            }
            on_progress(&Progress {
                epoch: state.epoch + 1,
                step: state.step,
                total_steps: total,
                loss,
                lr: adam.lr,
                val_miou: None,
            });
        }
        // Before anything is saved: the last checkpoint stays the last good one.
        refuse_non_finite(&model, &ckpt, state.epoch + 1)?;
        state.epoch += 1;
        state.batch_in_epoch = 0;
        let val = held_out(&model, data, &val_idx, opts.batch)?;
        let miou = val.as_ref().map(Confusion::miou).filter(|v| !v.is_nan());
        let mean_loss = if loss_n > 0 { loss_sum / loss_n as f64 } else { f64::NAN };
        state.seconds = seconds_before + started.elapsed().as_secs_f64();
        let better = miou.is_some_and(|m| state.best_miou.is_none_or(|b| m > b));
        if better {
            state.best_miou = miou;
            model.save(&out.join("best.safetensors"))?;
        }
        epoch_metrics(out, &mut tb, &state, mean_loss, val.as_ref())?;
        checkpoint(out, &model, &adam, &state)?;
        on_progress(&Progress {
            epoch: state.epoch,
            step: state.step,
            total_steps: total,
            loss: mean_loss,
            lr: adam.lr,
            val_miou: miou,
        });
        tracing::info!(epoch = state.epoch, loss = mean_loss, val_miou = ?miou, "epoch done");
        last_val = val;
    }
    if stopped_early {
        state.seconds = seconds_before + started.elapsed().as_secs_f64();
        refuse_non_finite(&model, &ckpt, state.epoch + 1)?;
        checkpoint(out, &model, &adam, &state)?;
        last_val = held_out(&model, data, &val_idx, opts.batch)?;
        tracing::info!(step = state.step, "stopped early; `--resume` continues from here");
    }
    let seconds = started.elapsed().as_secs_f64();
    Ok(TrainReport {
        steps: state.step,
        epochs: state.epoch,
        frames: (train_idx.len(), val_idx.len()),
        seconds,
        frames_per_second: frames_seen as f64 / seconds.max(1e-9),
        val: last_val.map(|c| crate::eval::IouRow::new("held out", val_idx.len(), &c)),
        stopped_early,
    })
}

/// An error when a weight or batch-norm statistic of `model` is NaN or
/// infinite (every prediction would be class 0), naming it and saying what
/// the checkpoint in `ckpt` still holds.
fn refuse_non_finite(model: &Segmenter, ckpt: &Path, epoch: u32) -> Result<()> {
    let Some(name) = model.non_finite() else { return Ok(()) };
    let kept = if ckpt.join("state.json").exists() {
        format!("the checkpoint in {} is from before it", ckpt.display())
    } else {
        "nothing was saved".to_string()
    };
    Err(Error::Data(format!(
        "training diverged in epoch {epoch}: {name} holds NaN or infinite values; {kept} (lower --lr and train again)"
    )))
}

/// One Adam step on the frames at `indices`; returns the loss.
fn step(
    model: &Segmenter,
    data: &Dataset,
    indices: &[usize],
    params: &[(String, Tensor)],
    adam: &mut Adam,
) -> Result<f64> {
    let (rgb, truth) = data.batch(indices)?;
    let x = model.preprocess(&rgb);
    let (h, w) = (x.size()[2], x.size()[3]);
    let rows = segdoom_common::classes::status_bar_row(data.height as usize) as i64;
    let mut target = truth.narrow(1, 0, rows).to_device(model.device());
    if (h, w) != (rows, data.width as i64) {
        // The network sees a resized frame: nearest-neighbour masks to match.
        target = target.unsqueeze(1).to_kind(Kind::Float).upsample_nearest2d([h, w], None, None).squeeze_dim(1);
    }
    let target = target.to_kind(Kind::Int64);
    let logits = model.forward_t(&x, true);
    let loss = logits.cross_entropy_loss::<Tensor>(&target, None, Reduction::Mean, -100, 0.0);
    for (_, p) in params {
        let mut g = p.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
    loss.backward();
    adam.step(params);
    Ok(f64::try_from(&loss)?)
}

fn held_out(model: &Segmenter, data: &Dataset, val: &[usize], batch: usize) -> Result<Option<Confusion>> {
    if val.is_empty() {
        return Ok(None);
    }
    crate::eval::confusion(model, data, val, batch, &mut |_| {}).map(Some)
}

fn epoch_metrics(
    out: &Path,
    tb: &mut EventWriter,
    state: &TrainState,
    loss: f64,
    val: Option<&Confusion>,
) -> Result<()> {
    let path = out.join("metrics.csv");
    let new = !path.exists();
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(io(&path))?;
    if new {
        let classes: Vec<String> = CLASS_NAMES.iter().map(|c| format!("iou_{c}")).collect();
        writeln!(f, "epoch,step,seconds,train_loss,val_miou,{}", classes.join(",")).map_err(io(&path))?;
    }
    let iou = val.map(Confusion::iou).unwrap_or([f64::NAN; segdoom_common::classes::NUM_CLASSES]);
    let miou = val.map_or(f64::NAN, Confusion::miou);
    let cells: Vec<String> = iou.iter().map(|v| format!("{v:.4}")).collect();
    writeln!(f, "{},{},{:.1},{loss:.5},{miou:.4},{}", state.epoch, state.step, state.seconds, cells.join(","))
        .map_err(io(&path))?;
    let mut scalars = vec![("epoch/train_loss".to_string(), loss), ("val/miou".to_string(), miou)];
    for (c, v) in CLASS_NAMES.iter().zip(iou) {
        if !v.is_nan() {
            scalars.push((format!("val/iou_{c}"), v));
        }
    }
    let refs: Vec<(&str, f64)> = scalars.iter().map(|(k, v)| (k.as_str(), *v)).collect();
    tb.scalars(state.step as i64, &refs).map_err(io(&path))
}

fn checkpoint(out: &Path, model: &Segmenter, adam: &Adam, state: &TrainState) -> Result<()> {
    let d = out.join("checkpoint");
    std::fs::create_dir_all(&d).map_err(io(&d))?;
    model.save(&d.join("model.safetensors"))?;
    adam.save(&d.join("optimizer.safetensors")).map_err(|e| Error::Io(e.to_string()))?;
    model.save(&out.join("model.safetensors"))?;
    let json = serde_json::to_vec_pretty(state).map_err(|e| Error::Io(e.to_string()))?;
    // Each file is replaced whole; a crash between them can pair newer
    // weights with the previous counters (at most one epoch's steps again).
    write_atomic(&d.join("state.json"), &json)
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = std::fs::read(path).map_err(|e| {
        Error::Io(format!("{}: {e} (is this a `segdoom segmenter train` output directory?)", path.display()))
    })?;
    serde_json::from_slice(&bytes).map_err(|e| Error::Io(format!("{}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Sample;
    use crate::model::Backbone;
    use segdoom_codec::{ImageCodec, MaskCodec, MaskShape, encode_image, encode_mask};

    /// `n` 36x32 frames (rows 0-29 above the status bar) with striped masks.
    fn dataset(n: u32) -> Dataset {
        let (h, w) = (36u32, 32u32);
        let samples = (0..n)
            .map(|i| {
                let mask: Vec<u8> = (0..h * w).map(|p| ((p % w + i) / 4 % 3) as u8).collect();
                let rgb: Vec<u8> =
                    mask.iter().flat_map(|&c| [c * 80, 200 - c * 60, (c * 37 + i as u8) % 255]).collect();
                Sample {
                    rgb: encode_image(ImageCodec::Lz4, &rgb, h, w, 3).unwrap(),
                    ss: encode_mask(MaskCodec::DEFAULT, &mask, MaskShape::new(h, w), 13).unwrap(),
                    episode: ("a".into(), 0, 0),
                    step: i,
                }
            })
            .collect();
        Dataset::from_samples(samples).unwrap()
    }

    /// 33 training frames at batch 32: the lone 33rd frame is not a step of
    /// its own. One frame through the image-pooling branch's batch norm
    /// turns its running variance into NaN (shown first, on a model of the
    /// same spec), which the check at the end of each epoch refuses, and a
    /// model file holding it is refused too.
    #[test]
    fn a_lone_last_frame_is_no_step_and_non_finite_weights_are_refused() {
        let data = dataset(33);
        let spec = ModelSpec { head_channels: 16, ..ModelSpec::new(Backbone::Small) };
        let poisoned = Segmenter::new(spec.clone(), Device::Cpu);
        let (rgb, _) = data.batch(&[0]).unwrap();
        let _ = poisoned.forward_t(&poisoned.preprocess(&rgb), true);
        let name = poisoned.non_finite().expect("one frame in train mode poisons a running variance");
        assert!(name.ends_with("running_var"), "{name}");
        let bytes = poisoned.to_safetensors().unwrap();
        let refused = Segmenter::from_bytes(&bytes, None, Device::Cpu).unwrap_err().to_string();
        assert!(refused.contains(&name) && refused.contains("NaN"), "{refused}");

        let dir = tempfile::tempdir().unwrap();
        let options = TrainOptions { spec, epochs: 2, val_fraction: 0.0, lr: 1e-3, ..TrainOptions::default() };
        let (_trigger, shutdown) = Shutdown::new();
        let mut progress = Vec::new();
        let report =
            train(&data, dir.path(), &options, false, Device::Cpu, &shutdown, &mut |p| progress.push(p.clone()))
                .unwrap();
        assert_eq!((report.steps, report.epochs), (2, 2), "one step of 32 frames per epoch");
        assert!(progress.iter().all(|p| p.total_steps == 2));
        let model = Segmenter::load(&dir.path().join("model.safetensors"), None, Device::Cpu).unwrap();
        assert_eq!(model.non_finite(), None);

        // Fewer than 2 frames, or a batch of 1, cannot train batch norm at all.
        let tiny = train(&dataset(1), &dir.path().join("b"), &options, false, Device::Cpu, &shutdown, &mut |_| {});
        assert!(tiny.unwrap_err().to_string().contains("at least 2"));
        assert!(TrainOptions { batch: 1, ..options }.validate().unwrap_err().to_string().contains("batch norm"));
    }

    #[test]
    fn learning_rate_decays_exponentially_to_lr_end() {
        let o = TrainOptions::default();
        assert!((o.lr_at(0, 100) - 1e-4).abs() < 1e-15);
        assert!((o.lr_at(50, 100) - 1e-4 * 0.1f64.sqrt()).abs() < 1e-12);
        assert!((o.lr_at(100, 100) - 1e-5).abs() < 1e-15);
        assert!(TrainOptions { epochs: 0, ..o.clone() }.validate().is_err());
        assert!(TrainOptions { val_fraction: 1.0, ..o.clone() }.validate().is_err());
        assert!(o.validate().is_ok());
    }
}
