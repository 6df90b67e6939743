//! The segmentation service: the queryable `segdoom/<run>/segment` answers
//! a `SegmentRequest` (RGB frames of an actor) with a `SegmentReply` (one
//! predicted mask per frame, segv1), batching the requests of every actor
//! dynamically: a batch closes at `max_batch` frames, at
//! [`MAX_BATCH_BYTES`] of decoded RGB, or `max_wait` after its first
//! request arrived, whichever comes first, and runs as one forward pass on
//! the model's device.
//!
//! Every request gets a reply, masks or `error` set, never a crash and never
//! silence. Memory is bounded and a flood never stalls the bus:
//!
//! - zenoh's callback only queues the query, undecoded, in a queue bounded
//!   in bytes ([`Limits::queue_bytes`], the encoded payloads plus
//!   [`QUERY_OVERHEAD`] each); it never blocks and never decodes. A request
//!   that does not fit is counted (`rejected_queue_full`), its payload
//!   freed, and answered with [`QUEUE_FULL`] by a thread of its own (a reply
//!   can wait on a slow requester; zenoh's threads must not).
//! - The worker checks what it takes off the queue on the payload as it lies
//!   ([`scan_request`]: no frame's data larger than its claimed size allows,
//!   at most [`MAX_DECODED_BYTES`] of RGB in all), so junk costs no copy,
//!   then decodes it (the payload is freed as soon as it is decoded). A
//!   malformed request is answered with what is wrong
//!   (`rejected_malformed`).
//! - A request that has waited longer than [`Limits::request_timeout`] when
//!   its batch forms is answered with [`DEADLINE_PASSED`] instead of being
//!   computed (`rejected_expired`): its actor, which waits
//!   `segment_timeout_s` (5 s by default) for a reply, has given up on it or
//!   soon will, and computing it would only make the requests behind it late
//!   too.
//!
//! Peak memory is about the model's, plus the queue's bound, plus one batch
//! being computed, plus what zenoh reassembles (`segdoom segmenter serve`
//! caps a message at [`MAX_REQUEST_BYTES`]).

use std::time::{Duration, Instant};

use prost::Message;
use serde::Serialize;
use tch::{Kind, Tensor};
use zenoh::bytes::ZBytes;

use segdoom_codec::{MaskCodec, MaskShape, encode_mask};
use segdoom_common::batching;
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
/// RGB bytes one request may decode to (all its frames): 256 frames of the
/// thesis' 256x144 take 28 MB, five 2048x2048 frames 63 MB.
pub const MAX_DECODED_BYTES: usize = 64 << 20;
/// A batch takes no more requests once its frames hold this much RGB.
pub const MAX_BATCH_BYTES: usize = 64 << 20;
/// The largest encoded request worth receiving: [`MAX_DECODED_BYTES`] of
/// incompressible frames plus lz4's and protobuf's overhead. `segdoom
/// segmenter serve` sets its session's largest message to this.
pub const MAX_REQUEST_BYTES: usize = MAX_DECODED_BYTES + (1 << 20);
/// What a queued request costs beyond its payload (the query itself): a
/// flood of empty requests is bounded too.
pub const QUERY_OVERHEAD: usize = 1024;
/// The default bound of the request queue, MiB: 256 MiB holds ~2,400
/// requests of one incompressible 256x144 frame (110 KB), more than 32
/// actors of 2 envs send in the 4 s a request may wait, and four of the
/// largest requests there are ([`MAX_REQUEST_BYTES`]).
pub const DEFAULT_QUEUE_MIB: u32 = 256;
/// The default request deadline: below the 5 s an actor waits for a reply
/// by default (`segment_timeout_s`), so it hears why instead of timing out.
pub const DEFAULT_REQUEST_TIMEOUT: Duration = Duration::from_secs(4);
/// The error of a request refused for want of queue room.
pub const QUEUE_FULL: &str = "segmenter overloaded: queue full";
/// The error of a request that waited past its deadline.
pub const DEADLINE_PASSED: &str = "segmenter overloaded: deadline passed";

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

/// What the service holds at most, and how long a request may wait.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Bytes of requests waiting to be decoded (payloads plus
    /// [`QUERY_OVERHEAD`] each); what does not fit is refused.
    pub queue_bytes: usize,
    /// A request older than this when its batch forms gets
    /// [`DEADLINE_PASSED`].
    pub request_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self { queue_bytes: (DEFAULT_QUEUE_MIB as usize) << 20, request_timeout: DEFAULT_REQUEST_TIMEOUT }
    }
}

/// Decoded frames: `(height, width, rgb bytes)` each.
pub type Frames = Vec<(u32, u32, Vec<u8>)>;

/// A decoded request waiting for its batch.
struct Request {
    actor_id: String,
    request_id: u64,
    frames: Frames,
}

type Pending = batching::Pending<Request>;

/// What the service did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ServeReport {
    /// Requests answered with masks.
    pub requests: u64,
    /// Frames segmented.
    pub frames: u64,
    /// Requests answered with an error (every reason below).
    pub errors: u64,
    /// Requests that could not be decoded or checked.
    pub malformed: u64,
    /// Requests refused at arrival for want of queue room.
    pub rejected_queue_full: u64,
    /// Requests that waited past their deadline.
    pub expired: u64,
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
    decode_request_from(bytes)
}

/// [`decode_request`] from any buffer (a payload in pieces: each frame's
/// data is copied once, into the request).
fn decode_request_from(buf: impl prost::bytes::Buf) -> std::result::Result<(SegmentRequest, Frames), (u64, String)> {
    let req = SegmentRequest::decode(buf).map_err(|e| (0, format!("not a SegmentRequest: {e}")))?;
    let id = req.request_id;
    if req.rgb.is_empty() {
        return Err((id, "the request holds no frames".into()));
    }
    if req.rgb.len() > MAX_FRAMES {
        return Err((id, format!("{} frames in one request: send at most {MAX_FRAMES}", req.rgb.len())));
    }
    let side = MIN_SIDE..=MAX_SIDE;
    let mut decoded = 0usize;
    for (i, f) in req.rgb.iter().enumerate() {
        if f.channels != 3 || !side.contains(&f.height) || !side.contains(&f.width) {
            return Err((
                id,
                format!(
                    "frame {i} is {}x{}x{}: send RGB frames (3 channels) of {MIN_SIDE} to {MAX_SIDE} a side",
                    f.width, f.height, f.channels
                ),
            ));
        }
        decoded += (f.height * f.width * 3) as usize;
    }
    // Checked before anything is allocated.
    if decoded > MAX_DECODED_BYTES {
        return Err((
            id,
            format!("the frames hold {decoded} bytes of RGB: send at most {} MiB per request", MAX_DECODED_BYTES >> 20),
        ));
    }
    let mut frames = Vec::with_capacity(req.rgb.len());
    for (i, f) in req.rgb.iter().enumerate() {
        let n = (f.height * f.width * 3) as usize;
        let mut out = vec![0u8; n];
        segdoom_codec::decode_frame(f, &mut out).map_err(|e| (id, format!("frame {i}: {e}")))?;
        frames.push((f.height, f.width, out));
    }
    Ok((req, frames))
}

/// An error answer to request `request_id`, encoded.
fn error_reply(request_id: u64, error: &str) -> Vec<u8> {
    SegmentReply { request_id, error: error.into(), ..Default::default() }.encode_to_vec()
}

/// The request id of an encoded request, or 0 where it has none (field 2,
/// read without decoding the frames): what a refused request is answered
/// under.
fn peek_request_id(bytes: &[u8]) -> u64 {
    use prost::encoding::{WireType, decode_key, decode_varint, skip_field};
    let mut buf = bytes;
    while !buf.is_empty() {
        let Ok((tag, wire)) = decode_key(&mut buf) else { return 0 };
        if tag == 2 && wire == WireType::Varint {
            return decode_varint(&mut buf).unwrap_or(0);
        }
        if skip_field(wire, tag, &mut buf, prost::encoding::DecodeContext::default()).is_err() {
            return 0;
        }
    }
    0
}

/// [`peek_request_id`] of a payload's first bytes (the id comes before the
/// frames), without copying the payload whole.
fn peek_payload_id(payload: &ZBytes) -> u64 {
    use std::io::Read;
    let mut head = Vec::with_capacity(128);
    let _ = payload.reader().take(128).read_to_end(&mut head);
    peek_request_id(&head)
}

/// Checks a request's layout on the payload as it lies, without copying it:
/// at most [`MAX_FRAMES`] frames, each frame's data no larger than its
/// claimed size allows (lz4's worst case), and at most
/// [`MAX_DECODED_BYTES`] of RGB claimed in all. What passes is worth a copy
/// and a decode ([`decode_request`] checks the rest); what fails is answered
/// at the cost of reading its field headers.
pub fn scan_request(payload: &zenoh::bytes::ZBytes) -> std::result::Result<(), (u64, String)> {
    let mut r = Scan { reader: payload.reader(), pos: 0, end: payload.len() as u64 };
    let (mut id, mut frames, mut claimed) = (0u64, 0usize, 0u64);
    let not = |why: String| format!("not a SegmentRequest: {why}");
    while r.pos < r.end {
        let (field, wire) = r.key().map_err(|e| (id, not(e)))?;
        match (field, wire) {
            (2, 0) => id = r.varint().map_err(|e| (id, not(e)))?,
            (3, 2) => {
                let len = r.len().map_err(|e| (id, not(e)))?;
                let (shape, data) = r.frame(len).map_err(|e| (id, not(e)))?;
                frames += 1;
                if frames > MAX_FRAMES {
                    return Err((
                        id,
                        format!("more than {MAX_FRAMES} frames in one request: send at most {MAX_FRAMES}"),
                    ));
                }
                // Saturating: the shape is raw varints from the wire.
                let raw = shape.iter().fold(1u64, |a, &d| a.saturating_mul(d));
                if data > raw.saturating_add(raw / 255).saturating_add(64) {
                    return Err((
                        id,
                        format!(
                            "frame {} claims {}x{}x{} ({raw} bytes) but carries {data} bytes of data",
                            frames - 1,
                            shape[1],
                            shape[0],
                            shape[2]
                        ),
                    ));
                }
                claimed = claimed.saturating_add(raw);
            }
            _ => r.skip(wire).map_err(|e| (id, not(e)))?,
        }
    }
    if claimed > MAX_DECODED_BYTES as u64 {
        return Err((
            id,
            format!("the frames hold {claimed} bytes of RGB: send at most {} MiB per request", MAX_DECODED_BYTES >> 20),
        ));
    }
    Ok(())
}

/// A payload's pieces as one buffer.
struct Pieces<'a> {
    parts: Vec<&'a [u8]>,
    /// The piece being read, and how far.
    at: (usize, usize),
    left: usize,
}

impl<'a> Pieces<'a> {
    fn of(payload: &'a zenoh::bytes::ZBytes) -> Self {
        let parts: Vec<&[u8]> = payload.slices().filter(|p| !p.is_empty()).collect();
        let left = parts.iter().map(|p| p.len()).sum();
        Self { parts, at: (0, 0), left }
    }
}

impl prost::bytes::Buf for Pieces<'_> {
    fn remaining(&self) -> usize {
        self.left
    }

    fn chunk(&self) -> &[u8] {
        self.parts.get(self.at.0).map_or(&[], |p| &p[self.at.1..])
    }

    fn advance(&mut self, mut n: usize) {
        n = n.min(self.left);
        self.left -= n;
        while n > 0 {
            let Some(part) = self.parts.get(self.at.0) else { return };
            let here = part.len() - self.at.1;
            if n < here {
                self.at.1 += n;
                return;
            }
            n -= here;
            self.at = (self.at.0 + 1, 0);
        }
        if self.parts.get(self.at.0).is_some_and(|p| self.at.1 == p.len()) {
            self.at = (self.at.0 + 1, 0);
        }
    }
}

/// A protobuf reader over a payload in pieces, skipping by seeking.
struct Scan<R> {
    reader: R,
    pos: u64,
    end: u64,
}

impl<R: std::io::Read + std::io::Seek> Scan<R> {
    fn byte(&mut self) -> std::result::Result<u8, String> {
        let mut b = [0u8];
        self.reader.read_exact(&mut b).map_err(|_| "it ends inside a field".to_string())?;
        self.pos += 1;
        Ok(b[0])
    }

    fn varint(&mut self) -> std::result::Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = self.byte()?;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err("a varint longer than 10 bytes".into())
    }

    fn key(&mut self) -> std::result::Result<(u64, u64), String> {
        let k = self.varint()?;
        Ok((k >> 3, k & 7))
    }

    fn len(&mut self) -> std::result::Result<u64, String> {
        let n = self.varint()?;
        if n > self.end - self.pos {
            return Err(format!("a field of {n} bytes in {} left", self.end - self.pos));
        }
        Ok(n)
    }

    fn advance(&mut self, n: u64) -> std::result::Result<(), String> {
        if n > self.end - self.pos {
            return Err("it ends inside a field".into());
        }
        let to = self.pos + n;
        self.reader.seek(std::io::SeekFrom::Start(to)).map_err(|e| e.to_string())?;
        self.pos = to;
        Ok(())
    }

    fn skip(&mut self, wire: u64) -> std::result::Result<(), String> {
        match wire {
            0 => self.varint().map(drop),
            1 => self.advance(8),
            2 => {
                let n = self.len()?;
                self.advance(n)
            }
            5 => self.advance(4),
            w => Err(format!("wire type {w}")),
        }
    }

    /// An `EncodedFrame` of `len` bytes: `[height, width, channels]` and the
    /// length of its data.
    fn frame(&mut self, len: u64) -> std::result::Result<([u64; 3], u64), String> {
        let end = self.pos + len;
        let (mut shape, mut data) = ([0u64; 3], 0u64);
        while self.pos < end {
            let (field, wire) = self.key()?;
            match (field, wire) {
                (2..=4, 0) => shape[field as usize - 2] = self.varint()?,
                (6, 2) => {
                    data = self.len()?;
                    self.advance(data)?;
                }
                _ => self.skip(wire)?,
            }
        }
        if self.pos != end {
            return Err("a frame's fields overrun it".into());
        }
        Ok((shape, data))
    }
}

fn bus(e: impl std::fmt::Display) -> Error {
    Error::Bus(e.to_string())
}

/// Serves `model` on `segdoom/<run>/segment` until `shutdown` (or
/// `max_requests`), with the default [`Limits`].
pub fn serve(
    session: &zenoh::Session,
    model: &Segmenter,
    config: &ServeConfig,
    shutdown: &Shutdown,
) -> Result<ServeReport> {
    serve_with(session, model, config, &Limits::default(), shutdown)
}

/// Serves `model` on `segdoom/<run>/segment` until `shutdown` (or
/// `max_requests`), holding at most what `limits` allow.
pub fn serve_with(
    session: &zenoh::Session,
    model: &Segmenter,
    config: &ServeConfig,
    limits: &Limits,
    shutdown: &Shutdown,
) -> Result<ServeReport> {
    let key = keys::segment(&config.run).map_err(bus)?;
    // A second service with this id is refused before it serves; it goes
    // live once its queryable answers.
    let claim = Presence::claim(session, &config.run, ComponentKind::Segmenter, &config.id).map_err(bus)?;
    let batch_limits = batching::Limits {
        max_items: config.max_batch,
        max_bytes: MAX_BATCH_BYTES,
        max_wait: config.max_wait,
        queue_bytes: limits.queue_bytes,
        overhead: QUERY_OVERHEAD,
        request_timeout: limits.request_timeout,
    };
    let refusals = batching::Refusals {
        queue_full: Some(QUEUE_FULL.to_string()),
        deadline_passed: DEADLINE_PASSED.to_string(),
        stopping: "the service is stopping".to_string(),
    };
    let protocol = batching::Protocol { peek_id: peek_payload_id, error_reply };
    let server =
        batching::Server::declare(session, key.clone(), "segment", batch_limits, refusals, protocol).map_err(bus)?;
    let stats_pub = claim.go_live().map_err(bus)?;
    tracing::info!(key = %key, backbone = ?model.spec().backbone, device = ?model.device(), max_batch = config.max_batch,
        max_wait_ms = config.max_wait.as_secs_f64() * 1e3, queue_mib = limits.queue_bytes >> 20,
        request_timeout_s = limits.request_timeout.as_secs_f64(), "segmentation service ready");
    let mut worker = Segmenting {
        model,
        config,
        stats_pub,
        started: Instant::now(),
        report: ServeReport::default(),
        latencies: Vec::new(),
        window: Vec::new(),
        last_stats: Instant::now(),
        first_request: None,
    };
    let counts = server.run(&mut worker, shutdown);
    let mut report = worker.report;
    // An error (the model failed) came after its batch heard why and the
    // requests still queued heard that the service stops.
    let counts = counts?;
    sync(&mut report, &counts);
    report.seconds = worker.started.elapsed().as_secs_f64();
    report.mean_batch = report.frames as f64 / (report.batches.max(1)) as f64;
    report.latency_ms = LatencyMs::of(&worker.latencies);
    Ok(report)
}

/// The refusal counts of `counts` into `report`.
fn sync(report: &mut ServeReport, counts: &batching::Counts) {
    report.malformed = counts.malformed;
    report.expired = counts.expired;
    report.rejected_queue_full = counts.refused;
    report.errors = report.malformed + report.expired + report.rejected_queue_full;
}

/// The service's side of the batching loop: the model and what it did.
struct Segmenting<'a> {
    model: &'a Segmenter,
    config: &'a ServeConfig,
    stats_pub: Presence,
    started: Instant,
    report: ServeReport,
    /// Every request's latency, ms, and those since the last stats.
    latencies: Vec<f64>,
    window: Vec<f64>,
    last_stats: Instant,
    first_request: Option<Instant>,
}

impl batching::Worker for Segmenting<'_> {
    type Request = Request;
    type Error = Error;

    /// Checks the payload as it lies, then decodes it; it is freed on return.
    fn admit(&mut self, payload: ZBytes) -> std::result::Result<Request, (u64, String)> {
        let size = payload.len();
        let decoded = match scan_request(&payload) {
            Err(e) => Err(e),
            // Read in place, pieces and all (a large message arrives in many).
            Ok(()) => decode_request_from(Pieces::of(&payload)),
        };
        drop(payload);
        match decoded {
            Ok((req, frames)) => Ok(Request { actor_id: req.actor_id, request_id: req.request_id, frames }),
            Err((request_id, error)) => {
                tracing::warn!(request_id, "bad segment request: {error}");
                if size >= segdoom_common::alloc::TRIM_AFTER_REFUSED {
                    segdoom_common::alloc::trim();
                }
                Err((request_id, error))
            }
        }
    }

    fn size(&self, request: &Request) -> (usize, usize) {
        (request.frames.len(), request.frames.iter().map(|f| f.2.len()).sum())
    }

    fn request_id(&self, request: &Request) -> u64 {
        request.request_id
    }

    fn idle(&mut self, counts: &batching::Counts) {
        if self.last_stats.elapsed().as_secs_f64() >= self.config.stats_interval_s {
            sync(&mut self.report, counts);
            let queue = (counts.queued, counts.queued_bytes);
            publish_stats(&self.stats_pub, self.config, &self.report, &self.window, queue, self.started);
            self.window.clear();
            self.last_stats = Instant::now();
        }
    }

    fn done(&self) -> bool {
        self.config.max_requests.is_some_and(|m| self.report.requests >= m)
    }

    fn answer(&mut self, batch: Vec<Pending>) -> Result<()> {
        let first_arrival = *self.first_request.get_or_insert(batch[0].received);
        if batch.iter().any(|p| p.request.actor_id != batch[0].request.actor_id) {
            self.report.multi_actor_batches += 1;
        }
        let (latencies, window) = (&mut self.latencies, &mut self.window);
        let max_batch = self.config.max_batch.max(1);
        let passes = answer(self.model, batch, max_batch, &mut self.report, &mut |ms| {
            latencies.push(ms);
            window.push(ms);
        })?;
        self.report.busy_seconds = first_arrival.elapsed().as_secs_f64();
        self.report.batches += passes.len() as u64;
        for n in passes {
            self.report.largest_batch = self.report.largest_batch.max(n);
        }
        Ok(())
    }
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
        for (f, (h, w, _)) in p.request.frames.iter().enumerate() {
            by_size.entry((*h, *w)).or_default().push((r, f));
        }
    }
    let (masks, passes) = match segment(model, &batch, by_size, max_batch) {
        Ok(done) => done,
        Err(e) => {
            for p in &batch {
                batching::reply(
                    &p.query,
                    error_reply(p.request.request_id, &format!("the segmentation service failed: {e}")),
                );
            }
            return Err(e);
        }
    };
    for (p, m) in batch.iter().zip(masks) {
        let masks: Vec<EncodedFrame> = m.into_iter().flatten().collect();
        report.requests += 1;
        report.frames += masks.len() as u64;
        let r = SegmentReply { request_id: p.request.request_id, masks, error: String::new(), model_version: 0 };
        batching::reply(&p.query, r.encode_to_vec());
        on_latency(p.received.elapsed().as_secs_f64() * 1e3);
    }
    Ok(passes)
}

/// Masks of one formed batch, per request and frame, and the pass sizes.
type Segmented = (Vec<Vec<Option<EncodedFrame>>>, Vec<usize>);

fn segment(
    model: &Segmenter,
    batch: &[Pending],
    by_size: std::collections::BTreeMap<(u32, u32), Vec<(usize, usize)>>,
    max_batch: usize,
) -> Result<Segmented> {
    let mut masks: Vec<Vec<Option<EncodedFrame>>> = batch.iter().map(|p| vec![None; p.request.frames.len()]).collect();
    let mut passes = Vec::new();
    for ((h, w), slots) in by_size {
        for chunk in slots.chunks(max_batch) {
            let mut bytes = Vec::with_capacity(chunk.len() * (h * w * 3) as usize);
            for &(r, f) in chunk {
                bytes.extend_from_slice(&batch[r].request.frames[f].2);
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
    Ok((masks, passes))
}

fn publish_stats(
    publisher: &Presence,
    config: &ServeConfig,
    r: &ServeReport,
    window_ms: &[f64],
    (queue_depth, queue_bytes): (u64, usize),
    started: Instant,
) {
    let l = LatencyMs::of(window_ms);
    let secs = started.elapsed().as_secs_f64().max(1e-9);
    let values = [
        ("requests", r.requests as f64),
        ("frames", r.frames as f64),
        ("errors", r.errors as f64),
        ("rejected_malformed", r.malformed as f64),
        ("rejected_queue_full", r.rejected_queue_full as f64),
        ("rejected_expired", r.expired as f64),
        ("batches", r.batches as f64),
        ("mean_batch", r.frames as f64 / r.batches.max(1) as f64),
        ("largest_batch", r.largest_batch as f64),
        ("queue_depth", queue_depth as f64),
        ("queue_bytes", queue_bytes as f64),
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
        rejected_queue_full = r.rejected_queue_full,
        expired = r.expired,
        mean_batch = format!("{:.1}", r.frames as f64 / r.batches.max(1) as f64),
        queue_depth,
        queue_mb = format!("{:.1}", queue_bytes as f64 / 1e6),
        p50_ms = format!("{:.1}", l.p50),
        p99_ms = format!("{:.1}", l.p99),
        "segmenter"
    );
}

#[cfg(test)]
mod tests;
