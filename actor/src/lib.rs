//! The segdoom actor's game side: ViZDoom deathmatches driven through the
//! `vizdoom` Python package embedded with pyo3, and ground-truth semantic
//! segmentation masks built from the labels buffer in Rust.
//!
//! [`service::run`] is the actor process (`segdoom actor`): `k`
//! environments stepping in parallel, one batched policy, compressed
//! rollouts and episode summaries out on zenoh, weights in.
//!
//! # Layout
//! - [`config`]: [`config::ActorConfig`], the `[actor]` settings.
//! - [`service`]: the actor loop.
//! - [`vec_env`]: the environments, one thread each, restarted when they fail.
//! - [`env`]: one environment (deathmatch or Gymnasium) behind one interface.
//! - acting (the batched policy network or random actions, weight checks)
//!   and central inference are `segdoom-inference`'s, shared with the
//!   service that runs beside the learner.
//! - [`game`]: [`game::GameConfig`] (the thesis game, DESIGN.md section 5) and
//!   [`game::DoomGame`], one engine instance.
//! - [`gym`]: any Gymnasium environment with discrete actions and Box observations.
//! - [`actions`]: the thesis' 18-action set in its exact order.
//! - [`mask`]: the 13-class mask from the labels buffer.
//! - [`obs`]: the four representations (RGB, SS, RGB+SS, SS(k)) and their wire frames.
//! - [`record`]: frames of a real deathmatch into an `.npz` file.
//! - [`segment`]: masks from the segmentation service (`ss_source = "model"`).
//! - [`reward`]: the thesis reward from game variables, quirks behind `thesis_compat`.

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod actions;
pub mod bots;
pub mod config;
pub mod env;
pub mod game;
pub mod gym;
pub mod mask;
pub mod obs;
pub mod record;
pub mod reward;
pub mod segment;
pub mod service;
pub mod vec_env;

/// Errors of the actor.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The embedded interpreter or ViZDoom failed.
    #[error(transparent)]
    Python(#[from] segdoom_pyhost::Error),
    /// A game setting is invalid.
    #[error("game config: {0}")]
    Config(String),
    /// The bus failed (zenoh).
    #[error("bus: {0}")]
    Bus(String),
    /// The segmentation service gave no usable mask.
    #[error("segmentation service: {0}")]
    Segment(String),
    /// A frame could not be encoded.
    #[error(transparent)]
    Codec(#[from] segdoom_codec::CodecError),
    /// Acting failed: the network, its weights, or central inference.
    #[error(transparent)]
    Inference(#[from] segdoom_inference::Error),
    /// The shared plumbing failed (asking a service).
    #[error(transparent)]
    Common(#[from] segdoom_common::Error),
}

impl From<pyo3::PyErr> for Error {
    fn from(e: pyo3::PyErr) -> Self {
        Self::Python(e.into())
    }
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
