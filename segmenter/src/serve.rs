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

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::RecvTimeoutError;
use std::time::{Duration, Instant};

use prost::Message;
use serde::Serialize;
use tch::{Kind, Tensor};
use zenoh::Wait;

use segdoom_codec::{MaskCodec, MaskShape, encode_mask};
use segdoom_common::keys::{self, ComponentId, ComponentKind, RunId};
use segdoom_common::presence::Presence;
use segdoom_common::queue::{ByteReceiver, byte_queue};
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
/// Refused requests (without their payloads) waiting for their error reply
/// at most; beyond, a refused query ends without one.
const REFUSALS_WAITING: usize = 4096;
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

/// A request as the callback queued it.
struct Queued {
    query: zenoh::query::Query,
    received: Instant,
}

/// A decoded request waiting for its batch.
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

fn reply(query: &zenoh::query::Query, message: &SegmentReply) {
    if let Err(e) = query.reply(query.key_expr().clone(), message.encode_to_vec()).wait() {
        tracing::warn!("cannot reply to a segment request: {e}");
    }
}

fn reply_error(query: &zenoh::query::Query, request_id: u64, error: &str) {
    reply(query, &SegmentReply { request_id, error: error.into(), ..Default::default() });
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
fn peek_payload_id(payload: &zenoh::bytes::ZBytes) -> u64 {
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

/// Counts shared with the callback and the stats.
#[derive(Debug, Default)]
struct Counts {
    malformed: AtomicU64,
    expired: AtomicU64,
    /// Requests queued now.
    queued: AtomicU64,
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
    let (tx, rx) = byte_queue::<Queued>(limits.queue_bytes);
    let counts = Arc::new(Counts::default());
    let key = keys::segment(&config.run).map_err(bus)?;
    // A second service with this id is refused before it serves; it goes
    // live once its queryable answers.
    let claim = Presence::claim(session, &config.run, ComponentKind::Segmenter, &config.id).map_err(bus)?;
    let queued = counts.clone();
    let (refusals, refused) = std::sync::mpsc::sync_channel::<(u64, zenoh::query::Query)>(REFUSALS_WAITING);
    // Ends once the queryable (the callback holding `refusals`) is gone.
    std::thread::Builder::new()
        .name("segment-refusals".into())
        .spawn(move || {
            for (id, query) in refused {
                reply_error(&query, id, QUEUE_FULL);
            }
        })
        .map_err(|e| Error::Data(format!("cannot start the refusal thread: {e}")))?;
    let queryable = session
        .declare_queryable(key.clone())
        .callback(move |query| {
            // Runs on zenoh's threads: queue and return, never decode, never wait.
            let bytes = query.payload().map_or(0, zenoh::bytes::ZBytes::len) + QUERY_OVERHEAD;
            queued.queued.fetch_add(1, Ordering::SeqCst);
            let refused = {
                let item = Queued { query, received: Instant::now() };
                // The queue hands a refused item back by dropping it, so
                // keep the query to answer: send a clone (a handle).
                let answer = item.query.clone();
                if tx.send(item, bytes) { None } else { Some(answer) }
            };
            if let Some(mut query) = refused {
                queued.queued.fetch_sub(1, Ordering::SeqCst);
                let id = query.payload().map_or(0, peek_payload_id);
                tracing::debug!(request_id = id, bytes, "segment request refused: the queue is full");
                // Answered off zenoh's thread (a reply waits when its
                // requester reads slowly, as a flooder does), without its
                // payload; with that queue full too, the query is dropped
                // and its requester's get ends with no reply.
                drop(query.payload_mut().map(std::mem::take));
                let _ = refusals.try_send((id, query));
            }
        })
        .wait()
        .map_err(bus)?;
    let stats_pub = claim.go_live().map_err(bus)?;
    tracing::info!(key = %key, backbone = ?model.spec().backbone, device = ?model.device(), max_batch = config.max_batch,
        max_wait_ms = config.max_wait.as_secs_f64() * 1e3, queue_mib = limits.queue_bytes >> 20,
        request_timeout_s = limits.request_timeout.as_secs_f64(), "segmentation service ready");
    let started = Instant::now();
    let mut report = ServeReport::default();
    let mut latencies: Vec<f64> = Vec::new();
    let mut window: Vec<f64> = Vec::new();
    let mut last_stats = Instant::now();
    let mut first_request: Option<Instant> = None;
    let max_batch = config.max_batch.max(1);
    let timeout = limits.request_timeout;
    let sync = |report: &mut ServeReport| {
        report.malformed = counts.malformed.load(Ordering::SeqCst);
        report.expired = counts.expired.load(Ordering::SeqCst);
        report.rejected_queue_full = rx.refused();
        report.errors = report.malformed + report.expired + report.rejected_queue_full;
    };
    let take = |wait: Duration| -> std::result::Result<Option<Pending>, RecvTimeoutError> {
        let q = rx.recv_timeout(wait)?;
        counts.queued.fetch_sub(1, Ordering::SeqCst);
        Ok(admit(q, timeout, &counts))
    };
    while !shutdown.is_triggered() && config.max_requests.is_none_or(|m| report.requests < m) {
        if last_stats.elapsed().as_secs_f64() >= config.stats_interval_s {
            sync(&mut report);
            let queue = (counts.queued.load(Ordering::SeqCst), rx.bytes());
            publish_stats(&stats_pub, config, &report, &window, queue, started);
            window.clear();
            last_stats = Instant::now();
        }
        let first = match take(Duration::from_millis(100)) {
            Ok(Some(p)) => p,
            Ok(None) | Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        let deadline = first.received + config.max_wait;
        let first_arrival = *first_request.get_or_insert(first.received);
        let mut frames = first.frames.len();
        let mut bytes = rgb_bytes(&first);
        let mut batch = vec![first];
        while frames < max_batch && bytes < MAX_BATCH_BYTES {
            // Past the deadline, whatever already waits still joins: a
            // backed-up queue must form full batches, not single frames.
            let now = Instant::now();
            let next = take(deadline.saturating_duration_since(now));
            let p = match next {
                Ok(Some(p)) => p,
                Ok(None) => continue,
                Err(_) => break,
            };
            frames += p.frames.len();
            bytes += rgb_bytes(&p);
            batch.push(p);
        }
        // The batch is formed: what waited too long is answered, not computed.
        let (batch, late): (Vec<Pending>, Vec<Pending>) =
            batch.into_iter().partition(|p| p.received.elapsed() <= timeout);
        for p in &late {
            expire(&p.query, p.request_id, p.received, &counts);
        }
        if batch.is_empty() {
            continue;
        }
        if batch.iter().any(|p| p.actor_id != batch[0].actor_id) {
            report.multi_actor_batches += 1;
        }
        let answered = answer(model, batch, max_batch, &mut report, &mut |ms| {
            latencies.push(ms);
            window.push(ms);
        });
        let passes = match answered {
            Ok(passes) => passes,
            Err(e) => {
                // The model failed (its batch heard why): the requests still
                // queued hear that the service stops instead of timing out.
                drop(queryable);
                drain_stopping(&rx);
                return Err(e);
            }
        };
        report.busy_seconds = first_arrival.elapsed().as_secs_f64();
        report.batches += passes.len() as u64;
        for n in passes {
            report.largest_batch = report.largest_batch.max(n);
        }
    }
    // No new requests, then an answer for every one still waiting: an actor
    // hears "stopping" instead of timing out on silence.
    drop(queryable);
    drain_stopping(&rx);
    sync(&mut report);
    report.seconds = started.elapsed().as_secs_f64();
    report.mean_batch = report.frames as f64 / (report.batches.max(1)) as f64;
    report.latency_ms = LatencyMs::of(&latencies);
    Ok(report)
}

fn drain_stopping(rx: &ByteReceiver<Queued>) {
    while let Ok(q) = rx.recv_timeout(Duration::ZERO) {
        let id = q.query.payload().map_or(0, peek_payload_id);
        reply_error(&q.query, id, "the service is stopping");
    }
}

fn rgb_bytes(p: &Pending) -> usize {
    p.frames.iter().map(|f| f.2.len()).sum()
}

fn expire(query: &zenoh::query::Query, request_id: u64, received: Instant, counts: &Counts) {
    let n = counts.expired.fetch_add(1, Ordering::SeqCst);
    let waited_ms = received.elapsed().as_secs_f64() * 1e3;
    if n.is_power_of_two() || n == 0 {
        tracing::warn!(
            request_id,
            waited_ms = format!("{waited_ms:.0}"),
            so_far = n + 1,
            "a segment request waited past its deadline"
        );
    }
    reply_error(query, request_id, DEADLINE_PASSED);
}

/// Decodes a request taken off the queue, or answers it: past its deadline
/// already, or malformed. Its payload is freed here either way.
fn admit(mut q: Queued, timeout: Duration, counts: &Counts) -> Option<Pending> {
    let payload = q.query.payload_mut().map(std::mem::take).unwrap_or_default();
    let size = payload.len();
    if q.received.elapsed() > timeout {
        expire(&q.query, peek_payload_id(&payload), q.received, counts);
        return None;
    }
    let decoded = match scan_request(&payload) {
        Err(e) => Err(e),
        // Read in place, pieces and all (a large message arrives in many).
        Ok(()) => decode_request_from(Pieces::of(&payload)),
    };
    drop(payload);
    match decoded {
        Ok((req, frames)) => Some(Pending {
            query: q.query,
            actor_id: req.actor_id,
            request_id: req.request_id,
            frames,
            received: q.received,
        }),
        Err((request_id, error)) => {
            counts.malformed.fetch_add(1, Ordering::SeqCst);
            tracing::warn!(request_id, "bad segment request: {error}");
            reply_error(&q.query, request_id, &error);
            if size >= segdoom_common::alloc::TRIM_AFTER_REFUSED {
                segdoom_common::alloc::trim();
            }
            None
        }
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
        for (f, (h, w, _)) in p.frames.iter().enumerate() {
            by_size.entry((*h, *w)).or_default().push((r, f));
        }
    }
    let (masks, passes) = match segment(model, &batch, by_size, max_batch) {
        Ok(done) => done,
        Err(e) => {
            for p in &batch {
                reply_error(&p.query, p.request_id, &format!("the segmentation service failed: {e}"));
            }
            return Err(e);
        }
    };
    for (p, m) in batch.iter().zip(masks) {
        let masks: Vec<EncodedFrame> = m.into_iter().flatten().collect();
        report.requests += 1;
        report.frames += masks.len() as u64;
        reply(&p.query, &SegmentReply { request_id: p.request_id, masks, error: String::new(), model_version: 0 });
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
mod tests {
    use std::collections::BTreeMap;
    use std::sync::Mutex;

    use super::*;
    use crate::model::{Backbone, ModelSpec};
    use segdoom_codec::{ImageCodec, encode_image};
    use zenoh::handlers::FifoChannelHandler;
    use zenoh::key_expr::KeyExpr;
    use zenoh::query::Reply;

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
    fn requests_too_large_to_decode_are_refused_before_allocating() {
        let rgb = vec![1u8; 16 * 16 * 3];
        let mut big = encode_image(ImageCodec::Lz4, &rgb, 16, 16, 3).unwrap();
        (big.height, big.width) = (MAX_SIDE, MAX_SIDE);
        let req = SegmentRequest { request_id: 3, rgb: vec![big; 6], ..Default::default() };
        let (id, error) = decode_request(&req.encode_to_vec()).unwrap_err();
        assert_eq!(id, 3);
        assert!(error.contains("at most 64 MiB"), "{error}");
        // Nor is a frame that claims a size its data cannot decode to, or
        // more than 64 MiB claimed in all, copied before it is refused.
        assert_eq!(scan_request(&req.encode_to_vec().into()).unwrap_err().0, 3);
        let mut lying = encode_image(ImageCodec::Lz4, &rgb, 16, 16, 3).unwrap();
        lying.data = vec![0u8; 10_000].into();
        let liar = SegmentRequest { request_id: 4, rgb: vec![lying], ..Default::default() };
        let (id, error) = scan_request(&liar.encode_to_vec().into()).unwrap_err();
        assert_eq!(id, 4);
        assert!(error.contains("carries 10000 bytes"), "{error}");
        let fine = SegmentRequest {
            actor_id: "x".into(),
            request_id: 5,
            rgb: vec![encode_image(ImageCodec::Lz4, &rgb, 16, 16, 3).unwrap(); 3],
        };
        assert_eq!(scan_request(&fine.encode_to_vec().into()), Ok(()));
        let cut = fine.encode_to_vec();
        assert!(scan_request(&cut[..cut.len() - 3].to_vec().into()).unwrap_err().1.contains("not a SegmentRequest"));
        assert!(scan_request(&b"\xff\xff\xff".to_vec().into()).is_err());
        // The id is read without decoding the frames.
        assert_eq!(peek_request_id(&req.encode_to_vec()), 3);
        let named = SegmentRequest { actor_id: "a".repeat(64), request_id: 77, rgb: vec![] }.encode_to_vec();
        assert_eq!(peek_request_id(&named), 77);
        assert_eq!(peek_request_id(&named[..named.len() - 1]), 0, "cut inside the id");
        assert_eq!(peek_request_id(b"\xff\xff\xff"), 0);
    }

    /// A served test: the service on a session of its own, `client` run
    /// against it on another (loopback, no scouting); the report and the
    /// last stats it published.
    fn served(
        limits: &Limits,
        max_wait: Duration,
        client: impl FnOnce(&zenoh::Session, &KeyExpr<'static>) + Send,
    ) -> (ServeReport, BTreeMap<String, f64>) {
        use segdoom_common::bus::{BusArgs, free_loopback_endpoint};
        let ep = free_loopback_endpoint().unwrap();
        let server = zenoh::open(BusArgs::loopback(vec![ep.clone()], vec![]).zenoh_config().unwrap()).wait().unwrap();
        let session = zenoh::open(BusArgs::loopback(vec![], vec![ep]).zenoh_config().unwrap()).wait().unwrap();
        let run = RunId::new("segq").unwrap();
        let config = ServeConfig {
            run: run.clone(),
            id: ComponentId::new("segmenter").unwrap(),
            max_batch: 32,
            max_wait,
            stats_interval_s: 0.2,
            max_requests: None,
        };
        let stats: Arc<Mutex<BTreeMap<String, f64>>> = Arc::default();
        let seen = stats.clone();
        let _sub = session
            .declare_subscriber(keys::stats(&run, &config.id).unwrap())
            .callback(move |s| {
                let m = segdoom_proto::decode::<ComponentStats>(&s.payload().to_bytes()).unwrap();
                *seen.lock().unwrap() = m.values.into_iter().collect();
            })
            .wait()
            .unwrap();
        let model = Segmenter::new(ModelSpec::new(Backbone::Small), tch::Device::Cpu);
        let key = keys::segment(&run).unwrap();
        let (stop, shutdown) = Shutdown::new();
        // The model is not Sync: the service runs here, the client in a thread.
        let report = std::thread::scope(|s| {
            let c = s.spawn(|| {
                client(&session, &key);
                // One more stats tick after the last reply.
                std::thread::sleep(Duration::from_millis(500));
                stop.trigger();
            });
            let r = serve_with(&server, &model, &config, limits, &shutdown).unwrap();
            c.join().unwrap();
            r
        });
        drop(_sub);
        let _ = session.close().wait();
        let _ = server.close().wait();
        let stats = stats.lock().unwrap().clone();
        (report, stats)
    }

    fn request(id: u64, frames: Vec<EncodedFrame>) -> Vec<u8> {
        SegmentRequest { actor_id: "t".into(), request_id: id, rgb: frames }.encode_to_vec()
    }

    /// Random (incompressible) RGB of `h x w`.
    fn noise(h: u32, w: u32, seed: u64) -> EncodedFrame {
        let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let rgb: Vec<u8> = (0..h * w * 3)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                x as u8
            })
            .collect();
        encode_image(ImageCodec::Lz4, &rgb, h, w, 3).unwrap()
    }

    fn ask(session: &zenoh::Session, key: &KeyExpr<'static>, payload: Vec<u8>) -> FifoChannelHandler<Reply> {
        session.get(key).payload(payload).timeout(Duration::from_secs(30)).wait().unwrap()
    }

    fn decoded(reply: &Reply) -> SegmentReply {
        SegmentReply::decode(&*reply.result().unwrap().payload().to_bytes()).unwrap()
    }

    /// Asks until the service answers (its queryable is declared after the
    /// test's sessions connect).
    fn first_answer(session: &zenoh::Session, key: &KeyExpr<'static>, payload: &[u8]) -> SegmentReply {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Ok(r) = ask(session, key, payload.to_vec()).recv() {
                return decoded(&r);
            }
            assert!(Instant::now() < deadline, "the service never answered");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The queue holds what fits; the rest is answered at once (while the
    /// worker is still busy) with QUEUE_FULL, and counted, in the report
    /// and in the published stats.
    #[test]
    fn requests_beyond_the_queue_are_refused_at_once_and_counted() {
        let small = request(1, vec![noise(64, 64, 1)]);
        let burst: Vec<Vec<u8>> = (0..12).map(|i| request(100 + i, vec![noise(64, 64, i)])).collect();
        let one = burst[0].len() + QUERY_OVERHEAD;
        // Uniform frames compress to almost nothing: a long job that fits.
        let flat = encode_image(ImageCodec::Lz4, &vec![90u8; 144 * 256 * 3], 144, 256, 3).unwrap();
        let busy = request(2, vec![flat; 96]);
        let limits = Limits {
            queue_bytes: (3 * one).max(busy.len() + QUERY_OVERHEAD),
            request_timeout: Duration::from_secs(60),
        };
        let fit = (limits.queue_bytes / one).min(12) as u64;
        let mut refused = 0u64;
        let (report, stats) = served(&limits, Duration::from_millis(1), |session, key| {
            let ready = first_answer(session, key, &small);
            assert_eq!((ready.request_id, ready.error.as_str(), ready.masks.len()), (1, "", 1));
            // Larger than the whole queue: refused however empty it is.
            let huge = request(7, vec![noise(64, 64, 7); 2 * limits.queue_bytes / (64 * 64 * 3) + 1]);
            let r = decoded(&ask(session, key, huge).recv().unwrap());
            assert_eq!((r.request_id, r.error.as_str()), (7, QUEUE_FULL));
            refused += 1;
            // The worker busy with 96 frames; then the burst.
            let long = ask(session, key, busy);
            std::thread::sleep(Duration::from_millis(200));
            let waiting: Vec<_> = burst.iter().map(|b| ask(session, key, b.clone())).collect();
            let mut answered = vec![None; waiting.len()];
            let mut long_done = None;
            let started = Instant::now();
            while answered.iter().any(Option::is_none) {
                assert!(started.elapsed() < Duration::from_secs(60), "not every request was answered");
                for (i, w) in waiting.iter().enumerate() {
                    if answered[i].is_none()
                        && let Some(r) = w.try_recv().unwrap()
                    {
                        answered[i] = Some((decoded(&r), Instant::now(), long_done.is_some()));
                    }
                }
                if long_done.is_none()
                    && let Some(r) = long.try_recv().unwrap()
                {
                    let r = decoded(&r);
                    assert_eq!((r.error.as_str(), r.masks.len()), ("", 96));
                    long_done = Some(Instant::now());
                }
                std::thread::sleep(Duration::from_millis(2));
            }
            for (i, a) in answered.into_iter().enumerate() {
                let (r, _, after_long) = a.unwrap();
                assert_eq!(r.request_id, 100 + i as u64);
                if r.error.is_empty() {
                    assert_eq!(r.masks.len(), 1);
                } else {
                    assert_eq!(r.error, QUEUE_FULL);
                    assert!(!after_long, "a refusal waited for the worker");
                    refused += 1;
                }
            }
            assert!(refused > 1, "12 requests into a queue of {fit}: none refused");
            assert!(refused - 1 <= 12 - fit, "{} refused, {fit} fit", refused - 1);
        });
        assert_eq!(report.rejected_queue_full, refused);
        assert_eq!(report.errors, refused);
        assert_eq!(report.requests, 2 + 12 - (refused - 1));
        assert_eq!(stats.get("rejected_queue_full"), Some(&(refused as f64)), "{stats:?}");
    }

    /// A request that waited past its deadline when its batch formed is
    /// answered with DEADLINE_PASSED, not computed, and counted.
    #[test]
    fn a_request_past_its_deadline_is_answered_with_an_error() {
        // The batch waits 400 ms for company; the request may wait 100 ms.
        let limits = Limits { request_timeout: Duration::from_millis(100), ..Limits::default() };
        let (report, stats) = served(&limits, Duration::from_millis(400), |session, key| {
            let r = first_answer(session, key, &request(5, vec![noise(16, 16, 5)]));
            assert_eq!((r.request_id, r.error.as_str(), r.masks.len()), (5, DEADLINE_PASSED, 0));
        });
        assert_eq!((report.expired, report.errors, report.requests, report.batches), (1, 1, 0, 0), "{report:?}");
        assert_eq!(stats.get("rejected_expired"), Some(&1.0), "{stats:?}");
    }

    #[test]
    fn a_payload_in_pieces_reads_as_a_whole() {
        let rgb: Vec<u8> = (0..16 * 20 * 3).map(|i| (i % 251) as u8).collect();
        let frame = encode_image(ImageCodec::Lz4, &rgb, 16, 20, 3).unwrap();
        let req = SegmentRequest { actor_id: "a".into(), request_id: 11, rgb: vec![frame; 3] }.encode_to_vec();
        let mut w = zenoh::bytes::ZBytes::writer();
        for part in [&req[..5], &req[5..6], &req[6..400], &req[400..]] {
            w.append(part.to_vec().into());
        }
        let payload = w.finish();
        assert!(payload.slices().count() > 1);
        assert_eq!(scan_request(&payload), Ok(()));
        let (r, frames) = decode_request_from(Pieces::of(&payload)).unwrap();
        assert_eq!((r.request_id, frames.len()), (11, 3));
        assert!(frames.iter().all(|f| f.2 == rgb));
    }

    #[test]
    fn percentiles_by_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        let l = LatencyMs::of(&v);
        assert_eq!((l.p50, l.p90, l.p99, l.max), (50.0, 90.0, 99.0, 100.0));
        assert_eq!(LatencyMs::of(&[]).max, 0.0);
    }
}
