//! `segdoom recorder` and `segdoom replay`: episode logs in MCAP.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use segdoom_cluster::args::RunArgs;
use segdoom_cluster::config::{Maps, Source};
use segdoom_common::bus::BusArgs;
use segdoom_common::keys::{ComponentId, ComponentKind, RunId};
use segdoom_common::presence::Presence;
use segdoom_common::shutdown::{Shutdown, trigger_on_signals};
use segdoom_eplog::read::{LogFile, LogMessage};
use segdoom_eplog::stats;
use segdoom_eplog::write::{Images, LogWriter, WriterOptions};
use segdoom_proto::v1::CaptureFrame;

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
    let r = &args.run;
    let every_run = r.config.is_none() && r.preset.is_none() && r.run.is_none();
    let loaded = r.load(Source::Defaults, Maps::NotNeeded, |_| {})?;
    let section = loaded.config.recorder.clone();
    let run = (!every_run).then(|| loaded.config.run.clone());
    let Some(out) = args.out.clone().or(section.out) else {
        bail!("say where the files go: --out DIR (or `out` in the run config's [recorder])");
    };
    let run_id = run.clone().map(RunId::new).transpose()?;
    let key_exprs = segdoom_eplog::recorder::key_exprs(run_id.as_ref(), args.rollouts || section.rollouts);
    let queue_mib = args.queue_mib.or(section.queue_mib).unwrap_or(segdoom_eplog::recorder::DEFAULT_QUEUE_MIB);
    let queue_bytes = (queue_mib as usize) << 20;
    let mut metadata = BTreeMap::new();
    metadata.insert("run".into(), run.clone().unwrap_or_else(|| "*".into()));
    if let Some(path) = &r.config {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        metadata.insert("config".into(), text);
    }
    // The map as a file here (`replay heatmap` reads it), not as the config names it.
    if let segdoom_actor::env::EnvConfig::Doom(d) = &loaded.config.actor.env
        && let Some(wad) = &d.game.wad
        && !every_run
        && wad.is_file()
    {
        metadata.insert("map".into(), wad.display().to_string());
    }
    if !(args.flush_s.is_finite() && args.flush_s > 0.0) {
        bail!("--flush-s must be a positive number of seconds");
    }
    let options = WriterOptions {
        rotate_bytes: Some(args.rotate_mb.max(1) << 20),
        rotate_episodes: args.rotate_episodes,
        images: args.images,
        image_every: args.image_every.or(section.image_every).unwrap_or(1),
        metadata,
        ..WriterOptions::default()
    };
    let prefix = run.clone().unwrap_or_else(|| "segdoom".into());
    let writer = LogWriter::create(&out, &prefix, options)?;
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let report = runtime.block_on(async {
        let bus = args.run.bus(&loaded.config).as_role(segdoom_common::tls::Role::Recorder);
        let session = bus.open_patiently(crate::roles_cmd::BUS_PATIENCE).await?;
        let (trigger, shutdown) = Shutdown::new();
        trigger_on_signals(trigger);
        let flush = Duration::from_secs_f64(args.flush_s);
        let max = args.messages;
        let who = match &run {
            Some(r) => Some((RunId::new(r.clone())?, ComponentId::new(args.id.clone())?)),
            None => None,
        };
        let r = tokio::task::spawn_blocking(move || {
            let run_recorder = || -> anyhow::Result<_> {
                // A recorder of one run is one of its roles: its id claimed
                // first, live (with stats) once it is subscribed.
                let claim = match &who {
                    Some((run, id)) => Some(Presence::claim(&session, run, ComponentKind::Recorder, id)?),
                    None => None,
                };
                let sub = segdoom_eplog::recorder::Recorder::subscribe_all(&session, &key_exprs, queue_bytes)?;
                let presence = claim.map(segdoom_common::presence::Claim::go_live).transpose()?;
                Ok(sub.record(writer, &shutdown, flush, max, presence.as_ref())?)
            };
            (run_recorder(), session)
        })
        .await
        .context("the recorder thread panicked")?;
        let (r, session) = r;
        let _ = session.close().await;
        anyhow::Ok(r?)
    })?;
    tracing::info!(
        messages = report.written.messages,
        images = report.written.image_messages,
        skipped = report.skipped,
        dropped_queue_full = report.dropped_queue_full,
        messages_per_second = format!("{:.0}", report.messages_per_second()),
        megabytes_per_second = format!("{:.1}", report.megabytes_per_second()),
        files = ?report.written.files,
        "recording stopped"
    );
    if let Some(why) = &report.failure {
        let file = report.ended_file.as_ref().map_or_else(|| "the file".into(), |f| f.display().to_string());
        bail!(
            "the recording stopped early: {why}. {file} reads up to its last complete chunk; {} messages that came \
             after were not recorded",
            report.dropped_write_failed
        );
    }
    Ok(())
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
        ReplayJob::Publish { files, speed, run, same_run, bus } => publish(&files, speed, run, same_run, &bus),
        ReplayJob::Stats { files, json } => print_stats(&files, json),
        ReplayJob::Heatmap { files, wad, map, actor, radius, width, out } => {
            heatmap(&files, wad, &map, actor.as_deref(), radius, width, &out)
        }
        ReplayJob::Video { files, actor, env, episode, fps, max_frames, out } => {
            video(&files, (actor.as_deref(), env, episode), fps, max_frames, &out)
        }
        ReplayJob::Dataset { files, every, format, val_fraction, out } => {
            dataset(&files, every, format, val_fraction, &out)
        }
    }
}

fn read(files: &[PathBuf]) -> anyhow::Result<Vec<LogFile>> {
    Ok(segdoom_eplog::read::open_all(files)?)
}

fn bus_messages(logs: &[LogFile]) -> Vec<&LogMessage> {
    logs.iter().flat_map(|l| &l.messages).filter(|m| m.message_type.starts_with("segdoom.")).collect()
}

fn publish(files: &[PathBuf], speed: f64, run: Option<String>, same_run: bool, bus: &BusArgs) -> anyhow::Result<()> {
    if !(speed.is_finite() && speed >= 0.0) {
        bail!("--speed must be 0 (as fast as possible) or positive");
    }
    let logs = read(files)?;
    let messages = bus_messages(&logs);
    if messages.is_empty() {
        bail!("{}: no segdoom messages to publish", files[0].display());
    }
    let moved;
    let messages: Vec<&LogMessage> = if same_run {
        messages
    } else {
        let recorded = messages
            .iter()
            .find_map(|m| segdoom_common::keys::parse(&m.topic).map(|k| k.run.to_string()))
            .unwrap_or_else(|| "recording".into());
        let run = segdoom_common::keys::RunId::new(run.unwrap_or(format!("{recorded}-replay")))?;
        tracing::info!(from = recorded, to = %run, "publishing under a run of its own (--same-run keeps the recorded keys)");
        moved = segdoom_eplog::replay::rerun(&messages, &run)?;
        moved.iter().collect()
    };
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let _guard = runtime.enter();
    let session = runtime.block_on(bus.open())?;
    let (trigger, shutdown) = Shutdown::new();
    runtime.block_on(async { trigger_on_signals(trigger) });
    let started = Instant::now();
    let sent = segdoom_eplog::replay::publish(&session, &messages, speed, &shutdown);
    let _ = runtime.block_on(async { session.close().await });
    tracing::info!(messages = sent?, seconds = format!("{:.1}", started.elapsed().as_secs_f64()), "replayed");
    Ok(())
}

fn print_stats(files: &[PathBuf], json: bool) -> anyhow::Result<()> {
    let logs = read(files)?;
    let episodes = stats::of_logs(&logs)?;
    if episodes.is_empty() {
        bail!(
            "{}: no capture frames (record with `capture = true` in the actor config)",
            files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(", ")
        );
    }
    let overall = stats::overall(&episodes);
    if json {
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "episodes": episodes, "overall": overall }))?);
        return Ok(());
    }
    println!(
        "{:<12} {:>3} {:>4} {:>6} {:>6} {:>7} {:>6} {:>8} {:>8} {:>8}",
        "actor", "env", "ep", "frags", "deaths", "damage", "steps", "steps/s", "shotgun", "pistol"
    );
    for e in &episodes {
        println!(
            "{:<12} {:>3} {:>4} {:>6.0} {:>6.0} {:>7.0} {:>6} {:>8.1} {:>7.1}% {:>7.1}%{}",
            e.actor,
            e.env,
            e.episode,
            e.frags,
            e.deaths,
            e.damage,
            e.length,
            e.steps_per_second,
            100.0 * e.shotgun_share,
            100.0 * e.pistol_share,
            if e.complete { "" } else { "  (incomplete)" }
        );
    }
    println!(
        "overall: {} complete episodes, {:.2} frags, {:.2} deaths, {:.0} damage, {:.0} steps, {:.1} steps/s, shotgun {:.1}%, pistol {:.1}%",
        overall.episodes,
        overall.frags,
        overall.deaths,
        overall.damage,
        overall.length,
        overall.steps_per_second,
        100.0 * overall.shotgun_share,
        100.0 * overall.pistol_share
    );
    Ok(())
}

fn captures(logs: &[LogFile]) -> anyhow::Result<Vec<CaptureFrame>> {
    let mut out = Vec::new();
    for l in logs {
        for m in l.of_type("segdoom.v1.CaptureFrame") {
            out.push(m.decode::<CaptureFrame>().with_context(|| l.path.display().to_string())?);
        }
    }
    if out.is_empty() {
        bail!(
            "{}: no capture frames (record with `capture = true` in the actor config)",
            logs.first().map_or_else(String::new, |l| l.path.display().to_string())
        );
    }
    Ok(out)
}

fn heatmap(
    files: &[PathBuf],
    wad: Option<PathBuf>,
    map: &str,
    actor: Option<&str>,
    radius: f64,
    width: u32,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let logs = read(files)?;
    let wad = wad
        .or_else(|| logs.iter().find_map(|l| l.metadata.get("map")).map(PathBuf::from))
        .context("which map? pass --wad (the recording's metadata names none: record with --config to store it)")?;
    let geometry = segdoom_eplog::wad::read_map(&wad, map)?;
    let positions: Vec<(f64, f64)> = captures(&logs)?
        .iter()
        .filter(|f| actor.is_none_or(|a| f.actor_id == a))
        .filter_map(|f| f.game_variables.as_ref())
        .map(|v| (f64::from(v.position_x), f64::from(v.position_y)))
        .collect();
    if positions.is_empty() {
        bail!("no positions recorded{}", actor.map_or(String::new(), |a| format!(" for actor {a}")));
    }
    let opt = segdoom_eplog::heatmap::HeatmapOptions { width, radius, ..Default::default() };
    let h = segdoom_eplog::heatmap::render(&geometry, &positions, &opt).context("nothing to draw")?;
    let png = segdoom_eplog::palette::rgb_png(&h.rgb, h.width, h.height)?;
    std::fs::write(out, png).with_context(|| format!("cannot write {}", out.display()))?;
    tracing::info!(positions = positions.len(), width = h.width, height = h.height, out = %out.display(), "heatmap");
    Ok(())
}

fn video(
    files: &[PathBuf],
    (actor, env, episode): (Option<&str>, u32, Option<u64>),
    fps: f64,
    max_frames: Option<u64>,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let logs = read(files)?;
    let frames = captures(&logs)?;
    let actor = actor.map_or_else(|| frames[0].actor_id.clone(), str::to_string);
    let episode = match episode {
        Some(e) => e,
        None => frames
            .iter()
            .find(|f| f.actor_id == actor && f.env_index == env)
            .map(|f| f.episode)
            .with_context(|| format!("no frames of actor {actor} env {env}"))?,
    };
    let chosen: Vec<&CaptureFrame> = frames
        .iter()
        .filter(|f| f.actor_id == actor && f.env_index == env && f.episode == episode)
        .take(max_frames.map_or(usize::MAX, |m| m as usize))
        .collect();
    let Some(first) = chosen.first() else { bail!("no frames of actor {actor} env {env} episode {episode}") };
    let (Some(rgb0), Some(_)) = (&first.rgb, &first.ss) else { bail!("the capture frames lack RGB or masks") };
    let file = std::fs::File::create(out).with_context(|| format!("cannot write {}", out.display()))?;
    let mut gif = segdoom_eplog::video::SideBySide::new(std::io::BufWriter::new(file), rgb0.width, rgb0.height, fps)
        .map_err(|e| anyhow::anyhow!(e))?;
    let bar = indicatif::ProgressBar::new(chosen.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} frames")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    for f in &chosen {
        let (Some(rgb), Some(ss)) = (&f.rgb, &f.ss) else { continue };
        let rgb = segdoom_eplog::write::decode_frame(rgb)?;
        let mask = segdoom_eplog::write::decode_frame(ss)?;
        gif.push(&rgb, &mask).map_err(|e| anyhow::anyhow!(e))?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    tracing::info!(frames = gif.frames, actor, env, episode, out = %out.display(), "video");
    Ok(())
}

fn dataset(
    files: &[PathBuf],
    every: u64,
    format: DatasetFormat,
    val_fraction: f64,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    if every == 0 {
        bail!("--every must be at least 1");
    }
    if format == DatasetFormat::Voc && !(0.0..0.9).contains(&val_fraction) {
        bail!("--val-fraction {val_fraction}: hold out at least 0 and less than 0.9 of the frames (thesis: 0.1)");
    }
    let logs = read(files)?;
    match format {
        DatasetFormat::Mcap => {
            let (kept, seen) = segdoom_eplog::write::dataset(&logs, files, every, out)?;
            tracing::info!(frames = kept, of = seen, out = %out.display(), "dataset");
        }
        DatasetFormat::Voc | DatasetFormat::Npz => {
            let done = if format == DatasetFormat::Voc {
                segdoom_eplog::export::voc(&logs, files, every, val_fraction, out)?
            } else {
                segdoom_eplog::export::npz(&logs, files, every, out)?
            };
            tracing::info!(
                frames = done.frames,
                of = done.seen,
                episodes = done.episodes,
                train = done.train,
                val = done.val,
                out = %out.display(),
                "dataset"
            );
        }
    }
    Ok(())
}
