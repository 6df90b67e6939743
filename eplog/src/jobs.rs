//! The `segdoom replay` jobs: a recording back onto the bus, its episode
//! statistics as a table, a heatmap, a video and a segmentation dataset,
//! one function each.

use std::path::{Path, PathBuf};
use std::time::Instant;

use segdoom_common::bus::BusArgs;
use segdoom_common::shutdown::{Shutdown, trigger_on_signals};
use segdoom_proto::v1::CaptureFrame;

use crate::read::{LogFile, LogMessage};
use crate::{Error, Result, stats};

/// What `replay dataset` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DatasetFormat {
    /// One MCAP file of CaptureFrames.
    Mcap,
    /// The Pascal VOC segmentation layout.
    Voc,
    /// One numpy .npz per episode.
    Npz,
}

fn read(files: &[PathBuf]) -> Result<Vec<LogFile>> {
    crate::read::open_all(files)
}

fn bus_messages(logs: &[LogFile]) -> Vec<&LogMessage> {
    logs.iter().flat_map(|l| &l.messages).filter(|m| m.message_type.starts_with("segdoom.")).collect()
}

fn json(value: &impl serde::Serialize) -> Result<String> {
    serde_json::to_string_pretty(value).map_err(|e| Error::Job(format!("cannot write JSON: {e}")))
}

fn cannot_write(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |e| Error::Io { path: path.to_path_buf(), message: format!("cannot write: {e}") }
}

/// `replay publish`: puts the recorded messages of `files` back on the bus
/// at `speed` times their pace (0: as fast as possible), under `run`
/// (default: `<recorded run>-replay`) unless `same_run`.
pub fn publish(files: &[PathBuf], speed: f64, run: Option<String>, same_run: bool, bus: &BusArgs) -> Result<()> {
    if !(speed.is_finite() && speed >= 0.0) {
        return Err(Error::Job("--speed must be 0 (as fast as possible) or positive".into()));
    }
    let logs = read(files)?;
    let messages = bus_messages(&logs);
    if messages.is_empty() {
        return Err(Error::Job(format!("{}: no segdoom messages to publish", files[0].display())));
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
        moved = crate::replay::rerun(&messages, &run)?;
        moved.iter().collect()
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Error::Job(format!("cannot start the async runtime: {e}")))?;
    let _guard = runtime.enter();
    let session = runtime.block_on(bus.open())?;
    let (trigger, shutdown) = Shutdown::new();
    runtime.block_on(async { trigger_on_signals(trigger) });
    let started = Instant::now();
    let sent = crate::replay::publish(&session, &messages, speed, &shutdown);
    let _ = runtime.block_on(async { session.close().await });
    tracing::info!(messages = sent?, seconds = format!("{:.1}", started.elapsed().as_secs_f64()), "replayed");
    Ok(())
}

/// `replay stats`: per-episode and overall statistics of `files`, printed
/// as a table (or as JSON).
pub fn print_stats(files: &[PathBuf], as_json: bool) -> Result<()> {
    let logs = read(files)?;
    let episodes = stats::of_logs(&logs)?;
    if episodes.is_empty() {
        return Err(Error::Job(format!(
            "{}: no capture frames (record with `capture = true` in the actor config)",
            files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(", ")
        )));
    }
    let overall = stats::overall(&episodes);
    if as_json {
        println!("{}", json(&serde_json::json!({ "episodes": episodes, "overall": overall }))?);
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

fn captures(logs: &[LogFile]) -> Result<Vec<CaptureFrame>> {
    let mut out = Vec::new();
    for l in logs {
        for m in l.of_type("segdoom.v1.CaptureFrame") {
            out.push(
                m.decode::<CaptureFrame>()
                    .map_err(|e| Error::Format { path: l.path.clone(), message: e.to_string() })?,
            );
        }
    }
    if out.is_empty() {
        return Err(Error::Job(format!(
            "{}: no capture frames (record with `capture = true` in the actor config)",
            logs.first().map_or_else(String::new, |l| l.path.display().to_string())
        )));
    }
    Ok(out)
}

/// What `replay heatmap` draws.
#[derive(Debug, Clone)]
pub struct HeatmapJob {
    /// The map's WAD [default: the `map` in the recording's metadata].
    pub wad: Option<PathBuf>,
    /// The map inside the WAD.
    pub map: String,
    /// Only this actor's positions.
    pub actor: Option<String>,
    /// Disk radius in map units.
    pub radius: f64,
    /// Image width in pixels.
    pub width: u32,
    /// The PNG to write.
    pub out: PathBuf,
}

/// `replay heatmap`: the thesis' positional density heatmap of `files` over
/// the map outline, as a PNG.
pub fn heatmap(files: &[PathBuf], job: &HeatmapJob) -> Result<()> {
    let (map, actor, out) = (job.map.as_str(), job.actor.as_deref(), job.out.as_path());
    let logs = read(files)?;
    let wad = job
        .wad
        .clone()
        .or_else(|| logs.iter().find_map(|l| l.metadata.get("map")).map(PathBuf::from))
        .ok_or_else(|| {
            Error::Job(
                "which map? pass --wad (the recording's metadata names none: record with --config to store it)".into(),
            )
        })?;
    let geometry = crate::wad::read_map(&wad, map)?;
    let positions: Vec<(f64, f64)> = captures(&logs)?
        .iter()
        .filter(|f| actor.is_none_or(|a| f.actor_id == a))
        .filter_map(|f| f.game_variables.as_ref())
        .map(|v| (f64::from(v.position_x), f64::from(v.position_y)))
        .collect();
    if positions.is_empty() {
        return Err(Error::Job(format!(
            "no positions recorded{}",
            actor.map_or(String::new(), |a| format!(" for actor {a}"))
        )));
    }
    let opt = crate::heatmap::HeatmapOptions { width: job.width, radius: job.radius, ..Default::default() };
    let h = crate::heatmap::render(&geometry, &positions, &opt).ok_or_else(|| Error::Job("nothing to draw".into()))?;
    let png = crate::palette::rgb_png(&h.rgb, h.width, h.height)
        .map_err(|e| Error::Io { path: out.to_path_buf(), message: e.to_string() })?;
    std::fs::write(out, png).map_err(cannot_write(out))?;
    tracing::info!(positions = positions.len(), width = h.width, height = h.height, out = %out.display(), "heatmap");
    Ok(())
}

/// What `replay video` renders.
#[derive(Debug, Clone)]
pub struct VideoJob {
    /// The actor [default: the first in the file].
    pub actor: Option<String>,
    /// The environment of that actor.
    pub env: u32,
    /// The episode [default: the first recorded].
    pub episode: Option<u64>,
    /// Frames per second.
    pub fps: f64,
    /// At most this many frames.
    pub max_frames: Option<u64>,
    /// The GIF to write.
    pub out: PathBuf,
}

/// `replay video`: one episode of `files` as an animated GIF, RGB left,
/// the SS mask coloured right.
pub fn video(files: &[PathBuf], job: &VideoJob) -> Result<()> {
    let (env, out) = (job.env, job.out.as_path());
    let logs = read(files)?;
    let frames = captures(&logs)?;
    let actor = job.actor.clone().unwrap_or_else(|| frames[0].actor_id.clone());
    let episode = match job.episode {
        Some(e) => e,
        None => frames
            .iter()
            .find(|f| f.actor_id == actor && f.env_index == env)
            .map(|f| f.episode)
            .ok_or_else(|| Error::Job(format!("no frames of actor {actor} env {env}")))?,
    };
    let chosen: Vec<&CaptureFrame> = frames
        .iter()
        .filter(|f| f.actor_id == actor && f.env_index == env && f.episode == episode)
        .take(job.max_frames.map_or(usize::MAX, |m| m as usize))
        .collect();
    let Some(first) = chosen.first() else {
        return Err(Error::Job(format!("no frames of actor {actor} env {env} episode {episode}")));
    };
    let (Some(rgb0), Some(_)) = (&first.rgb, &first.ss) else {
        return Err(Error::Job("the capture frames lack RGB or masks".into()));
    };
    let gif_error = |message: String| Error::Io { path: out.to_path_buf(), message };
    let file = std::fs::File::create(out).map_err(cannot_write(out))?;
    let mut gif = crate::video::SideBySide::new(std::io::BufWriter::new(file), rgb0.width, rgb0.height, job.fps)
        .map_err(gif_error)?;
    let bar = indicatif::ProgressBar::new(chosen.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} frames")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    for f in &chosen {
        let (Some(rgb), Some(ss)) = (&f.rgb, &f.ss) else { continue };
        let rgb = crate::write::decode_frame(rgb)?;
        let mask = crate::write::decode_frame(ss)?;
        gif.push(&rgb, &mask).map_err(gif_error)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    tracing::info!(frames = gif.frames, actor, env, episode, out = %out.display(), "video");
    Ok(())
}

/// `replay dataset`: every `every`-th capture frame of `files` holding
/// both RGB and the ground-truth mask, written to `out` as `format`
/// (`val_fraction`: the held-out share of a VOC layout).
pub fn dataset(files: &[PathBuf], every: u64, format: DatasetFormat, val_fraction: f64, out: &Path) -> Result<()> {
    if every == 0 {
        return Err(Error::Job("--every must be at least 1".into()));
    }
    if format == DatasetFormat::Voc && !(0.0..0.9).contains(&val_fraction) {
        return Err(Error::Job(format!(
            "--val-fraction {val_fraction}: hold out at least 0 and less than 0.9 of the frames (thesis: 0.1)"
        )));
    }
    let logs = read(files)?;
    match format {
        DatasetFormat::Mcap => {
            let (kept, seen) = crate::write::dataset(&logs, files, every, out)?;
            tracing::info!(frames = kept, of = seen, out = %out.display(), "dataset");
        }
        DatasetFormat::Voc | DatasetFormat::Npz => {
            let done = if format == DatasetFormat::Voc {
                crate::export::voc(&logs, files, every, val_fraction, out)?
            } else {
                crate::export::npz(&logs, files, every, out)?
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
