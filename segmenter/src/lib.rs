//! segdoom segmentation service: DeepLabV3 in tch, trained on episode logs,
//! serving batched masks to every actor.
//!
//! # Layout
//! - [`model`]: DeepLabV3 with a dilated ResNet-50/101 or MobileNetV3-Large
//!   backbone, laid out as torchvision's `deeplabv3_*` so their state dicts
//!   load by name, or segdoom's `small` backbone for CPUs; the input pipeline (rows above the status bar, ImageNet
//!   mean/std) and mask prediction.
//! - [`data`]: datasets of RGB frames with ground-truth masks read from
//!   episode logs, kept encoded until a batch needs them, and the 90/10 split.
//! - [`train`]: the thesis recipe (Adam 1e-4 decaying to 1e-5, batch 32,
//!   cross-entropy), checkpoints per epoch, resumable.
//! - [`eval`]: per-class IoU and mIoU, the thesis' table.
//! - [`jobs`]: the `segmenter train|eval` commands' jobs, and loading a
//!   model as they name it.
//! - [`serve`]: the `segdoom/<run>/segment` queryable with dynamic batching.

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

use std::path::Path;

pub mod data;
pub mod eval;
pub mod jobs;
pub mod model;
pub mod serve;
pub mod train;

/// Errors of the segmenter.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{0}")]
    Io(String),
    /// Weights do not fit the model.
    #[error("weights: {0}")]
    Weights(String),
    /// A dataset that cannot be used.
    #[error("dataset: {0}")]
    Data(String),
    /// Options that cannot work together.
    #[error("{0}")]
    Config(String),
    /// The bus failed.
    #[error("bus: {0}")]
    Bus(String),
    /// libtorch failed.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Results of this crate.
pub type Result<T> = std::result::Result<T, Error>;

/// Writes `bytes` to a temporary file beside `path` and renames it, so a
/// crash never leaves half a file.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    segdoom_policy::weights::write_atomic(path, bytes).map_err(|e| Error::Io(format!("{}: {e}", path.display())))
}
