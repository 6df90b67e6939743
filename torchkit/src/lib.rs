//! Torch tooling that the learner and the segmentation service share, so
//! neither service links the other: Adam with saveable moments, TensorBoard
//! event files, the seeded generator and shuffling permutation, atomic file
//! writes, and bfloat16 rounding.
//!
//! # Layout
//! - [`adam`]: Adam on tensors, step for step as `torch.optim.Adam`.
//! - [`tb`]: TensorBoard event files (scalars).
//! - [`rng`]: [`SplitMix64`] and the Fisher-Yates [`rng::permutation`].
//! - [`fs`]: [`fs::write_atomic`], a file replaced in one rename.

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod adam;
pub mod fs;
pub mod rng;
pub mod tb;

pub use rng::SplitMix64;

/// The bits of `x` as bfloat16, rounded to nearest even as torch and
/// `c10::BFloat16` round (NaN stays a quiet NaN).
pub fn bf16_bits(x: f32) -> u16 {
    if x.is_nan() {
        return 0x7fc0;
    }
    let bits = x.to_bits();
    ((bits + 0x7fff + ((bits >> 16) & 1)) >> 16) as u16
}

/// Errors of the torch tooling.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Saved optimizer state that cannot be read or written.
    #[error("optimizer state: {0}")]
    State(String),
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
