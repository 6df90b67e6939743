//! `segdoom recorder`: a run's messages on the bus into MCAP files, written
//! by one thread behind a queue bounded in bytes (the viewer images are made
//! on the writer's image workers, [`crate::write::WriterOptions::image_workers`]).
//!
//! - What is recorded: weights, episode summaries, captures and stats
//!   ([`key_exprs`]); rollout chunks only when asked (`--rollouts`): they are
//!   most of a training run's traffic, and nothing reads them back but
//!   `replay publish`.
//! - zenoh's callbacks never wait for the disk: a message that does not fit
//!   in the queue ([`DEFAULT_QUEUE_MIB`] by default) is dropped and counted
//!   (`dropped_queue_full`), so a slow disk loses recorded messages, never an
//!   actor's or the learner's time.
//! - Chunks are flushed every `flush_every` (1 s by default): a `kill -9`
//!   loses at most that much; the file reads up to its last complete chunk.
//! - A write that fails (a full disk) ends the file at its last complete
//!   chunk ([`LogWriter::abandon`]), is logged as an error and counted
//!   (`write_errors`), and the recorder records no more: it stays live (its
//!   liveliness token and stats, so `segdoom status` shows it and what it
//!   drops, `dropped_write_failed`) until it is stopped, and then says what
//!   happened and exits with an error. A new recorder, once there is room
//!   again, starts a new file. The rest of the run never notices.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use segdoom_common::keys::{self, ComponentKind, RunId};
use segdoom_common::presence::Presence;
use segdoom_common::queue::{ByteReceiver, byte_queue};
use segdoom_common::shutdown::Shutdown;
use zenoh::Wait;

use crate::write::{LogWriter, WriteStats};
use crate::{Error, Result};

/// The default bound of the queue between zenoh and the writer, MiB: ~5 s
/// of 8 actors capturing RGB and masks at full speed.
pub const DEFAULT_QUEUE_MIB: u32 = 256;

/// What a queued message costs beyond its key and payload.
const MESSAGE_OVERHEAD: usize = 64;

/// What a recording did.
#[derive(Debug, Clone, Default)]
pub struct RecordReport {
    /// What the writer wrote.
    pub written: WriteStats,
    /// Messages on keys that carry no segdoom message (skipped).
    pub skipped: u64,
    /// Messages dropped because the queue was full (the disk too slow).
    pub dropped_queue_full: u64,
    /// Writes that failed (0 or 1: the first ends the recording).
    pub write_errors: u64,
    /// Messages that arrived after a write failed (not recorded).
    pub dropped_write_failed: u64,
    /// The failed write, when one failed: what went wrong.
    pub failure: Option<String>,
    /// The file a failed write ended (it reads to its last complete chunk).
    pub ended_file: Option<std::path::PathBuf>,
    /// Seconds from the first message to the stop.
    pub seconds: f64,
}

impl RecordReport {
    /// Messages per second while recording.
    pub fn messages_per_second(&self) -> f64 {
        self.written.messages as f64 / self.seconds.max(1e-9)
    }

    /// Payload megabytes (10^6) per second while recording.
    pub fn megabytes_per_second(&self) -> f64 {
        self.written.payload_bytes as f64 / 1e6 / self.seconds.max(1e-9)
    }
}

fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

/// The key expressions a recorder of `run` (every run: `None`) subscribes
/// to: weights, episode summaries, captures and stats, and with `rollouts`
/// the rollout chunks too. (zenoh cannot subscribe to "all but rollouts":
/// these are the keys that carry the messages a log keeps, see
/// [`crate::topics`].)
pub fn key_exprs(run: Option<&RunId>, rollouts: bool) -> Vec<String> {
    let root = match run {
        Some(r) => format!("{}/{r}", keys::ROOT),
        None => format!("{}/*", keys::ROOT),
    };
    let mut out: Vec<String> =
        ["weights", "episode/*", "capture/*", "stats/*"].iter().map(|k| format!("{root}/{k}")).collect();
    if rollouts {
        out.push(format!("{root}/rollout/*"));
    }
    out
}

/// A queued message: key, receive time (ns), payload.
type Queued = (String, u64, Vec<u8>);

/// Subscriptions to the bus, queued for a writer: subscribe first (before
/// whatever is to be recorded starts), record after.
pub struct Recorder {
    rx: ByteReceiver<Queued>,
    subs: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Recorder {
    /// Subscribes to `key_expr` (e.g. `segdoom/<run>/**`: everything of a
    /// run, rollouts too), behind a queue of [`DEFAULT_QUEUE_MIB`].
    pub fn subscribe(session: &zenoh::Session, key_expr: &str) -> Result<Self> {
        Self::subscribe_all(session, &[key_expr.to_string()], (DEFAULT_QUEUE_MIB as usize) << 20)
    }

    /// Subscribes to each of `key_exprs` (see [`key_exprs`]), behind one
    /// queue of `queue_bytes` (keys and payloads): what does not fit is
    /// dropped and counted, never waited for.
    pub fn subscribe_all(session: &zenoh::Session, key_exprs: &[String], queue_bytes: usize) -> Result<Self> {
        let (tx, rx) = byte_queue::<Queued>(queue_bytes);
        let mut subs = Vec::with_capacity(key_exprs.len());
        for key_expr in key_exprs {
            let tx = tx.clone();
            let sub = session
                .declare_subscriber(key_expr.as_str())
                .callback(move |s| {
                    // Runs on zenoh's threads: a copy and a queue slot, or a count.
                    let key = s.key_expr().as_str().to_string();
                    let payload = s.payload().to_bytes().into_owned();
                    let bytes = key.len() + payload.len() + MESSAGE_OVERHEAD;
                    let _ = tx.send((key, now_ns(), payload), bytes);
                })
                .wait()
                .map_err(|e| Error::Bus(format!("cannot subscribe to {key_expr}: {e}")))?;
            subs.push(sub);
        }
        tracing::info!(key_exprs = ?key_exprs, queue_mib = queue_bytes >> 20, "recording");
        Ok(Self { rx, subs })
    }

    /// Writes what arrives into `writer` until shutdown (or `max_messages`
    /// arrived, recorded or dropped); flushes the open chunk every
    /// `flush_every`, so a killed recorder loses at most that much. With
    /// `presence`, stats go out every 5 s. A failed write ends the file and
    /// the recording (see the module doc): it is in the report
    /// (`failure`), not an error; errors are for what is not the disk's
    /// fault.
    pub fn record(
        self,
        mut writer: LogWriter,
        shutdown: &Shutdown,
        flush_every: Duration,
        max_messages: Option<u64>,
        presence: Option<&Presence>,
    ) -> Result<RecordReport> {
        let Self { rx, subs } = self;
        let mut report = drain(&rx, &mut writer, shutdown, flush_every, max_messages, presence);
        drop(subs);
        if report.failure.is_none()
            && let Err(e) = writer.close()
        {
            fail(&mut writer, &mut report, &e);
        }
        report.dropped_queue_full = rx.refused();
        report.written = writer.finish()?;
        if report.dropped_queue_full > 0 {
            tracing::warn!(
                dropped = report.dropped_queue_full,
                "messages were dropped: the queue to the disk was full (a slow disk, or too much on the bus)"
            );
        }
        Ok(report)
    }
}

/// Records `key_expr` into `writer` until shutdown: [`Recorder::subscribe`]
/// then [`Recorder::record`].
pub fn record(
    session: &zenoh::Session,
    key_expr: &str,
    writer: LogWriter,
    shutdown: &Shutdown,
    flush_every: Duration,
    max_messages: Option<u64>,
    presence: Option<&Presence>,
) -> Result<RecordReport> {
    Recorder::subscribe(session, key_expr)?.record(writer, shutdown, flush_every, max_messages, presence)
}

/// A write failed: the file ends at its last complete chunk, the recording
/// stops.
fn fail(writer: &mut LogWriter, report: &mut RecordReport, e: &Error) {
    // Taken but not written (behind the failed one): dropped with the file's tail.
    report.dropped_write_failed += writer.pending() as u64;
    let file = writer.abandon().or_else(|| writer.ended_file().map(std::path::Path::to_path_buf));
    report.write_errors += 1;
    report.failure = Some(e.to_string());
    tracing::error!(
        file = ?file,
        "cannot write the recording ({e}): the file ends at its last complete chunk and this recorder records no \
         more; it stays up, counting what it drops, until stopped (start a new one once there is room)"
    );
    report.ended_file = file;
}

fn drain(
    rx: &ByteReceiver<Queued>,
    writer: &mut LogWriter,
    shutdown: &Shutdown,
    flush_every: Duration,
    max_messages: Option<u64>,
    presence: Option<&Presence>,
) -> RecordReport {
    let mut report = RecordReport::default();
    let started = Instant::now();
    let mut last_stats: Option<Instant> = None;
    let mut first: Option<Instant> = None;
    let mut last_flush = Instant::now();
    let mut last_log = Instant::now();
    let mut dropped_logged = 0;
    // Pending: taken by the writer, their images still being made.
    let arrived = |w: &LogWriter, r: &RecordReport| {
        w.stats().messages + w.pending() as u64 + r.dropped_write_failed + rx.refused()
    };
    loop {
        if shutdown.is_triggered() || max_messages.is_some_and(|m| arrived(writer, &report) >= m) {
            // What is queued still goes in, for at most 2 s: the
            // subscriptions are still open, and a bus that publishes as fast
            // as the disk writes would never let the queue run empty.
            let until = Instant::now() + Duration::from_secs(2);
            while Instant::now() < until
                && let Ok((key, t, data)) = rx.recv_timeout(Duration::ZERO)
            {
                write_one(writer, &mut report, &key, t, data);
            }
            break;
        }
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok((key, t, data)) => {
                first.get_or_insert_with(Instant::now);
                write_one(writer, &mut report, &key, t, data);
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                // Nothing arrived for a while: what is pending goes in now,
                // not when the next message or flush comes.
                if report.failure.is_none()
                    && let Err(e) = writer.drain()
                {
                    fail(writer, &mut report, &e);
                }
            }
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        }
        if last_flush.elapsed() >= flush_every {
            if report.failure.is_none()
                && let Err(e) = writer.flush()
            {
                fail(writer, &mut report, &e);
            }
            last_flush = Instant::now();
        }
        if let Some(p) = presence
            && last_stats.is_none_or(|t| t.elapsed() >= Duration::from_secs(5))
        {
            last_stats = Some(Instant::now());
            let message = stats_message(p.id().as_str(), writer.stats(), &report, rx.refused(), started);
            if let Err(e) = p.publish_stats(message) {
                tracing::debug!("cannot publish stats: {e}");
            }
        }
        if last_log.elapsed() >= Duration::from_secs(10) {
            last_log = Instant::now();
            let s = writer.stats();
            let dropped = rx.refused();
            if dropped > dropped_logged {
                tracing::warn!(
                    dropped = dropped - dropped_logged,
                    so_far = dropped,
                    "messages dropped: the queue to the disk is full (a slow disk, or too much on the bus)"
                );
                dropped_logged = dropped;
            }
            match &report.failure {
                None => tracing::info!(messages = s.messages, megabytes = s.payload_bytes / 1_000_000, "recorded"),
                Some(why) => tracing::error!(
                    dropped = report.dropped_write_failed,
                    "not recording since a write failed ({why}); stop this recorder and start a new one once there \
                     is room"
                ),
            }
        }
    }
    // The pending messages are part of the recording's time.
    if report.failure.is_none()
        && let Err(e) = writer.drain()
    {
        fail(writer, &mut report, &e);
    }
    report.seconds = first.map_or(0.0, |f| f.elapsed().as_secs_f64());
    report
}

/// The recorder's `ComponentStats` (what `segdoom status` shows).
fn stats_message(id: &str, s: &WriteStats, r: &RecordReport, dropped_queue_full: u64, started: Instant) -> Vec<u8> {
    let secs = started.elapsed().as_secs_f64().max(1e-9);
    let values = [
        ("messages", s.messages as f64),
        ("payload_bytes", s.payload_bytes as f64),
        ("files", s.files.len() as f64),
        ("skipped", r.skipped as f64),
        ("messages_per_second", s.messages as f64 / secs),
        ("dropped_queue_full", dropped_queue_full as f64),
        ("dropped_write_failed", r.dropped_write_failed as f64),
        ("write_errors", r.write_errors as f64),
    ];
    prost::Message::encode_to_vec(&segdoom_proto::v1::ComponentStats::now(
        id,
        ComponentKind::Recorder.as_str(),
        &values,
    ))
}

/// Writes one message; skips (and counts) keys that carry no segdoom
/// message; after a failed write, only counts.
fn write_one(writer: &mut LogWriter, report: &mut RecordReport, key: &str, t: u64, data: Vec<u8>) {
    if report.failure.is_some() {
        report.dropped_write_failed += 1;
        return;
    }
    match writer.write_vec(key, t, data) {
        Ok(()) => {}
        Err(Error::UnknownKey(k)) => {
            if report.skipped == 0 {
                tracing::warn!(key = k, "skipping keys that carry no segdoom message");
            }
            report.skipped += 1;
        }
        Err(e) => fail(writer, report, &e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rollouts_are_recorded_only_when_asked() {
        let run = RunId::new("r").unwrap();
        let keys = key_exprs(Some(&run), false);
        assert_eq!(keys, ["segdoom/r/weights", "segdoom/r/episode/*", "segdoom/r/capture/*", "segdoom/r/stats/*"]);
        assert_eq!(key_exprs(Some(&run), true).last().map(String::as_str), Some("segdoom/r/rollout/*"));
        assert!(key_exprs(None, false).iter().all(|k| k.starts_with("segdoom/*/")));
        // Every key a log keeps but rollouts is covered, nothing else.
        for k in keys {
            let sample = k.replace('*', "a");
            assert!(crate::topics::message_type(&sample).is_some_and(|t| t != "segdoom.v1.RolloutChunk"), "{k}");
        }
    }
}
