//! `segdoom bench recorder`: bytes per recorded agent step against the
//! thesis' `.npz` recordings of the same frames (`np.savez_compressed`, made
//! in the same run), and the recorder's throughput against what 8 actors
//! capturing at full speed publish.

use std::path::Path;
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use prost::Message;
use segdoom_actor::config::ActorConfig;
use segdoom_actor::env::{DoomEnvConfig, EnvConfig};
use segdoom_codec::{ImageCodec, encode_image};
use segdoom_common::bus::BusArgs;
use segdoom_common::shutdown::Shutdown;
use segdoom_eplog::write::{Images, LogWriter, WriterOptions, decode_frame, default_image_workers};
use segdoom_inference::PolicyKind;
use segdoom_proto::v1::CaptureFrame;
use serde::Serialize;
use zenoh::Wait;

const NPZ_SIZE: &str = include_str!("../python/npz_size.py");

/// `segdoom bench recorder` arguments.
#[derive(Debug, clap::Args)]
pub struct RecorderBenchArgs {
    /// The game [default WAD: the thesis Map 1 in SEGDOOM_MAPS or ../shared/maps/segdoom beside the checkout].
    #[command(flatten)]
    game: crate::game_args::GameArgs,
    /// Environments of the capturing actor.
    #[arg(long, default_value_t = 2)]
    envs: u32,
    /// Steps per environment to capture.
    #[arg(long, default_value_t = 500)]
    steps: u64,
    /// Simulated actors publishing those frames at once to the recorder.
    #[arg(long, default_value_t = 8)]
    actors: u32,
    /// Image workers of the writer, measured beside 0 (the images made inline
    /// on the writer's thread) [default: the writer's default, one per core up to 2].
    #[arg(long)]
    image_workers: Option<usize>,
    /// Times the writer alone writes the frames, inline and with workers in
    /// turn, when its rate is measured: the best counts (more passes: less
    /// noise from whatever else runs on the machine).
    #[arg(long, default_value_t = 3)]
    passes: u32,
    /// Print JSON instead of tables.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
struct SizeRow {
    content: &'static str,
    segdoom_bytes_per_step: f64,
    npz_bytes_per_step: f64,
    ratio: f64,
}

#[derive(Debug, Serialize)]
struct ThroughputRow {
    images: &'static str,
    /// The codec of the captures' RGB frames: `png` (what actors send) or
    /// `lz4-planar` (what they sent before; today's recorder decodes those
    /// and makes the viewer PNG itself, which is cheaper than the RawImage
    /// it wrote before but still the bulk of its work).
    capture_rgb: &'static str,
    /// Threads making the viewer images (0: inline on the writer's thread).
    image_workers: usize,
    /// The writer alone on captured frames in memory (no bus).
    writer_messages_per_second: f64,
    /// CPU ms per message of the writer's own thread (the part that cannot
    /// be spread over cores), and of the whole process (zstd's and the image
    /// workers' threads too); not swayed by what else runs on the machine.
    writer_thread_cpu_ms: Option<f64>,
    process_cpu_ms: Option<f64>,
    /// The recorder on the bus with the publishers on the same cores.
    messages_per_second: f64,
    megabytes_per_second: f64,
    /// Messages the recorder dropped on the bus (its queue was full).
    dropped: u64,
    demand_messages_per_second: f64,
    keeps_up: bool,
}

fn open(a: BusArgs) -> anyhow::Result<zenoh::Session> {
    zenoh::open(a.zenoh_config()?).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))
}

/// Captures `steps` per env of random play; returns the frames and the
/// actor's steps/s while capturing.
fn capture(args: &RecorderBenchArgs) -> anyhow::Result<(Vec<Vec<u8>>, f64)> {
    let ep = segdoom_common::bus::free_loopback_endpoint()?;
    let sink = open(BusArgs::loopback(vec![ep.clone()], vec![]))?;
    let actor_session = open(BusArgs::loopback(vec![], vec![ep]))?;
    let frames: Arc<Mutex<Vec<Vec<u8>>>> = Arc::default();
    let f = frames.clone();
    let _sub = sink
        .declare_subscriber("segdoom/bench-recorder/capture/**")
        .callback(move |s| {
            f.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(s.payload().to_bytes().into_owned())
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    std::thread::sleep(Duration::from_millis(500));
    let maps = crate::thesis_map1();
    let game = args.game.config(maps.is_file().then_some(maps));
    let config = ActorConfig {
        run: "bench-recorder".into(),
        id: Some("cap".into()),
        envs: args.envs,
        policy: PolicyKind::Random,
        capture: true,
        env: EnvConfig::Doom(DoomEnvConfig { game, ..DoomEnvConfig::default() }),
        ..ActorConfig::default()
    };
    let (_t, shutdown) = Shutdown::new();
    let report = segdoom_actor::service::run(&config, &actor_session, Some(args.steps), &shutdown)?;
    std::thread::sleep(Duration::from_millis(500));
    let _ = actor_session.close().wait();
    let frames = std::mem::take(&mut *frames.lock().unwrap_or_else(std::sync::PoisonError::into_inner));
    if frames.len() as u64 != report.steps {
        bail!("captured {} of {} steps", frames.len(), report.steps);
    }
    Ok((frames, report.steps_per_second()))
}

/// `frames` with their RGB re-encoded as `codec` (the same pixels).
fn with_rgb_codec(frames: &[Vec<u8>], codec: ImageCodec) -> anyhow::Result<Vec<Vec<u8>>> {
    frames
        .iter()
        .map(|b| {
            let mut f = CaptureFrame::decode(b.as_slice())?;
            if let Some(rgb) = &f.rgb {
                f.rgb = Some(encode_image(codec, &decode_frame(rgb)?, rgb.height, rgb.width, 3)?);
            }
            Ok(f.encode_to_vec())
        })
        .collect()
}

/// The file size of `frames` written as a log.
fn mcap_bytes(frames: &[Vec<u8>], images: Images, strip_rgb: bool, dir: &Path) -> anyhow::Result<u64> {
    let options = WriterOptions { images, rotate_bytes: None, ..WriterOptions::default() };
    let frames: Vec<Vec<u8>> = if strip_rgb {
        frames
            .iter()
            .map(|b| {
                let mut f = CaptureFrame::decode(b.as_slice())?;
                f.rgb = None;
                Ok(f.encode_to_vec())
            })
            .collect::<anyhow::Result<_>>()?
    } else {
        frames.to_vec()
    };
    let mut w = LogWriter::create(dir, "size", options)?;
    for (i, data) in frames.iter().enumerate() {
        w.write("segdoom/bench-recorder/capture/cap", i as u64, data)?;
    }
    let stats = w.finish()?;
    let path = stats.files.first().context("no file")?;
    let n = std::fs::metadata(path)?.len();
    std::fs::remove_file(path)?;
    Ok(n)
}

/// CPU seconds (user + system) of `/proc/<which>/stat` (`self`: the
/// process, `thread-self`: this thread); `None` where there is no procfs.
fn cpu_seconds(which: &str) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{which}/stat")).ok()?;
    // Fields after the command name, which is in parentheses: utime, stime are the 12th and 13th.
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    // USER_HZ: 100 on every Linux segdoom runs on.
    Some(ticks / 100.0)
}

/// What the writer alone did (no bus): messages/s and CPU ms per message of
/// its thread and of the process.
struct WriterRun {
    rate: f64,
    thread_cpu_ms: Option<f64>,
    process_cpu_ms: Option<f64>,
}

/// `frames` written into one file by the writer alone, finishing it included.
fn writer_rate(
    frames: &[Vec<u8>],
    (images, image_every): (Images, u32),
    image_workers: usize,
    dir: &Path,
) -> anyhow::Result<WriterRun> {
    let options = WriterOptions { images, image_every, image_workers, rotate_bytes: None, ..WriterOptions::default() };
    let (thread0, process0) = (cpu_seconds("thread-self"), cpu_seconds("self"));
    let started = Instant::now();
    let mut w = LogWriter::create(dir, "rate", options)?;
    for (i, data) in frames.iter().enumerate() {
        w.write("segdoom/bench-recorder/capture/cap", i as u64, data)?;
    }
    let stats = w.finish()?;
    let n = frames.len() as f64;
    let rate = n / started.elapsed().as_secs_f64().max(1e-9);
    let per_message = |before: Option<f64>, which| Some((cpu_seconds(which)? - before?) * 1e3 / n);
    let run = WriterRun {
        rate,
        thread_cpu_ms: per_message(thread0, "thread-self"),
        process_cpu_ms: per_message(process0, "self"),
    };
    for f in &stats.files {
        std::fs::remove_file(f)?;
    }
    Ok(run)
}

fn npz_sizes(frames: &[Vec<u8>], dir: &Path) -> anyhow::Result<(u64, u64)> {
    let (mut masks, mut rgb, mut steps) = (Vec::new(), Vec::new(), Vec::new());
    let (mut h, mut w) = (0, 0);
    for bytes in frames {
        let f = CaptureFrame::decode(bytes.as_slice())?;
        let (Some(r), Some(s)) = (&f.rgb, &f.ss) else { bail!("a capture frame without RGB or mask") };
        (h, w) = (s.height, s.width);
        masks.extend(decode_frame(s)?);
        rgb.extend(decode_frame(r)?);
        let v = f.game_variables.unwrap_or_default();
        let ammo = v.selected_weapon_ammo;
        for x in [f.action as f32, f.reward, v.position_x, v.position_y, v.angle, v.health, ammo, v.frags] {
            steps.extend(x.to_le_bytes());
        }
    }
    std::fs::write(dir.join("masks.u8"), masks)?;
    std::fs::write(dir.join("rgb.u8"), rgb)?;
    std::fs::write(dir.join("steps.f32"), steps)?;
    std::fs::write(
        dir.join("shape.json"),
        serde_json::json!({"n": frames.len(), "height": h, "width": w}).to_string(),
    )?;
    std::fs::write(dir.join("npz_size.py"), NPZ_SIZE)?;
    let out = Command::new(env!("SEGDOOM_PYTHON_EXE")).arg(dir.join("npz_size.py")).arg(dir).output()?;
    if !out.status.success() {
        bail!("the npz baseline failed: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("npz baseline output")?;
    Ok((v["ss_bytes"].as_u64().context("ss_bytes")?, v["rgb_ss_bytes"].as_u64().context("rgb_ss_bytes")?))
}

/// `actors` publishers send every frame at full speed to one recorder:
/// its messages/s, MB/s and the messages it dropped.
fn throughput(
    frames: &[Vec<u8>],
    actors: u32,
    (images, image_every): (Images, u32),
    image_workers: usize,
    dir: &Path,
) -> anyhow::Result<(f64, f64, u64)> {
    let ep = segdoom_common::bus::free_loopback_endpoint()?;
    let rec_session = open(BusArgs::loopback(vec![ep.clone()], vec![]))?;
    let options = WriterOptions { images, image_every, image_workers, rotate_bytes: None, ..WriterOptions::default() };
    let writer = LogWriter::create(dir, "throughput", options)?;
    let total = frames.len() as u64 * u64::from(actors);
    let (_t, shutdown) = Shutdown::new();
    let publishers: Vec<zenoh::Session> =
        (0..actors).map(|_| open(BusArgs::loopback(vec![], vec![ep.clone()]))).collect::<anyhow::Result<_>>()?;
    let report = std::thread::scope(|s| {
        let rec = s.spawn(|| {
            segdoom_eplog::recorder::record(
                &rec_session,
                "segdoom/bench-recorder/**",
                writer,
                &shutdown,
                Duration::from_secs(1),
                Some(total),
                None,
            )
        });
        std::thread::sleep(Duration::from_millis(1000));
        for (i, session) in publishers.iter().enumerate() {
            s.spawn(move || -> anyhow::Result<()> {
                let p = session
                    .declare_publisher(format!("segdoom/bench-recorder/capture/actor-{i}"))
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .wait()
                    .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
                for f in frames {
                    p.put(f.clone()).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
                }
                Ok(())
            });
        }
        rec.join()
    });
    let report = report.map_err(|_| anyhow::anyhow!("the recorder thread panicked"))??;
    for p in publishers {
        let _ = p.close().wait();
    }
    for f in &report.written.files {
        let _ = std::fs::remove_file(f);
    }
    // A recorder that cannot keep up drops what its queue cannot hold: that
    // is a result (counted), anything else missing is not.
    if report.written.messages + report.dropped_queue_full < total {
        bail!(
            "the recorder got {} of {total} messages ({} dropped)",
            report.written.messages,
            report.dropped_queue_full
        );
    }
    Ok((report.messages_per_second(), report.megabytes_per_second(), report.dropped_queue_full))
}

/// Runs the benchmark.
pub fn recorder(args: RecorderBenchArgs) -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    tracing::info!(envs = args.envs, steps = args.steps, "capturing a real deathmatch");
    let started = Instant::now();
    let (frames, actor_rate) = capture(&args)?;
    tracing::info!(frames = frames.len(), seconds = format!("{:.1}", started.elapsed().as_secs_f64()), "captured");
    let n = frames.len() as f64;
    let (npz_ss, npz_rgb_ss) = npz_sizes(&frames, dir.path())?;
    let ss = mcap_bytes(&frames, Images::None, true, dir.path())?;
    let rgb_ss = mcap_bytes(&frames, Images::None, false, dir.path())?;
    let viewer = mcap_bytes(&frames, Images::All, false, dir.path())?;
    // The same frames as actors captured them before they sent PNG.
    let lz4_frames = with_rgb_codec(&frames, ImageCodec::Lz4Planar)?;
    let rgb_ss_lz4 = mcap_bytes(&lz4_frames, Images::None, false, dir.path())?;
    let sizes = vec![
        SizeRow {
            content: "SS capture (no viewer images)",
            segdoom_bytes_per_step: ss as f64 / n,
            npz_bytes_per_step: npz_ss as f64 / n,
            ratio: ss as f64 / npz_ss as f64,
        },
        SizeRow {
            content: "RGB+SS capture (no viewer images)",
            segdoom_bytes_per_step: rgb_ss as f64 / n,
            npz_bytes_per_step: npz_rgb_ss as f64 / n,
            ratio: rgb_ss as f64 / npz_rgb_ss as f64,
        },
        SizeRow {
            content: "RGB+SS capture, RGB lz4-planar",
            segdoom_bytes_per_step: rgb_ss_lz4 as f64 / n,
            npz_bytes_per_step: npz_rgb_ss as f64 / n,
            ratio: rgb_ss_lz4 as f64 / npz_rgb_ss as f64,
        },
        SizeRow {
            content: "RGB+SS capture + Foxglove images",
            segdoom_bytes_per_step: viewer as f64 / n,
            npz_bytes_per_step: npz_rgb_ss as f64 / n,
            ratio: viewer as f64 / npz_rgb_ss as f64,
        },
    ];
    // What 8 actors like the one above publish, each at its full speed.
    let demand = actor_rate * f64::from(args.actors);
    let pool = args.image_workers.unwrap_or_else(default_image_workers);
    let mut rows = Vec::new();
    for (name, images, every, capture_rgb, frames) in [
        ("all", Images::All, 1, "png", &frames),
        ("all", Images::All, 1, "lz4-planar", &lz4_frames),
        ("all/4", Images::All, 4, "png", &frames),
        ("ss", Images::Ss, 1, "png", &frames),
        ("none", Images::None, 1, "png", &frames),
    ] {
        // Without images there is nothing for workers to do: one row.
        let workers: &[usize] = if images == Images::None || pool == 0 { &[0] } else { &[0, pool] };
        // The best rate of the passes, and the least CPU (a pass that was
        // preempted still used what it used, but its ticks are coarse).
        let mut best: Vec<Option<WriterRun>> = workers.iter().map(|_| None).collect();
        for _ in 0..args.passes.max(1) {
            for (b, &image_workers) in best.iter_mut().zip(workers) {
                let r = writer_rate(frames, (images, every), image_workers, dir.path())?;
                let min = |a: Option<f64>, b: Option<f64>| match (a, b) {
                    (Some(a), Some(b)) => Some(a.min(b)),
                    (a, b) => a.or(b),
                };
                *b = Some(match b.take() {
                    None => r,
                    Some(old) => WriterRun {
                        rate: old.rate.max(r.rate),
                        thread_cpu_ms: min(old.thread_cpu_ms, r.thread_cpu_ms),
                        process_cpu_ms: min(old.process_cpu_ms, r.process_cpu_ms),
                    },
                });
            }
        }
        for (run, &image_workers) in best.into_iter().zip(workers) {
            let run = run.context("no pass")?;
            let alone = run.rate;
            tracing::info!(actors = args.actors, images = name, image_workers, "recorder throughput");
            let (mps, mbps, dropped) = throughput(frames, args.actors, (images, every), image_workers, dir.path())?;
            rows.push(ThroughputRow {
                images: name,
                capture_rgb,
                image_workers,
                writer_messages_per_second: alone,
                writer_thread_cpu_ms: run.thread_cpu_ms,
                process_cpu_ms: run.process_cpu_ms,
                messages_per_second: mps,
                megabytes_per_second: mbps,
                dropped,
                demand_messages_per_second: demand,
                keeps_up: alone >= demand,
            });
        }
    }
    if args.json {
        let doc = serde_json::json!({ "steps": frames.len(), "actor_capture_steps_per_second": actor_rate,
            "sizes": sizes, "throughput": rows });
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!(
        "{} captured steps ({} envs, random policy); the actor captured at {actor_rate:.0} steps/s",
        frames.len(),
        args.envs
    );
    println!();
    println!("{:<40} {:>14} {:>16} {:>8}", "bytes per agent step", "segdoom MCAP", "thesis .npz", "ratio");
    for r in &sizes {
        println!(
            "{:<40} {:>14.0} {:>16.0} {:>7.2}x",
            r.content, r.segdoom_bytes_per_step, r.npz_bytes_per_step, r.ratio
        );
    }
    println!();
    println!("demand: {} actors x {actor_rate:.0} steps/s = {demand:.0} capture messages/s", args.actors);
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get);
    let bus = format!("bus, {} publishers msg/s", args.actors);
    println!(
        "{:<8} {:>11} {:>14} {:>18} {:>12} {:>10} {:>10} {:>10} {:>24} {:>10} {:>9}",
        "images",
        "capture rgb",
        "image workers",
        "writer alone msg/s",
        "writer ms/msg",
        "cpu ms/msg",
        "demand",
        "keeps up",
        bus,
        "bus MB/s",
        "dropped"
    );
    let ms = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.3}"));
    for r in &rows {
        let workers = if r.image_workers == 0 { "0 (inline)".to_string() } else { r.image_workers.to_string() };
        println!(
            "{:<8} {:>11} {:>14} {:>18.0} {:>12} {:>10} {:>10.0} {:>10} {:>24.0} {:>10.1} {:>9}",
            r.images,
            r.capture_rgb,
            workers,
            r.writer_messages_per_second,
            ms(r.writer_thread_cpu_ms),
            ms(r.process_cpu_ms),
            r.demand_messages_per_second,
            r.keeps_up,
            r.messages_per_second,
            r.megabytes_per_second,
            r.dropped
        );
    }
    println!("(all/4: viewer images for every 4th step; image workers 0: made on the writer's thread;");
    println!(" capture rgb: png is what actors send, passed to the viewer channel as it is; lz4-planar (what they");
    println!(" sent before) is decoded and made PNG by the recorder;");
    println!(" writer ms/msg: CPU of the writer's own thread, cpu ms/msg: of all its threads (zstd's too);");
    println!(" keeps up: the writer alone against the demand; on the bus the publishers share the recorder's");
    println!(" {cores} cores, and dropped counts what did not fit its queue)");
    Ok(())
}
