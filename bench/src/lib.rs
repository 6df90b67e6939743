//! segdoom's benchmarks, each printing its figures beside a baseline
//! measured in the same run (machines here are noisy: read the ratios),
//! with the Python baselines they run (`bench/python/`).
//!
//! # Layout
//! - [`actor`]: actor steps/s against the raw `vizdoom` loop, bytes per step.
//! - [`learner`]: buffer memory and PPO update samples/s against SB3.
//! - [`train`]: `segdoom train` end to end against SB3 with SubprocVecEnv.
//! - [`recorder`]: bytes per recorded step and recorder throughput.
//! - [`segmenter`]: segmentation frames/s by batch, actor steps/s with served masks.
//! - [`codec`]: every codec on real frames against the thesis' numpy RLE.
//! - [`game_args`]: the game flags the benchmarks and `codec record` share.
//!
//! Benchmarks are tools run by hand, so they report errors with `anyhow`
//! like the binary does.

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod actor;
pub mod codec;
pub mod game_args;
pub mod learner;
pub mod recorder;
pub mod segmenter;
pub mod train;

use std::path::PathBuf;

use indicatif::{ProgressBar, ProgressStyle};

/// The thesis Map 1 in the maps directory (`--maps-dir` is not a bench
/// flag: `SEGDOOM_MAPS`, else the checkout's `../shared/maps/segdoom`).
pub fn thesis_map1() -> PathBuf {
    segdoom_common::maps::find(None).unwrap_or_default().join("bots_deathmatch_map1.wad")
}

/// A progress bar for `len` items of `what`.
pub fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// Where tch runs.
#[derive(Debug, clap::Args)]
pub struct DeviceArgs {
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// libtorch CPU threads [default: libtorch's].
    #[arg(long)]
    pub threads: Option<i32>,
}

impl DeviceArgs {
    /// Sets the thread count and resolves the device (a missing GPU is an error).
    pub fn apply(&self) -> anyhow::Result<tch::Device> {
        if let Some(n) = self.threads {
            tch::set_num_threads(n.max(1));
        }
        Ok(segdoom_policy::parse_device(&self.device)?)
    }
}
