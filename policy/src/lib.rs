//! The policy networks of segdoom, in tch, shared by the actor (acting) and the
//! learner (updates), so the actor never depends on the learner.
//!
//! - [`NetworkSpec`]: what to build; travels with the weights.
//! - [`Policy`]: the thesis CNN actor-critic (DESIGN.md section 5, "Network")
//!   for every representation and frame size, and SB3's `MlpPolicy` for
//!   vector observations.
//!
//! Parameter names follow Stable-Baselines3's `ActorCriticPolicy` state dict
//! (`features_extractor.cnn.0.weight`, `mlp_extractor.policy_net.0.weight`,
//! `action_net.weight`, ...), so a saved `.safetensors` file loads into the
//! equivalent `torch.nn` module with `load_state_dict(strict=True)`.
//!
//! # Layout
//! - [`spec`]: [`NetworkSpec`], [`Representation`] and their wire forms.
//! - [`net`]: [`Policy`]: construction (SB3 orthogonal init), forward, acting.
//! - [`weights`]: safetensors bytes and files.
//! - [`obs`]: observations from codec frames to the input tensor.

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod net;
pub mod obs;
pub mod spec;
pub mod weights;

pub use net::{Policy, PolicyOutput, SplitMix64};
pub use spec::{NetworkSpec, Representation};

/// Errors of the policy crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The spec describes no buildable network.
    #[error("invalid network spec: {0}")]
    Spec(String),
    /// libtorch failed.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    /// Weights do not fit the network.
    #[error("weights: {0}")]
    Weights(String),
    /// An observation frame could not be decoded or does not fit the spec.
    #[error("observation: {0}")]
    Obs(String),
    /// Reading or writing a weights file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
