//! The segdoom actor's game side: ViZDoom deathmatches driven through the
//! `vizdoom` Python package embedded with pyo3, and ground-truth semantic
//! segmentation masks built from the labels buffer in Rust.
//!
//! So far this crate records real frames for the codec benchmark
//! (`segdoom codec record`); the actor process (policy inference, rollouts on
//! zenoh) builds on it.
//!
//! # Layout
//! - [`game`]: [`game::GameConfig`] (the thesis game, DESIGN.md section 5) and
//!   [`game::DoomGame`], one engine instance.
//! - [`gym`]: any Gymnasium environment with discrete actions and Box observations.
//! - [`actions`]: the thesis' 18-action set in its exact order.
//! - [`mask`]: the 13-class mask from the labels buffer.
//! - [`obs`]: the four representations (RGB, SS, RGB+SS, SS(k)) and their wire frames.
//! - [`record`]: frames of a real deathmatch into an `.npz` file.
//! - [`reward`]: the thesis reward from game variables, quirks behind `thesis_compat`.

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod actions;
pub mod game;
pub mod gym;
pub mod mask;
pub mod obs;
pub mod record;
pub mod reward;

/// Errors of the actor.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The embedded interpreter or ViZDoom failed.
    #[error(transparent)]
    Python(#[from] segdoom_pyhost::Error),
    /// A game setting is invalid.
    #[error("game config: {0}")]
    Config(String),
    /// A frame could not be encoded.
    #[error(transparent)]
    Codec(#[from] segdoom_codec::CodecError),
}

impl From<pyo3::PyErr> for Error {
    fn from(e: pyo3::PyErr) -> Self {
        Self::Python(e.into())
    }
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
