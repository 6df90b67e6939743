//! Shared plumbing for every segdoom service: bus arguments and sessions, the
//! key-expression map, tracing, strict TOML config loading and shutdown.
//!
//! # Layout
//! - [`alloc`]: keeping libtorch's large temporaries on the heap.
//! - [`ask`]: asking a queryable service until it answers (attempts,
//!   timeouts, answers that say "ask again").
//! - [`batches`]: minibatches that batch norm can train on.
//! - [`batching`]: one dynamic-batching queryable (count, byte and wait
//!   bounds, refusals, deadlines), used by every batching service.
//! - [`bus`]: [`bus::BusArgs`], the `--mode/--connect/--listen/--tls/...`
//!   flags flattened into every service, and opening a zenoh session from
//!   them (loopback only, no multicast, unless told otherwise).
//! - [`keys`]: every key expression segdoom uses, built here and nowhere else,
//!   from validated [`keys::RunId`] and [`keys::ComponentId`] newtypes.
//! - [`classes`]: the 13 semantic classes, the status-bar rows, per-class IoU.
//! - [`config`]: `deny_unknown_fields` TOML loading with errors naming the file.
//! - [`maps`]: config paths: `maps:NAME`, relative to the config file, the
//!   maps directory (`--maps-dir`, `SEGDOOM_MAPS`, the checkout's).
//! - [`presence`]: liveliness tokens (one process per id) and served stats.
//! - [`queue`]: byte-bounded queues from zenoh callbacks to workers.
//! - [`shutdown`]: one signal that reaches every task and thread.
//! - [`telemetry`]: the one tracing initialiser.
//! - [`tls`]: mutual TLS files and the router's access control (`--tls`).

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod alloc;
pub mod ask;
pub mod batches;
pub mod batching;
pub mod bus;
pub mod classes;
pub mod config;
pub mod keys;
pub mod maps;
pub mod presence;
pub mod queue;
pub mod shutdown;
pub mod telemetry;
pub mod tls;

/// Errors of the shared plumbing.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An id that cannot be part of a key expression.
    #[error("invalid {what} {value:?}: use letters, digits, '-' and '_' only (1-64 characters)")]
    InvalidId {
        /// What the id names (run id, component id).
        what: &'static str,
        /// The rejected value.
        value: String,
    },
    /// A bus setting zenoh did not accept.
    #[error("bus configuration: {0}")]
    BusConfig(String),
    /// A bus operation failed.
    #[error("bus: {0}")]
    Bus(String),
    /// Another live process holds this role's id.
    #[error("another {kind} with id {id:?} is live on run {run:?}: stop it, or give this one another id (--id)")]
    Duplicate {
        /// The role kind.
        kind: &'static str,
        /// The id.
        id: String,
        /// The run.
        run: String,
    },
    /// The zenoh session could not be opened.
    #[error("cannot open the zenoh session: {0}")]
    Open(String),
    /// A config file could not be read.
    #[error("cannot read config {path}: {source}")]
    ConfigRead {
        /// The file.
        path: std::path::PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A config file is not valid for its schema.
    #[error("invalid config {path}: {message}")]
    ConfigParse {
        /// The file.
        path: std::path::PathBuf,
        /// The parser's message (with line and column).
        message: String,
    },
    /// A config value failed validation.
    #[error("invalid config value `{field}`: {message}")]
    ConfigValue {
        /// The field.
        field: &'static str,
        /// What is wrong and what to do.
        message: String,
    },
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
