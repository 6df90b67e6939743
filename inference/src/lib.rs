//! segdoom-inference: the policy's batched forward pass as actors act with
//! it, and the central inference service that runs the same forward pass
//! for every actor of a run beside the learner (`inference = "central"`).
//!
//! Its own crate so that the learner's process can serve central inference
//! without linking the actor (ViZDoom, embedded Python), and the actor and
//! the service share one forward pass instead of two copies. It depends on
//! `policy`, `proto`, `codec` and `common` only.
//!
//! # Layout
//! - [`acting`]: [`Acting`], the acting policy (the network batched over
//!   environments, no-grad, eval-mode batch norm, or random actions), its
//!   weight checks and lineage rules, and sampling.
//! - [`outputs`]: what a forward pass gives ([`Outputs`]), an action
//!   [`Choice`], an env's LSTM rows.
//! - [`obs`]: [`EnvObs`], an environment's observation.
//! - [`client`]: an actor's handle on the central service and the
//!   `ActRequest`/`ActReply` it exchanges; [`InferenceMode`].
//! - [`serve`]: the central service (batched with
//!   `segdoom_common::batching`).
//! - [`inbox`]: the newest unread `PolicyWeights`, and `weights/latest`.

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod acting;
pub mod client;
pub mod inbox;
pub mod obs;
pub mod outputs;
pub mod serve;

pub use acting::{Acting, PolicyKind, Rejected};
pub use client::{Client, InferenceMode};
pub use obs::EnvObs;
pub use outputs::{Choice, LstmRows, Outputs};

/// Errors of acting and central inference.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The network or its inputs do not fit (said as the actor always has).
    #[error("game config: {0}")]
    Config(String),
    /// The bus failed (zenoh), or central inference gave no usable answer.
    #[error("bus: {0}")]
    Bus(String),
    /// A frame could not be encoded.
    #[error(transparent)]
    Codec(#[from] segdoom_codec::CodecError),
    /// The shared plumbing failed (asking a service).
    #[error(transparent)]
    Common(#[from] segdoom_common::Error),
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
