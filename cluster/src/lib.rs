//! segdoom-cluster: one run config, resolved into roles in one place, and
//! the roles started by one `run` each, whoever launches them: `segdoom
//! train` (the local launcher), a compose service, a terminal, a test.
//!
//! # Layout
//! - [`config`]: the run config every role reads, its presets, and loading
//!   (paths through `maps:`, validation once).
//! - [`args`]: the `--config/--preset/--run/--maps-dir` and bus flags every
//!   role, `train` and `eval` take.
//! - [`role`]: resolving a role from the run and its flags (ids, seeds,
//!   rollouts, the segmentation service's and the recorder's settings) and
//!   running any of them with one [`role::run`].
//! - [`process`]: a resolved role as a process of its own (runtime, bus,
//!   signals, its summary at the end).
//! - [`launch`]: the local launcher: the roles as child processes on loopback.
//! - [`eval`]: playing episodes with a checkpoint, a random policy or the
//!   built-in bots, and `segdoom eval` around it.
//! - [`status`]: the live roles of a run and their stats; waiting for roles.
//! - [`router`]: the zenoh router role.
//! - [`certs`]: `segdoom certs`, a CA and one certificate per role for `--tls`.
//! - [`plot`]: frags per episode against the random policy (matplotlib).

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod args;
pub mod certs;
pub mod config;
pub mod eval;
pub mod import;
pub mod launch;
pub mod plot;
pub mod process;
pub mod progress;
pub mod role;
pub mod router;
pub mod status;

/// Errors of running roles.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Config, ids or the bus.
    #[error(transparent)]
    Common(#[from] segdoom_common::Error),
    /// An actor failed.
    #[error(transparent)]
    Actor(#[from] segdoom_actor::Error),
    /// The learner failed.
    #[error(transparent)]
    Learner(#[from] segdoom_learner::Error),
    /// Episode logs failed.
    #[error(transparent)]
    Eplog(#[from] segdoom_eplog::Error),
    /// The network failed.
    #[error(transparent)]
    Policy(#[from] segdoom_policy::Error),
    /// The segmentation model or service failed.
    #[error(transparent)]
    Segmenter(#[from] segdoom_segmenter::Error),
    /// A file or process failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Anything else, said as what to do.
    #[error("{0}")]
    Run(String),
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
