//! `segdoom recorder` and `segdoom replay`: episode logs in MCAP.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use segdoom_common::bus::BusArgs;
use segdoom_common::shutdown::{Shutdown, trigger_on_signals};
use segdoom_eplog::read::{LogFile, LogMessage};
use segdoom_eplog::stats::{self, EpisodeStats};
use segdoom_eplog::write::{Images, LogWriter, WriterOptions};
use segdoom_proto::v1::{CaptureFrame, EpisodeSummary};
use zenoh::Wait;

/// `segdoom recorder` arguments.
#[derive(Debug, clap::Args)]
pub struct RecorderArgs {
    /// Directory the MCAP files go to (`<run>-NNNN.mcap`).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// The run to record (`segdoom/<run>/**`) [default: every run, `segdoom/**`].
    #[arg(long)]
    run: Option<String>,
    /// Viewer image channels beside each capture channel: all (RGB and
    /// coloured masks), ss (masks only) or none.
    #[arg(long, default_value = "all")]
    images: Images,
    /// Viewer images for every n-th step only (the protobuf channels keep
    /// every step): 4 lets one recorder keep up with more actors.
    #[arg(long, default_value_t = 1)]
    image_every: u32,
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
    /// The run's config, stored in each file's metadata (with its map).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Stop after this many messages [default: run until Ctrl-C].
    #[arg(long)]
    messages: Option<u64>,
    #[command(flatten)]
    bus: BusArgs,
}

/// Runs the recorder until Ctrl-C/SIGTERM (or `--messages`).
pub fn recorder(args: RecorderArgs) -> anyhow::Result<()> {
    let key = match &args.run {
        Some(r) => format!("segdoom/{}/**", segdoom_common::keys::RunId::new(r.clone())?),
        None => "segdoom/**".into(),
    };
    let mut metadata = BTreeMap::new();
    metadata.insert("run".into(), args.run.clone().unwrap_or_else(|| "*".into()));
    if let Some(path) = &args.config {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        if let Some(wad) = text.lines().find_map(|l| l.trim().strip_prefix("wad = ")) {
            metadata.insert("map".into(), wad.trim_matches('"').to_string());
        }
        metadata.insert("config".into(), text);
    }
    if !(args.flush_s.is_finite() && args.flush_s > 0.0) {
        bail!("--flush-s must be a positive number of seconds");
    }
    let options = WriterOptions {
        rotate_bytes: Some(args.rotate_mb.max(1) << 20),
        rotate_episodes: args.rotate_episodes,
        images: args.images,
        image_every: args.image_every,
        metadata,
        ..WriterOptions::default()
    };
    let prefix = args.run.clone().unwrap_or_else(|| "segdoom".into());
    let writer = LogWriter::create(&args.out, &prefix, options)?;
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let report = runtime.block_on(async {
        let session = args.bus.open().await?;
        let (trigger, shutdown) = Shutdown::new();
        trigger_on_signals(trigger);
        let flush = Duration::from_secs_f64(args.flush_s);
        let max = args.messages;
        let r = tokio::task::spawn_blocking(move || {
            let r = segdoom_eplog::recorder::record(&session, &key, writer, &shutdown, flush, max);
            (r, session)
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
        messages_per_second = format!("{:.0}", report.messages_per_second()),
        megabytes_per_second = format!("{:.1}", report.megabytes_per_second()),
        files = ?report.written.files,
        "recording stopped"
    );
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
    /// Put the recorded messages back on the bus under their keys.
    Publish {
        /// The recording (several files of a rotated one, in order).
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Pace: 1 is as recorded, 2 twice as fast, 0 as fast as possible.
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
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
        /// The map's WAD [default: the `map` in the recording's metadata].
        #[arg(long)]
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
    /// `segdoom segmenter train --data` reads).
    Dataset {
        /// The recordings.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Keep every n-th frame (consecutive frames are near duplicates).
        #[arg(long, default_value_t = 1)]
        every: u64,
        /// The dataset file to write.
        #[arg(long)]
        out: PathBuf,
    },
}

/// Runs `segdoom replay`.
pub fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    match args.job {
        ReplayJob::Publish { files, speed, bus } => publish(&files, speed, &bus),
        ReplayJob::Stats { files, json } => print_stats(&files, json),
        ReplayJob::Heatmap { files, wad, map, actor, radius, width, out } => {
            heatmap(&files, wad, &map, actor.as_deref(), radius, width, &out)
        }
        ReplayJob::Video { files, actor, env, episode, fps, max_frames, out } => {
            video(&files, (actor.as_deref(), env, episode), fps, max_frames, &out)
        }
        ReplayJob::Dataset { files, every, out } => dataset(&files, every, &out),
    }
}

fn read(files: &[PathBuf]) -> anyhow::Result<Vec<LogFile>> {
    Ok(segdoom_eplog::read::open_all(files)?)
}

fn bus_messages(logs: &[LogFile]) -> Vec<&LogMessage> {
    logs.iter().flat_map(|l| &l.messages).filter(|m| m.message_type.starts_with("segdoom.")).collect()
}

fn publish(files: &[PathBuf], speed: f64, bus: &BusArgs) -> anyhow::Result<()> {
    if !(speed.is_finite() && speed >= 0.0) {
        bail!("--speed must be 0 (as fast as possible) or positive");
    }
    let logs = read(files)?;
    let messages = bus_messages(&logs);
    if messages.is_empty() {
        bail!("{}: no segdoom messages to publish", files[0].display());
    }
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let _guard = runtime.enter();
    let session = runtime.block_on(bus.open())?;
    let (trigger, shutdown) = Shutdown::new();
    runtime.block_on(async { trigger_on_signals(trigger) });
    // Give subscribers a moment to find us, as a live publisher would have.
    std::thread::sleep(Duration::from_millis(500));
    let t0 = messages[0].log_time;
    let started = Instant::now();
    let mut publishers = BTreeMap::new();
    for (i, m) in messages.iter().enumerate() {
        if shutdown.is_triggered() {
            break;
        }
        if speed > 0.0 {
            let due = Duration::from_secs_f64(m.log_time.saturating_sub(t0) as f64 / 1e9 / speed);
            if let Some(wait) = due.checked_sub(started.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        if !publishers.contains_key(&m.topic) {
            let p = session
                .declare_publisher(m.topic.clone())
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .wait()
                .map_err(|e| anyhow::anyhow!("cannot publish on {}: {e}", m.topic))?;
            publishers.insert(m.topic.clone(), p);
        }
        if let Some(p) = publishers.get(&m.topic) {
            p.put(m.data.clone()).wait().map_err(|e| anyhow::anyhow!("publish {}: {e}", m.topic))?;
        }
        if i % 10_000 == 9_999 {
            tracing::info!(published = i + 1, of = messages.len(), "replaying");
        }
    }
    // Let the last messages leave before the session closes.
    std::thread::sleep(Duration::from_millis(500));
    drop(publishers);
    let _ = runtime.block_on(async { session.close().await });
    tracing::info!(messages = messages.len(), seconds = format!("{:.1}", started.elapsed().as_secs_f64()), "replayed");
    Ok(())
}

/// Episode statistics of a recording, and the actors' own summaries in it.
pub fn episode_stats(logs: &[LogFile]) -> anyhow::Result<(Vec<EpisodeStats>, Vec<EpisodeSummary>)> {
    let mut frames = Vec::new();
    let mut summaries = Vec::new();
    for l in logs {
        for m in &l.messages {
            match m.message_type.as_str() {
                "segdoom.v1.CaptureFrame" => frames.push(m.decode::<CaptureFrame>()?),
                "segdoom.v1.EpisodeSummary" => summaries.push(m.decode::<EpisodeSummary>()?),
                _ => {}
            }
        }
    }
    Ok((stats::episodes(frames), summaries))
}

fn print_stats(files: &[PathBuf], json: bool) -> anyhow::Result<()> {
    let logs = read(files)?;
    let (episodes, _) = episode_stats(&logs)?;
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

fn dataset(files: &[PathBuf], every: u64, out: &std::path::Path) -> anyhow::Result<()> {
    if every == 0 {
        bail!("--every must be at least 1");
    }
    let logs = read(files)?;
    let dir = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    let mut metadata = BTreeMap::new();
    metadata.insert("dataset".into(), "segmentation: CaptureFrame rgb + ss (ground truth)".into());
    metadata.insert("sources".into(), files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(","));
    let options = WriterOptions { images: Images::None, rotate_bytes: None, metadata, ..WriterOptions::default() };
    let tmp = tempfile::tempdir_in(dir)?;
    let mut writer = LogWriter::create(tmp.path(), "dataset", options)?;
    let (mut kept, mut seen) = (0u64, 0u64);
    for l in &logs {
        for m in l.of_type("segdoom.v1.CaptureFrame") {
            let f = m.decode::<CaptureFrame>()?;
            if f.rgb.is_none() || f.ss.is_none() {
                continue;
            }
            seen += 1;
            if (seen - 1) % every == 0 {
                writer.write(&m.topic, m.log_time, &m.data)?;
                kept += 1;
            }
        }
    }
    if kept == 0 {
        bail!("no capture frames with RGB and masks in the recording");
    }
    let stats = writer.finish()?;
    let written = stats.files.first().context("no file written")?;
    std::fs::rename(written, out).with_context(|| format!("cannot write {}", out.display()))?;
    tracing::info!(frames = kept, of = seen, out = %out.display(), "dataset");
    Ok(())
}
