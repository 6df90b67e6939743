//! segdoom learner: PPO with Stable-Baselines3's semantics over a compressed
//! rollout buffer, weight broadcast, checkpoints and metrics.
//!
//! # Layout
//! - [`service`]: the learner process on the bus (sync and async mode):
//!   subscriptions, the update loop, stats, timeouts.
//! - `intake` (crate-private): rollout chunks checked and kept per actor
//!   environment stream, what was refused or dropped counted by reason, and
//!   the update on what was kept.
//! - [`config`]: the learner's settings ([`config::LearnerConfig`]) and what
//!   one learner runs ([`config::Job`]).
//! - [`buffer`]: rollouts kept in their wire encoding, decoded per minibatch
//!   (recurrent: LSTM states per sample, rebuilt by replaying the behaviour
//!   weights, and sb3-contrib's padded sequence minibatches).
//! - [`gae`]: advantages per actor-environment stream, SB3's way.
//! - [`ppo`]: the losses and one gradient step (masked over sequences for a
//!   recurrent policy); [`update`]: the epochs.
//! - [`checkpoint`], [`metrics`] (CSV and TensorBoard; Adam and the event
//!   writer come from `segdoom-torchkit`).
//! - [`import`]: Stable-Baselines3 PPO agents with the thesis network read
//!   (embedded torch, `weights_only`) into a policy and a checkpoint.

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod buffer;
pub mod checkpoint;
pub mod config;
pub mod gae;
pub mod import;
mod intake;
pub mod metrics;
pub mod ppo;
pub mod service;
pub mod update;

/// Errors of the learner.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A setting is invalid.
    #[error("learner config: {0}")]
    Config(String),
    /// Rollout data does not fit the network.
    #[error("rollout: {0}")]
    Rollout(String),
    /// A checkpoint could not be written or read.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// Metrics could not be written.
    #[error("metrics: {0}")]
    Metrics(String),
    /// The bus failed.
    #[error("bus: {0}")]
    Bus(String),
    /// The optimizer's saved state.
    #[error("checkpoint: {0}")]
    Optimizer(#[from] segdoom_torchkit::Error),
    /// libtorch failed.
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
