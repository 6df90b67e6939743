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

mod convert;
pub mod net;
pub mod obs;
mod omp;
mod quant;
pub mod spec;
pub mod weights;

pub use net::{ActPrecision, Agreement, Inference, LstmState, Policy, PolicyOutput, Precision, agreement};
pub use spec::{NetworkSpec, Representation};

pub use segdoom_torchkit::{SplitMix64, bf16_bits};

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

/// A device by name: `cpu`, `cuda` (the first GPU), `cuda:N`, or `auto`
/// (the first GPU if there is one, else the CPU). A GPU that is not there
/// is an error here, not a crash later.
pub fn parse_device(name: &str) -> Result<tch::Device> {
    let device = match name {
        "cpu" => tch::Device::Cpu,
        "cuda" => tch::Device::Cuda(0),
        "auto" => tch::Device::cuda_if_available(),
        other => other
            .strip_prefix("cuda:")
            .and_then(|n| n.parse().ok())
            .map(tch::Device::Cuda)
            .ok_or_else(|| Error::Spec(format!("device {other:?}: use cpu, cuda, cuda:N or auto")))?,
    };
    if let tch::Device::Cuda(i) = device
        && i >= tch::Cuda::device_count().max(0) as usize
    {
        return Err(Error::Spec(format!(
            "device {name}: this machine has {} CUDA devices; use cpu",
            tch::Cuda::device_count()
        )));
    }
    Ok(device)
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
