//! segdoom episode logs: everything on a run's bus, recorded as MCAP.
//!
//! One channel per key expression (topic = key), protobuf encoding with the
//! `segdoom.v1` `FileDescriptorSet` as schema, zstd-compressed chunks, and
//! Foxglove image channels beside each capture channel so a recording opens
//! in ordinary MCAP viewers and shows the episode.
//!
//! # Layout
//! - [`topics`]: which message type each key carries.
//! - [`write`]: the MCAP writer (chunking, flushing, rotation, metadata,
//!   image channels); [`recorder`]: the bus service around it;
//!   [`replay`]: a recording back onto the bus.
//! - [`read`]: reading files back, up to the last complete chunk of a
//!   truncated one, with errors that name the file.
//! - [`stats`]: per-episode behaviour statistics from capture frames.
//! - [`palette`]: the fixed class colours of masks.
//! - [`wad`], [`heatmap`]: the thesis' density heatmap over the map outline.
//! - [`video`]: RGB and mask side by side as an animated GIF.
//! - [`export`]: segmentation datasets as Pascal VOC directories or `.npz`
//!   files, for tools that do not read MCAP.
//! - [`jobs`]: the `segdoom replay` jobs (publish, stats, heatmap, video,
//!   dataset), one function each.

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

use std::path::PathBuf;

pub mod export;
pub mod heatmap;
pub mod jobs;
pub mod palette;
pub mod read;
pub mod recorder;
pub mod replay;
pub mod stats;
pub mod topics;
pub mod video;
pub mod wad;
pub mod write;

/// Errors of episode logs.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// The file is not an MCAP file.
    #[error("{path}: not an MCAP file ({message})")]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// What was found instead.
        message: String,
    },
    /// The file is MCAP but not readable as a segdoom log.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A key carries no message type segdoom knows.
    #[error("no segdoom message type is published on {0}")]
    UnknownKey(String),
    /// A message could not be decoded.
    #[error(transparent)]
    Decode(#[from] segdoom_proto::DecodeError),
    /// A frame could not be decoded.
    #[error("frame: {0}")]
    Codec(String),
    /// The bus failed.
    #[error("bus: {0}")]
    Bus(String),
    /// Ids or the bus settings.
    #[error(transparent)]
    Common(#[from] segdoom_common::Error),
    /// A job that cannot run as asked, said as what to do.
    #[error("{0}")]
    Job(String),
}

/// Results of this crate.
pub type Result<T> = std::result::Result<T, Error>;
