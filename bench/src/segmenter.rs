//! `segdoom bench segmenter`: what batching buys the segmentation service,
//! and what served masks cost an actor.
//!
//! 1. Forward passes: frames/s of `Segmenter::predict` at batch 1, 4, 16 and
//!    32 on the same device (the baseline is batch 1, one frame at a time,
//!    as the thesis' per-environment model copies ran).
//! 2. The service: `segmenter serve`'s loop on a loopback session with C
//!    clients sending one-frame requests concurrently, C = 1 (the baseline)
//!    and more: frames/s and the batches it formed.
//! 3. The actor: agent steps/s with `ss_source = "model"` against ground-truth
//!    SS on the same game, with the thesis' ~4 steps/s per env as the anchor.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use prost::Message;
use segdoom_actor::config::ActorConfig;
use segdoom_actor::env::{DoomEnvConfig, EnvConfig};
use segdoom_actor::segment::SsSource;
use segdoom_common::bus::BusArgs;
use segdoom_common::keys::{ComponentId, RunId};
use segdoom_common::shutdown::Shutdown;
use segdoom_inference::PolicyKind;
use segdoom_proto::v1::{SegmentReply, SegmentRequest};
use segdoom_segmenter::model::{Backbone, ModelSpec, Segmenter};
use segdoom_segmenter::serve::{ServeConfig, ServeReport, serve};
use serde::Serialize;
use tch::{Device, Kind, Tensor};
use zenoh::Wait;

/// `segdoom bench segmenter` arguments.
#[derive(Debug, clap::Args)]
pub struct SegmenterBenchArgs {
    /// A model file [default: a randomly initialised model of --backbone;
    /// speed does not depend on the weights].
    #[arg(long, value_name = "FILE")]
    model: Option<PathBuf>,
    /// The backbone when no --model is given (or of a torchvision export).
    #[arg(long, value_enum, default_value = "mobilenet_v3_large")]
    backbone: Backbone,
    /// Batch sizes of the forward-pass and service rows.
    #[arg(long, value_delimiter = ',', default_value = "1,4,16,32")]
    batches: Vec<usize>,
    /// Seconds per forward-pass measurement.
    #[arg(long, default_value_t = 8.0)]
    seconds: f64,
    /// Agent steps per env in each actor measurement (0 skips the actor rows).
    #[arg(long, default_value_t = 100)]
    steps: u64,
    /// Environments of the actor.
    #[arg(long, default_value_t = 2)]
    envs: u32,
    /// The game of the actor rows [default WAD: the thesis Map 1 at
    /// ../shared/maps/segdoom].
    #[command(flatten)]
    game: crate::game_args::GameArgs,
    #[command(flatten)]
    device: crate::DeviceArgs,
    /// Compute in bfloat16 (every row: forward, service and actor).
    #[arg(long)]
    bf16: bool,
    /// Print JSON instead of tables.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
struct ForwardRow {
    batch: usize,
    frames_per_second: f64,
    ms_per_batch: f64,
    vs_batch_1: f64,
}

#[derive(Debug, Serialize)]
struct ServiceRow {
    clients: usize,
    frames_per_second: f64,
    mean_batch: f64,
    latency_p50_ms: f64,
    latency_p99_ms: f64,
    vs_one_client: f64,
}

#[derive(Debug, Serialize)]
struct ActorRow {
    ss_source: String,
    steps_per_second: f64,
    steps_per_second_per_env: f64,
    online_miou: Option<f64>,
}

#[derive(Debug, Serialize)]
struct Report {
    device: String,
    precision: &'static str,
    backbone: Backbone,
    frame: [u32; 2],
    forward: Vec<ForwardRow>,
    service: Vec<ServiceRow>,
    actor: Vec<ActorRow>,
    thesis_steps_per_second_per_env: f64,
}

const HEIGHT: u32 = 144;
const WIDTH: u32 = 256;

fn frames(n: usize) -> Tensor {
    Tensor::randint(256, [n as i64, HEIGHT as i64, WIDTH as i64, 3], (Kind::Uint8, Device::Cpu))
}

fn forward_rate(model: &Segmenter, batch: usize, seconds: f64) -> f64 {
    let x = frames(batch);
    let _ = model.predict(&x); // warm-up: allocator, kernels
    let started = Instant::now();
    let mut n = 0usize;
    while started.elapsed().as_secs_f64() < seconds || n == 0 {
        let _ = model.predict(&x);
        n += batch;
    }
    n as f64 / started.elapsed().as_secs_f64()
}

fn open(a: BusArgs) -> anyhow::Result<zenoh::Session> {
    zenoh::open(a.zenoh_config()?).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))
}

/// The service with `clients` threads each sending one-frame requests back
/// to back for `requests_each`.
fn service_row(
    model: &Segmenter,
    clients: usize,
    max_batch: usize,
    requests_each: usize,
) -> anyhow::Result<ServeReport> {
    let ep = segdoom_common::bus::free_loopback_endpoint()?;
    let server = open(BusArgs::loopback(vec![ep.clone()], vec![]))?;
    let client = open(BusArgs::loopback(vec![], vec![ep]))?;
    let run = RunId::new("bench-segmenter")?;
    let config = ServeConfig {
        run: run.clone(),
        id: ComponentId::new("segmenter")?,
        max_batch,
        max_wait: Duration::from_millis(5),
        stats_interval_s: 1e9,
        max_requests: Some((clients * requests_each) as u64),
    };
    let (_trigger, shutdown) = Shutdown::new();
    let key = segdoom_common::keys::segment(&run)?;
    let rgb: Vec<u8> = (0..(HEIGHT * WIDTH * 3) as usize).map(|i| (i * 31 % 251) as u8).collect();
    let frame = segdoom_codec::encode_image(segdoom_codec::ImageCodec::Lz4, &rgb, HEIGHT, WIDTH, 3)?;
    // The model is not Sync: the service runs here, the clients in threads.
    let report = std::thread::scope(|s| -> anyhow::Result<ServeReport> {
        let mut workers = Vec::new();
        for c in 0..clients {
            let (client, frame, key) = (&client, frame.clone(), key.clone());
            workers.push(s.spawn(move || -> anyhow::Result<()> {
                // The service declares its queryable first.
                std::thread::sleep(Duration::from_millis(500));
                for r in 0..requests_each {
                    let req =
                        SegmentRequest { actor_id: format!("c{c}"), request_id: r as u64, rgb: vec![frame.clone()] };
                    let replies = client
                        .get(&key)
                        .payload(req.encode_to_vec())
                        .timeout(Duration::from_secs(120))
                        .wait()
                        .map_err(|e| anyhow::anyhow!("{e}"))?;
                    let reply = replies.recv().map_err(|e| anyhow::anyhow!("no reply: {e}"))?;
                    let sample = reply.result().map_err(|e| anyhow::anyhow!("error reply: {e:?}"))?;
                    let r = SegmentReply::decode(&*sample.payload().to_bytes())?;
                    if !r.error.is_empty() || r.masks.len() != 1 {
                        bail!("bad reply: {}", r.error);
                    }
                }
                Ok(())
            }));
        }
        let served = serve(&server, model, &config, &shutdown)?;
        for w in workers {
            w.join().map_err(|_| anyhow::anyhow!("a client panicked"))??;
        }
        Ok(served)
    })?;
    let _ = client.close().wait();
    let _ = server.close().wait();
    Ok(report)
}

/// An actor's steps/s with masks from `source` (the service runs in a thread
/// on the same bus when it is the model).
fn actor_row(args: &SegmenterBenchArgs, model: &Segmenter, source: SsSource) -> anyhow::Result<ActorRow> {
    let ep = segdoom_common::bus::free_loopback_endpoint()?;
    let server = open(BusArgs::loopback(vec![ep.clone()], vec![]))?;
    let actor_session = open(BusArgs::loopback(vec![], vec![ep]))?;
    let maps = crate::thesis_map1();
    let game = args.game.config(maps.is_file().then_some(maps));
    let run = "bench-seg-actor";
    let config = ActorConfig {
        run: run.into(),
        id: Some("act".into()),
        envs: args.envs,
        policy: PolicyKind::Random,
        env: EnvConfig::Doom(DoomEnvConfig {
            game,
            ss_source: source,
            segment_timeout_s: 60.0,
            ..DoomEnvConfig::default()
        }),
        ..ActorConfig::default()
    };
    let serve_config = ServeConfig {
        run: RunId::new(run)?,
        id: ComponentId::new("segmenter")?,
        max_batch: 32,
        max_wait: Duration::from_millis(5),
        stats_interval_s: 1e9,
        max_requests: None,
    };
    let miou: std::sync::Arc<std::sync::Mutex<Vec<f64>>> = Default::default();
    let seen = miou.clone();
    let _sub = server
        .declare_subscriber(segdoom_common::keys::episode_all(&serve_config.run)?)
        .callback(move |s| {
            if let Ok(e) = segdoom_proto::decode::<segdoom_proto::v1::EpisodeSummary>(&s.payload().to_bytes())
                && let Some(m) = e.online_miou
            {
                seen.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(f64::from(m));
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let (stop, shutdown) = Shutdown::new();
    let (_t, actor_shutdown) = Shutdown::new();
    // The model is not Sync: the service runs here, the actor in a thread.
    let report = std::thread::scope(|s| {
        let actor = s.spawn(|| {
            let r = segdoom_actor::service::run(&config, &actor_session, Some(args.steps), &actor_shutdown);
            stop.trigger();
            r
        });
        if source == SsSource::Model {
            serve(&server, model, &serve_config, &shutdown)?;
        }
        anyhow::Ok(actor.join().map_err(|_| anyhow::anyhow!("the actor panicked"))??)
    })?;
    let _ = actor_session.close().wait();
    let _ = server.close().wait();
    let m = miou.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
    Ok(ActorRow {
        ss_source: format!("{source:?}"),
        steps_per_second: report.steps_per_second(),
        steps_per_second_per_env: report.steps_per_second() / f64::from(args.envs.max(1)),
        online_miou: (!m.is_empty()).then(|| m.iter().sum::<f64>() / m.len() as f64),
    })
}

/// Runs `segdoom bench segmenter`.
pub fn segmenter(args: SegmenterBenchArgs) -> anyhow::Result<()> {
    let device = args.device.apply()?;
    let mut model = match &args.model {
        Some(p) => Segmenter::load(p, Some(ModelSpec::new(args.backbone)), device)?,
        None => Segmenter::new(ModelSpec::new(args.backbone), device),
    };
    if args.bf16 {
        model.use_bf16();
    }
    let backbone = model.spec().backbone;
    let mut forward: Vec<ForwardRow> = Vec::new();
    for &b in &args.batches {
        let rate = forward_rate(&model, b.max(1), args.seconds);
        let base = forward.iter().find(|r| r.batch == 1).or(forward.first()).map_or(rate, |r| r.frames_per_second);
        tracing::info!(batch = b, frames_per_second = format!("{rate:.1}"), "forward pass");
        forward.push(ForwardRow {
            batch: b,
            frames_per_second: rate,
            ms_per_batch: 1e3 * b as f64 / rate,
            vs_batch_1: rate / base,
        });
    }
    let mut service: Vec<ServiceRow> = Vec::new();
    let max_batch = args.batches.iter().copied().max().unwrap_or(32).max(1);
    for &c in &args.batches {
        // Enough requests for a few seconds of work at the measured rate.
        let rate = forward.iter().find(|r| r.batch == c).map_or(10.0, |r| r.frames_per_second);
        let each = ((rate * args.seconds) as usize / c.max(1)).clamp(3, 400);
        let r = service_row(&model, c.max(1), max_batch, each).context("the service measurement")?;
        let fps = r.frames as f64 / r.busy_seconds.max(1e-9);
        let base = service.first().map_or(fps, |s| s.frames_per_second);
        tracing::info!(clients = c, frames_per_second = format!("{fps:.1}"), mean_batch = r.mean_batch, "service");
        service.push(ServiceRow {
            clients: c,
            frames_per_second: fps,
            mean_batch: r.mean_batch,
            latency_p50_ms: r.latency_ms.p50,
            latency_p99_ms: r.latency_ms.p99,
            vs_one_client: fps / base,
        });
    }
    let mut actor = Vec::new();
    if args.steps > 0 {
        for source in [SsSource::GroundTruth, SsSource::Model] {
            let row = actor_row(&args, &model, source)?;
            tracing::info!(source = ?source, steps_per_second = format!("{:.1}", row.steps_per_second), "actor");
            actor.push(row);
        }
    }
    let report = Report {
        device: format!("{device:?}"),
        precision: if args.bf16 { "bf16" } else { "f32" },
        backbone,
        frame: [WIDTH, HEIGHT],
        forward,
        service,
        actor,
        // Thesis: real-time segmentation cut agents to ~4 steps/s per env.
        thesis_steps_per_second_per_env: 4.0,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "DeepLabV3 {backbone:?} on {} in {}, {WIDTH}x{HEIGHT} frames (rows 0-119 segmented)",
        report.device, report.precision
    );
    println!("\nforward pass        frames/s   ms/batch   vs batch 1");
    for r in &report.forward {
        println!(
            "batch {:>3}        {:>10.1} {:>10.1} {:>11.2}x",
            r.batch, r.frames_per_second, r.ms_per_batch, r.vs_batch_1
        );
    }
    println!("\nservice (1-frame requests)  frames/s  mean batch  p50 ms  p99 ms  vs 1 client");
    for r in &report.service {
        println!(
            "{:>3} clients          {:>12.1} {:>11.1} {:>7.0} {:>7.0} {:>11.2}x",
            r.clients, r.frames_per_second, r.mean_batch, r.latency_p50_ms, r.latency_p99_ms, r.vs_one_client
        );
    }
    if !report.actor.is_empty() {
        println!("\nactor, {} envs, random policy   steps/s   per env   online mIoU", args.envs);
        for r in &report.actor {
            let m = r.online_miou.map_or("-".to_string(), |m| format!("{m:.3}"));
            println!(
                "ss_source = {:<14} {:>12.1} {:>9.1} {:>13}",
                r.ss_source, r.steps_per_second, r.steps_per_second_per_env, m
            );
        }
        println!(
            "thesis anchor: ~{:.0} steps/s per env with its real-time model",
            report.thesis_steps_per_second_per_env
        );
    }
    Ok(())
}
