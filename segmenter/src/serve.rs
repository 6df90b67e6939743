//! The segmentation service: the queryable `segdoom/<run>/segment` answers
//! a `SegmentRequest` (RGB frames of an actor) with a `SegmentReply` (one
//! predicted mask per frame, segv1), batching the requests of every actor
//! dynamically: a batch closes at `max_batch` frames or `max_wait` after its
//! first request arrived, whichever comes first, and runs as one forward
//! pass on the model's device.
//!
//! A request that cannot be decoded gets a reply with `error` set, never a
//! crash. The queue is unbounded: an overloaded service answers late, it
//! never drops a request; actors time out on their side and say so.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{RecvTimeoutError, channel};
use std::time::{Duration, Instant};

use prost::Message;
use serde::Serialize;
use tch::{Kind, Tensor};
use zenoh::Wait;

use segdoom_codec::{MaskCodec, MaskShape, encode_mask};
use segdoom_common::keys::{self, ComponentId, ComponentKind, RunId};
use segdoom_common::presence::Presence;
use segdoom_common::shutdown::Shutdown;
use segdoom_proto::v1::{ComponentStats, EncodedFrame, Percentiles, SegmentReply, SegmentRequest};

use crate::model::Segmenter;
use crate::{Error, Result};

/// The largest frame side a request may carry.
pub const MAX_SIDE: u32 = 2048;
/// The smallest (a model needs a few rows above the status bar).
pub const MIN_SIDE: u32 = 16;
/// Frames one request may carry.
pub const MAX_FRAMES: usize = 256;

/// How the service batches and reports.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// The run whose actors it serves.
    pub run: RunId,
    /// Its id in stats.
    pub id: ComponentId,
    /// Frames per forward pass at most.
    pub max_batch: usize,
    /// How long a batch waits for more requests after its first.
    pub max_wait: Duration,
    /// Seconds between stats (published and logged).
    pub stats_interval_s: f64,
    /// Stop after this many requests (benchmarks and tests).
    pub max_requests: Option<u64>,
}

/// Decoded frames: `(height, width, rgb bytes)` each.
pub type Frames = Vec<(u32, u32, Vec<u8>)>;

/// A request waiting for its batch.
struct Pending {
    query: zenoh::query::Query,
    actor_id: String,
    request_id: u64,
    frames: Frames,
    received: Instant,
}

/// What the service did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ServeReport {
    /// Requests answered with masks.
    pub requests: u64,
    /// Frames segmented.
    pub frames: u64,
    /// Requests answered with an error.
    pub errors: u64,
    /// Forward passes.
    pub batches: u64,
    /// Frames per forward pass, mean.
    pub mean_batch: f64,
    /// Largest forward pass.
    pub largest_batch: usize,
    /// Batches that held requests of more than one actor.
    pub multi_actor_batches: u64,
    /// Request latency from arrival to reply, ms.
    pub latency_ms: LatencyMs,
    /// Seconds served.
    pub seconds: f64,
    /// Seconds from the first request's arrival to the last reply.
    pub busy_seconds: f64,
}

/// Latency percentiles in ms.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LatencyMs {
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

impl LatencyMs {
    /// Percentiles of `values` (nearest rank).
    pub fn of(values: &[f64]) -> Self {
        if values.is_empty() {
            return Self::default();
        }
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
        Self { p50: at(0.5), p90: at(0.9), p99: at(0.99), max: v[v.len() - 1] }
    }
}

/// Decodes and checks a request: at least one frame, each an RGB image of a
/// sane size in a codec we read.
pub fn decode_request(bytes: &[u8]) -> std::result::Result<(SegmentRequest, Frames), (u64, String)> {
    let req = segdoom_proto::decode::<SegmentRequest>(bytes).map_err(|e| (0, format!("not a SegmentRequest: {e}")))?;
    let id = req.request_id;
    if req.rgb.is_empty() {
        return Err((id, "the request holds no frames".into()));
    }
    if req.rgb.len() > MAX_FRAMES {
        return Err((id, format!("{} frames in one request: send at most {MAX_FRAMES}", req.rgb.len())));
    }
    let mut frames = Vec::with_capacity(req.rgb.len());
    for (i, f) in req.rgb.iter().enumerate() {
        let side = MIN_SIDE..=MAX_SIDE;
        if f.channels != 3 || !side.contains(&f.height) || !side.contains(&f.width) {
            return Err((
                id,
                format!(
                    "frame {i} is {}x{}x{}: send RGB frames (3 channels) of {MIN_SIDE} to {MAX_SIDE} a side",
                    f.width, f.height, f.channels
                ),
            ));
        }
        let n = (f.height * f.width * 3) as usize;
        let mut out = vec![0u8; n];
        segdoom_codec::decode_frame(f, &mut out).map_err(|e| (id, format!("frame {i}: {e}")))?;
        frames.push((f.height, f.width, out));
    }
    Ok((req, frames))
}

fn reply(query: &zenoh::query::Query, message: &SegmentReply) {
    if let Err(e) = query.reply(query.key_expr().clone(), message.encode_to_vec()).wait() {
        tracing::warn!("cannot reply to a segment request: {e}");
    }
}

fn bus(e: impl std::fmt::Display) -> Error {
    Error::Bus(e.to_string())
}

/// Serves `model` on `segdoom/<run>/segment` until `shutdown` (or
/// `max_requests`).
pub fn serve(
    session: &zenoh::Session,
    model: &Segmenter,
    config: &ServeConfig,
    shutdown: &Shutdown,
) -> Result<ServeReport> {
    let (tx, rx) = channel::<Pending>();
    let depth = Arc::new(AtomicUsize::new(0));
    let errors = Arc::new(AtomicUsize::new(0));
    let key = keys::segment(&config.run).map_err(bus)?;
    // A second service with this id is refused before it serves; it goes
    // live once its queryable answers.
    let claim = Presence::claim(session, &config.run, ComponentKind::Segmenter, &config.id).map_err(bus)?;
    let (queue, failed) = (depth.clone(), errors.clone());
    let queryable = session
        .declare_queryable(key.clone())
        .callback(move |query| {
            let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            match decode_request(&bytes) {
                Ok((req, frames)) => {
                    queue.fetch_add(frames.len(), Ordering::SeqCst);
                    let (actor_id, request_id) = (req.actor_id, req.request_id);
                    let pending = Pending { query, actor_id, request_id, frames, received: Instant::now() };
                    if let Err(lost) = tx.send(pending) {
                        let p = lost.0;
                        reply(
                            &p.query,
                            &SegmentReply {
                                request_id: p.request_id,
                                error: "the service is stopping".into(),
                                ..Default::default()
                            },
                        );
                    }
                }
                Err((request_id, error)) => {
                    failed.fetch_add(1, Ordering::SeqCst);
                    tracing::warn!(request_id, "bad segment request: {error}");
                    reply(&query, &SegmentReply { request_id, error, ..Default::default() });
                }
            }
        })
        .wait()
        .map_err(bus)?;
    let stats_pub = claim.go_live().map_err(bus)?;
    tracing::info!(key = %key, backbone = ?model.spec().backbone, device = ?model.device(), max_batch = config.max_batch,
        max_wait_ms = config.max_wait.as_secs_f64() * 1e3, "segmentation service ready");
    let started = Instant::now();
    let mut report = ServeReport::default();
    let mut latencies: Vec<f64> = Vec::new();
    let mut window: Vec<f64> = Vec::new();
    let mut last_stats = Instant::now();
    let mut first_request: Option<Instant> = None;
    let max_batch = config.max_batch.max(1);
    while !shutdown.is_triggered() && config.max_requests.is_none_or(|m| report.requests < m) {
        if last_stats.elapsed().as_secs_f64() >= config.stats_interval_s {
            report.errors = errors.load(Ordering::SeqCst) as u64;
            publish_stats(&stats_pub, config, &report, &window, depth.load(Ordering::SeqCst), started);
            window.clear();
            last_stats = Instant::now();
        }
        let first = match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(p) => p,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        let deadline = first.received + config.max_wait;
        let first_arrival = *first_request.get_or_insert(first.received);
        let mut frames = first.frames.len();
        let mut batch = vec![first];
        while frames < max_batch {
            // Past the deadline, whatever already waits still joins: a
            // backed-up queue must form full batches, not single frames.
            let now = Instant::now();
            let next = if now >= deadline { rx.try_recv().ok() } else { rx.recv_timeout(deadline - now).ok() };
            let Some(p) = next else { break };
            frames += p.frames.len();
            batch.push(p);
        }
        depth.fetch_sub(frames, Ordering::SeqCst);
        if batch.iter().any(|p| p.actor_id != batch[0].actor_id) {
            report.multi_actor_batches += 1;
        }
        let passes = answer(model, batch, max_batch, &mut report, &mut |ms| {
            latencies.push(ms);
            window.push(ms);
        })?;
        report.busy_seconds = first_arrival.elapsed().as_secs_f64();
        report.batches += passes.len() as u64;
        for n in passes {
            report.largest_batch = report.largest_batch.max(n);
        }
    }
    // No new requests, then an answer for every one still waiting: an actor
    // hears "stopping" instead of timing out on silence.
    drop(queryable);
    while let Ok(p) = rx.try_recv() {
        let stopping =
            SegmentReply { request_id: p.request_id, error: "the service is stopping".into(), ..Default::default() };
        reply(&p.query, &stopping);
    }
    report.errors = errors.load(Ordering::SeqCst) as u64;
    report.seconds = started.elapsed().as_secs_f64();
    report.mean_batch = report.frames as f64 / (report.batches.max(1)) as f64;
    report.latency_ms = LatencyMs::of(&latencies);
    Ok(report)
}

/// Segments every frame of `batch` (grouped by frame size, `max_batch` per
/// forward pass) and replies to each request; returns the pass sizes.
fn answer(
    model: &Segmenter,
    batch: Vec<Pending>,
    max_batch: usize,
    report: &mut ServeReport,
    on_latency: &mut dyn FnMut(f64),
) -> Result<Vec<usize>> {
    // (request, frame) per size, in arrival order.
    let mut by_size: std::collections::BTreeMap<(u32, u32), Vec<(usize, usize)>> = Default::default();
    for (r, p) in batch.iter().enumerate() {
        for (f, (h, w, _)) in p.frames.iter().enumerate() {
            by_size.entry((*h, *w)).or_default().push((r, f));
        }
    }
    let mut masks: Vec<Vec<Option<EncodedFrame>>> = batch.iter().map(|p| vec![None; p.frames.len()]).collect();
    let mut passes = Vec::new();
    for ((h, w), slots) in by_size {
        for chunk in slots.chunks(max_batch) {
            let mut bytes = Vec::with_capacity(chunk.len() * (h * w * 3) as usize);
            for &(r, f) in chunk {
                bytes.extend_from_slice(&batch[r].frames[f].2);
            }
            let rgb = Tensor::from_slice(&bytes).view([chunk.len() as i64, h as i64, w as i64, 3]).to_kind(Kind::Uint8);
            let predicted = model.predict(&rgb).contiguous();
            let flat = Vec::<u8>::try_from(predicted.flatten(0, -1))?;
            let plane = (h * w) as usize;
            for (k, &(r, f)) in chunk.iter().enumerate() {
                let m = encode_mask(
                    MaskCodec::DEFAULT,
                    &flat[k * plane..(k + 1) * plane],
                    MaskShape::new(h, w),
                    model.spec().classes,
                )
                .map_err(|e| Error::Data(e.to_string()))?;
                masks[r][f] = Some(m);
            }
            passes.push(chunk.len());
        }
    }
    for (p, m) in batch.iter().zip(masks) {
        let masks: Vec<EncodedFrame> = m.into_iter().flatten().collect();
        report.requests += 1;
        report.frames += masks.len() as u64;
        reply(&p.query, &SegmentReply { request_id: p.request_id, masks, error: String::new(), model_version: 0 });
        on_latency(p.received.elapsed().as_secs_f64() * 1e3);
    }
    Ok(passes)
}

fn publish_stats(
    publisher: &Presence,
    config: &ServeConfig,
    r: &ServeReport,
    window_ms: &[f64],
    queue_depth: usize,
    started: Instant,
) {
    let l = LatencyMs::of(window_ms);
    let secs = started.elapsed().as_secs_f64().max(1e-9);
    let values = [
        ("requests", r.requests as f64),
        ("frames", r.frames as f64),
        ("errors", r.errors as f64),
        ("batches", r.batches as f64),
        ("mean_batch", r.frames as f64 / r.batches.max(1) as f64),
        ("largest_batch", r.largest_batch as f64),
        ("queue_depth", queue_depth as f64),
        ("frames_per_second", r.frames as f64 / secs),
    ];
    let stats = ComponentStats {
        latencies_ms: [("request".to_string(), Percentiles { p50: l.p50, p90: l.p90, p99: l.p99, max: l.max })].into(),
        ..ComponentStats::now(config.id.as_str(), ComponentKind::Segmenter.as_str(), &values)
    };
    if let Err(e) = publisher.publish_stats(stats.encode_to_vec()) {
        tracing::debug!("cannot publish stats: {e}");
    }
    tracing::info!(
        requests = r.requests,
        frames = r.frames,
        errors = r.errors,
        mean_batch = format!("{:.1}", r.frames as f64 / r.batches.max(1) as f64),
        queue_depth,
        p50_ms = format!("{:.1}", l.p50),
        p99_ms = format!("{:.1}", l.p99),
        "segmenter"
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use segdoom_codec::{ImageCodec, encode_image};

    #[test]
    fn requests_are_checked() {
        assert!(decode_request(b"\xff\xff\xff").unwrap_err().1.contains("not a SegmentRequest"));
        let empty = SegmentRequest { request_id: 4, ..Default::default() }.encode_to_vec();
        assert_eq!(decode_request(&empty).unwrap_err(), (4, "the request holds no frames".into()));
        let mask = encode_image(ImageCodec::Lz4, &[0; 8], 2, 4, 1).unwrap();
        let one_channel = SegmentRequest { request_id: 5, rgb: vec![mask], ..Default::default() }.encode_to_vec();
        assert!(decode_request(&one_channel).unwrap_err().1.contains("3 channels"));
        let small = encode_image(ImageCodec::Lz4, &[7; 24], 2, 4, 3).unwrap();
        let tiny = SegmentRequest { request_id: 8, rgb: vec![small], ..Default::default() };
        assert!(decode_request(&tiny.encode_to_vec()).unwrap_err().1.contains("16 to 2048"), "too small to segment");
        let rgb = vec![7u8; 16 * 20 * 3];
        let mut lying = encode_image(ImageCodec::Lz4, &rgb, 16, 20, 3).unwrap();
        lying.height = 200;
        let bad = SegmentRequest { request_id: 6, rgb: vec![lying], ..Default::default() }.encode_to_vec();
        assert_eq!(decode_request(&bad).unwrap_err().0, 6);
        let good = encode_image(ImageCodec::Lz4, &rgb, 16, 20, 3).unwrap();
        let ok = SegmentRequest { request_id: 7, rgb: vec![good.clone()], ..Default::default() }.encode_to_vec();
        let (req, frames) = decode_request(&ok).unwrap();
        assert_eq!((req.request_id, frames.len(), frames[0].0, frames[0].1), (7, 1, 16, 20));
        assert_eq!(frames[0].2, rgb);
        let flood = SegmentRequest { request_id: 9, rgb: vec![good; MAX_FRAMES + 1], ..Default::default() };
        assert!(decode_request(&flood.encode_to_vec()).unwrap_err().1.contains("at most"));
    }

    #[test]
    fn percentiles_by_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        let l = LatencyMs::of(&v);
        assert_eq!((l.p50, l.p90, l.p99, l.max), (50.0, 90.0, 99.0, 100.0));
        assert_eq!(LatencyMs::of(&[]).max, 0.0);
    }
}
