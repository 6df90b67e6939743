//! `segdoom recorder` and `segdoom replay`: episode logs in MCAP.

use std::path::PathBuf;

use segdoom_cluster::args::RunArgs;
use segdoom_cluster::process::{self, Process};
use segdoom_cluster::role::{self, RecorderFlags};
use segdoom_common::bus::BusArgs;
use segdoom_eplog::jobs::{self, HeatmapJob, VideoJob};
use segdoom_eplog::write::Images;

/// `segdoom recorder` arguments.
#[derive(Debug, clap::Args)]
pub struct RecorderArgs {
    /// Directory the MCAP files go to (`<run>-NNNN.mcap`) [default: the run
    /// config's `[recorder] out`].
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// The run config (its `run`, `[recorder]` and `[bus]`; its text goes
    /// into each file's metadata), the run to record (its weights, episode
    /// summaries, captures and stats; without --run, --config or --preset:
    /// those of every run), the bus.
    #[command(flatten)]
    run: RunArgs,
    /// Viewer image channels beside each capture channel: all (RGB and
    /// coloured masks), ss (masks only) or none.
    #[arg(long, default_value = "all")]
    images: Images,
    /// Viewer images for every n-th step only (the protobuf channels keep
    /// every step): 4 lets one recorder keep up with more actors [default:
    /// the config's `[recorder] image_every`, or 1].
    #[arg(long)]
    image_every: Option<u32>,
    /// Start a new file after this many megabytes of messages.
    #[arg(long, default_value_t = 2048)]
    rotate_mb: u64,
    /// Start a new file after this many finished episodes [default: never].
    #[arg(long)]
    rotate_episodes: Option<u64>,
    /// Close and flush the open chunk at least this often (seconds): what a
    /// killed recorder can lose.
    #[arg(long, default_value_t = 1.0)]
    flush_s: f64,
    /// Stop after this many messages [default: run until Ctrl-C].
    #[arg(long)]
    messages: Option<u64>,
    /// This recorder's id (its liveliness and stats on the run, with --run).
    #[arg(long, default_value = "recorder")]
    id: String,
    /// Record the rollout chunks too (segdoom/<run>/rollout/*): most of a
    /// training run's traffic, and only `replay publish` reads them back.
    #[arg(long)]
    rollouts: bool,
    /// MiB of messages waiting for the disk at most: what does not fit is
    /// dropped and counted (dropped_queue_full), so a slow disk never slows
    /// the publishers [default: 256].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=65536))]
    queue_mib: Option<u32>,
}

/// Runs the recorder until Ctrl-C/SIGTERM (or `--messages`).
pub fn recorder(args: RecorderArgs) -> anyhow::Result<()> {
    let flags = RecorderFlags {
        out: args.out,
        images: args.images,
        image_every: args.image_every,
        rotate_mb: args.rotate_mb,
        rotate_episodes: args.rotate_episodes,
        flush_s: args.flush_s,
        messages: args.messages,
        id: args.id,
        rollouts: args.rollouts,
        queue_mib: args.queue_mib,
    };
    Ok(process::main(role::resolve_recorder(&args.run, &flags)?, Process::default())?)
}

/// `segdoom replay` arguments.
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// What to do with the recording.
    #[command(subcommand)]
    job: ReplayJob,
}

#[derive(Debug, clap::Subcommand)]
enum ReplayJob {
    /// Put the recorded messages back on the bus, under a run of their own
    /// (`<recorded run>-replay`) unless told otherwise.
    Publish {
        /// The recording (several files of a rotated one, in order).
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Pace: 1 is as recorded, 2 twice as fast, 0 as fast as possible.
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// The run to publish under: keys and the messages' run ids are
        /// rewritten [default: the recorded run's id with `-replay`].
        #[arg(long, conflicts_with = "same_run")]
        run: Option<String>,
        /// Publish on the recorded keys, unchanged: the recorded weights and
        /// rollouts reach whatever runs there now.
        #[arg(long)]
        same_run: bool,
        #[command(flatten)]
        bus: BusArgs,
    },
    /// Per-episode and overall frags, deaths, length, steps/s, weapon shares
    /// and damage, from the capture frames.
    Stats {
        /// The recording.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Print JSON instead of tables.
        #[arg(long)]
        json: bool,
    },
    /// The thesis' positional density heatmap (disk of radius 10, intensity
    /// max(0, 10 - d) per visit) over the map outline, items marked in their
    /// mask colours (clip blue, shells dark blue, shotgun orange, medikit
    /// green); PNG.
    Heatmap {
        /// The recording.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// The map's WAD: a thesis map by name (map1, map1-alt-wall,
        /// map1-alt-all, map2, map3) or a path [default: the `map` in the
        /// recording's metadata].
        #[arg(long, value_name = "NAME|PATH", value_parser = segdoom_common::maps::wad_file_arg)]
        wad: Option<PathBuf>,
        /// The map inside the WAD.
        #[arg(long, default_value = "MAP01")]
        map: String,
        /// Only this actor's positions.
        #[arg(long)]
        actor: Option<String>,
        /// Disk radius in map units (thesis: 10).
        #[arg(long, default_value_t = 10.0)]
        radius: f64,
        /// Image width in pixels.
        #[arg(long, default_value_t = 800)]
        width: u32,
        /// The PNG to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// One episode as an animated GIF: RGB left, the SS mask coloured right.
    Video {
        /// The recording.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// The actor [default: the first in the file].
        #[arg(long)]
        actor: Option<String>,
        /// The environment of that actor.
        #[arg(long, default_value_t = 0)]
        env: u32,
        /// The episode [default: the first recorded].
        #[arg(long)]
        episode: Option<u64>,
        /// Frames per second (the game's pace: 35 tics/s / frame skip 4 = 8.75).
        #[arg(long, default_value_t = 8.75)]
        fps: f64,
        /// At most this many frames.
        #[arg(long)]
        max_frames: Option<u64>,
        /// The GIF to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// A segmentation dataset: the capture frames holding both RGB and the
    /// ground-truth mask, as an MCAP file of CaptureFrames (what
    /// `segdoom segmenter train --data` reads), a Pascal VOC directory or
    /// one numpy `.npz` per episode.
    Dataset {
        /// The recordings.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Keep every n-th frame (consecutive frames are near duplicates).
        #[arg(long, default_value_t = 1)]
        every: u64,
        /// mcap: one file of CaptureFrames, kept encoded. voc: a directory
        /// in the Pascal VOC layout (JPEGImages/ RGB PNGs,
        /// SegmentationClass/ palette PNGs whose pixel values are the class
        /// ids, ImageSets/Segmentation/{train,val}.txt, classes.json). npz: a
        /// directory of one .npz per episode (rgb, ss, step, action, reward)
        /// and classes.json.
        #[arg(long, value_enum, default_value_t = DatasetFormat::Mcap)]
        format: DatasetFormat,
        /// voc: the share of 50-frame blocks held out in val.txt (thesis: a
        /// 90/10 split).
        #[arg(long, default_value_t = 0.1)]
        val_fraction: f64,
        /// The dataset file (mcap) or directory (voc, npz: new or empty) to
        /// write.
        #[arg(long)]
        out: PathBuf,
    },
}

/// What `replay dataset` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum DatasetFormat {
    /// One MCAP file of CaptureFrames.
    Mcap,
    /// The Pascal VOC segmentation layout.
    Voc,
    /// One numpy .npz per episode.
    Npz,
}

/// Runs `segdoom replay`.
pub fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    match args.job {
        ReplayJob::Publish { files, speed, run, same_run, bus } => jobs::publish(&files, speed, run, same_run, &bus)?,
        ReplayJob::Stats { files, json } => jobs::print_stats(&files, json)?,
        ReplayJob::Heatmap { files, wad, map, actor, radius, width, out } => {
            jobs::heatmap(&files, &HeatmapJob { wad, map, actor, radius, width, out })?;
        }
        ReplayJob::Video { files, actor, env, episode, fps, max_frames, out } => {
            jobs::video(&files, &VideoJob { actor, env, episode, fps, max_frames, out })?;
        }
        ReplayJob::Dataset { files, every, format, val_fraction, out } => {
            let format = match format {
                DatasetFormat::Mcap => jobs::DatasetFormat::Mcap,
                DatasetFormat::Voc => jobs::DatasetFormat::Voc,
                DatasetFormat::Npz => jobs::DatasetFormat::Npz,
            };
            jobs::dataset(&files, every, format, val_fraction, &out)?;
        }
    }
    Ok(())
}
