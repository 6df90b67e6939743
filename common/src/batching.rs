//! One dynamic-batching queryable, the loop the segmentation service and
//! central inference share: requests from every client are collected into
//! a batch until it holds `max_items` items (frames, observations) or
//! `max_bytes` bytes, or `max_wait` has passed since its first request
//! arrived, whichever comes first; the worker computes the batch and answers
//! each request.
//!
//! Every request gets an answer, never silence, unless the service says
//! otherwise for a full queue ([`Refusals::queue_full`]), and a flood never
//! stalls the bus or grows memory past a bound:
//!
//! - zenoh's callback only queues the query, undecoded, in a queue bounded
//!   in bytes ([`Limits::queue_bytes`], the payloads plus
//!   [`Limits::overhead`] each); it never blocks and never decodes. A
//!   request that does not fit is counted, its payload freed, and answered
//!   by a thread of its own (a reply can wait on a slow requester, as a
//!   flooder is; zenoh's threads must not).
//! - The worker thread takes the queue apart: a request that waited past
//!   [`Limits::request_timeout`] is answered [`Refusals::deadline_passed`]
//!   without being decoded; the rest is decoded and checked by the worker
//!   ([`Worker::admit`]), and what is malformed is answered with why.
//!   Once a batch has formed, what waited too long meanwhile is answered
//!   the same way instead of being computed: its client has given up on it
//!   or soon will, and computing it would only make the requests behind it
//!   late too.
//! - When the service stops, what is still queued hears
//!   [`Refusals::stopping`] instead of timing out.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::RecvTimeoutError;
use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::bytes::ZBytes;
use zenoh::key_expr::KeyExpr;
use zenoh::query::{Query, Queryable};

use crate::queue::{ByteReceiver, byte_queue};
use crate::shutdown::Shutdown;
use crate::{Error, Result};

/// How often the worker looks up from an empty queue ([`Worker::idle`],
/// shutdown).
pub const POLL: Duration = Duration::from_millis(100);

/// Refused requests (without their payloads) waiting for their answer at
/// most; beyond, a refused query ends without one.
const REFUSALS_WAITING: usize = 4096;

/// When a batch closes, and what the service holds at most.
#[derive(Debug, Clone)]
pub struct Limits {
    /// A batch takes no more requests once it holds this many items...
    pub max_items: usize,
    /// ...or this many bytes (as [`Worker::size`] counts them)...
    pub max_bytes: usize,
    /// ...or this long after its first request arrived; past it, what
    /// already waits still joins (a backed-up queue forms full batches, not
    /// single requests).
    pub max_wait: Duration,
    /// Bytes of requests waiting to be decoded (payloads plus
    /// [`Self::overhead`] each); what does not fit is refused.
    pub queue_bytes: usize,
    /// What a queued request costs beyond its payload (the query itself),
    /// so that a flood of empty requests is bounded too.
    pub overhead: usize,
    /// A request older than this when it is taken off the queue, or when
    /// its batch has formed, is answered [`Refusals::deadline_passed`].
    pub request_timeout: Duration,
}

/// What a request that is not computed hears.
#[derive(Debug, Clone)]
pub struct Refusals {
    /// For want of queue room, answered off zenoh's threads; `None`: the
    /// query is dropped unanswered, which ends its asker's get at once.
    pub queue_full: Option<String>,
    /// Past its deadline.
    pub deadline_passed: String,
    /// Still queued when the service stops.
    pub stopping: String,
}

/// How the service's messages read: a request's id from its payload (what
/// a request that is not decoded is answered under; 0 where it has none),
/// and an error answer to a request.
#[derive(Debug, Clone, Copy)]
pub struct Protocol {
    /// The request id of a payload.
    pub peek_id: fn(&ZBytes) -> u64,
    /// An error answer to request `id`: the reply message, encoded.
    pub error_reply: fn(id: u64, error: &str) -> Vec<u8>,
}

/// A request in a batch: its query (to reply to), when it arrived, and
/// what the worker decoded.
#[derive(Debug)]
pub struct Pending<R> {
    /// The query to answer.
    pub query: Query,
    /// When zenoh's callback queued it.
    pub received: Instant,
    /// The decoded request.
    pub request: R,
}

/// What the service refused and holds, so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    /// Requests answered as malformed.
    pub malformed: u64,
    /// Requests answered past their deadline.
    pub expired: u64,
    /// Requests refused for want of queue room.
    pub refused: u64,
    /// Requests queued now.
    pub queued: u64,
    /// Bytes queued now.
    pub queued_bytes: usize,
}

/// What computes a service's batches.
pub trait Worker {
    /// A decoded, checked request.
    type Request;
    /// What stops the service.
    type Error;

    /// Decodes and checks a request's payload (it is freed once this
    /// returns): the request, or its id and the error it is answered with.
    fn admit(&mut self, payload: ZBytes) -> std::result::Result<Self::Request, (u64, String)>;

    /// How much of a batch a request takes: items and bytes.
    fn size(&self, request: &Self::Request) -> (usize, usize);

    /// A request's id (what it is answered under).
    fn request_id(&self, request: &Self::Request) -> u64;

    /// Computes a formed batch and answers each of its requests; an error
    /// stops the service.
    fn answer(&mut self, batch: Vec<Pending<Self::Request>>) -> std::result::Result<(), Self::Error>;

    /// Before each wait for a batch's first request (at least every
    /// [`POLL`]): stats, new weights.
    fn idle(&mut self, _counts: &Counts) {}

    /// Whether to stop serving (a request budget spent).
    fn done(&self) -> bool {
        false
    }
}

/// Counters the callback and the worker share.
#[derive(Debug, Default)]
struct Shared {
    malformed: AtomicU64,
    expired: AtomicU64,
    queued: AtomicU64,
}

struct Queued {
    query: Query,
    received: Instant,
}

/// A declared batching queryable; [`Self::run`] serves it.
pub struct Server {
    name: String,
    queryable: Option<Queryable<()>>,
    rx: ByteReceiver<Queued>,
    shared: Arc<Shared>,
    limits: Limits,
    refusals: Refusals,
    protocol: Protocol,
}

/// Sends `message` as the answer to `query` (a requester gone by now is
/// logged, not an error).
pub fn reply(query: &Query, message: Vec<u8>) {
    if let Err(e) = query.reply(query.key_expr().clone(), message).wait() {
        tracing::warn!(key = %query.key_expr(), "cannot reply to a request: {e}");
    }
}

impl Server {
    /// Declares the queryable `key` (requests queue from now on); `name`
    /// names the service in logs and threads.
    pub fn declare(
        session: &zenoh::Session,
        key: KeyExpr<'static>,
        name: &str,
        limits: Limits,
        refusals: Refusals,
        protocol: Protocol,
    ) -> Result<Self> {
        let (tx, rx) = byte_queue::<Queued>(limits.queue_bytes);
        let shared = Arc::new(Shared::default());
        let answered = match &refusals.queue_full {
            None => None,
            Some(error) => {
                let (refusals, refused) = std::sync::mpsc::sync_channel::<(u64, Query)>(REFUSALS_WAITING);
                let error = error.clone();
                // Ends once the queryable (the callback holding `refusals`) is gone.
                std::thread::Builder::new()
                    .name(format!("{name}-refusals"))
                    .spawn(move || {
                        for (id, query) in refused {
                            reply(&query, (protocol.error_reply)(id, &error));
                        }
                    })
                    .map_err(|e| Error::Bus(format!("cannot start the {name} refusal thread: {e}")))?;
                Some(refusals)
            }
        };
        let queued = shared.clone();
        let overhead = limits.overhead;
        let service = name.to_string();
        let queryable = session
            .declare_queryable(key)
            .callback(move |query| {
                // Runs on zenoh's threads: queue and return, never decode, never wait.
                let bytes = query.payload().map_or(0, ZBytes::len) + overhead;
                queued.queued.fetch_add(1, Ordering::SeqCst);
                // The queue hands a refused item back by dropping it, so
                // keep the query to answer: a clone (a handle).
                let answer = answered.as_ref().map(|_| query.clone());
                if tx.send(Queued { query, received: Instant::now() }, bytes) {
                    return;
                }
                queued.queued.fetch_sub(1, Ordering::SeqCst);
                tracing::debug!(service, bytes, "request refused: the queue is full");
                if let (Some(mut query), Some(refusals)) = (answer, &answered) {
                    let id = query.payload().map_or(0, protocol.peek_id);
                    // Answered without its payload; with that queue full
                    // too, the query is dropped and its requester's get
                    // ends with no reply.
                    drop(query.payload_mut().map(std::mem::take));
                    let _ = refusals.try_send((id, query));
                }
            })
            .wait()
            .map_err(|e| Error::Bus(e.to_string()))?;
        Ok(Self { name: name.to_string(), queryable: Some(queryable), rx, shared, limits, refusals, protocol })
    }

    /// What the service refused and holds now.
    pub fn counts(&self) -> Counts {
        Counts {
            malformed: self.shared.malformed.load(Ordering::SeqCst),
            expired: self.shared.expired.load(Ordering::SeqCst),
            refused: self.rx.refused(),
            queued: self.shared.queued.load(Ordering::SeqCst),
            queued_bytes: self.rx.bytes(),
        }
    }

    /// Serves batches with `worker` until `shutdown` or [`Worker::done`];
    /// then stops taking requests and answers what is still queued with
    /// [`Refusals::stopping`]. Returns the final counts, or the worker's
    /// error (after the same answers).
    pub fn run<W: Worker>(mut self, worker: &mut W, shutdown: &Shutdown) -> std::result::Result<Counts, W::Error> {
        let limits = self.limits.clone();
        let max_items = limits.max_items.max(1);
        while !shutdown.is_triggered() && !worker.done() {
            worker.idle(&self.counts());
            let first = match self.take(POLL, worker) {
                Ok(Some(p)) => p,
                Ok(None) | Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => break,
            };
            let deadline = first.received + limits.max_wait;
            let (mut items, mut bytes) = worker.size(&first.request);
            let mut batch = vec![first];
            while items < max_items && bytes < limits.max_bytes {
                let p = match self.take(deadline.saturating_duration_since(Instant::now()), worker) {
                    Ok(Some(p)) => p,
                    Ok(None) => continue,
                    Err(_) => break,
                };
                let (i, b) = worker.size(&p.request);
                (items, bytes) = (items + i, bytes + b);
                batch.push(p);
            }
            // The batch is formed: what waited too long is answered, not computed.
            let (batch, late): (Vec<_>, Vec<_>) =
                batch.into_iter().partition(|p| p.received.elapsed() <= limits.request_timeout);
            for p in &late {
                self.expire(&p.query, worker.request_id(&p.request), p.received);
            }
            if batch.is_empty() {
                continue;
            }
            if let Err(e) = worker.answer(batch) {
                self.stop();
                return Err(e);
            }
        }
        self.stop();
        Ok(self.counts())
    }

    /// The next request off the queue, decoded; `None` when it was answered
    /// instead (past its deadline, or malformed).
    fn take<W: Worker>(
        &self,
        wait: Duration,
        worker: &mut W,
    ) -> std::result::Result<Option<Pending<W::Request>>, RecvTimeoutError> {
        let mut q = self.rx.recv_timeout(wait)?;
        self.shared.queued.fetch_sub(1, Ordering::SeqCst);
        let payload = q.query.payload_mut().map(std::mem::take).unwrap_or_default();
        if q.received.elapsed() > self.limits.request_timeout {
            self.expire(&q.query, (self.protocol.peek_id)(&payload), q.received);
            return Ok(None);
        }
        match worker.admit(payload) {
            Ok(request) => Ok(Some(Pending { query: q.query, received: q.received, request })),
            Err((id, error)) => {
                self.shared.malformed.fetch_add(1, Ordering::SeqCst);
                reply(&q.query, (self.protocol.error_reply)(id, &error));
                Ok(None)
            }
        }
    }

    fn expire(&self, query: &Query, id: u64, received: Instant) {
        let n = self.shared.expired.fetch_add(1, Ordering::SeqCst);
        if n.is_power_of_two() || n == 0 {
            tracing::warn!(
                service = self.name,
                request_id = id,
                waited_ms = format!("{:.0}", received.elapsed().as_secs_f64() * 1e3),
                so_far = n + 1,
                "a request waited past its deadline"
            );
        }
        reply(query, (self.protocol.error_reply)(id, &self.refusals.deadline_passed));
    }

    /// No new requests, then an answer for every one still waiting.
    fn stop(&mut self) {
        drop(self.queryable.take());
        while let Ok(q) = self.rx.recv_timeout(Duration::ZERO) {
            self.shared.queued.fetch_sub(1, Ordering::SeqCst);
            let id = q.query.payload().map_or(0, self.protocol.peek_id);
            reply(&q.query, (self.protocol.error_reply)(id, &self.refusals.stopping));
        }
    }
}

#[cfg(test)]
mod tests;
