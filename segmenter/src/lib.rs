//! segdoom segmentation service: DeepLabV3 in tch, trained on episode logs,
//! serving batched masks to every actor.
//!
//! # Layout
//! - [`model`]: DeepLabV3 with a dilated ResNet-50/101 backbone, laid out as
//!   torchvision's `deeplabv3_*` so their state dicts load by name.
//!
//! Training, evaluation (mIoU) and the batched service are still to come
//! (issue 6).

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod model;

/// Errors of the segmenter.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read.
    #[error("{0}")]
    Io(String),
    /// Weights do not fit the model.
    #[error("weights: {0}")]
    Weights(String),
}

/// Results of this crate.
pub type Result<T> = std::result::Result<T, Error>;
