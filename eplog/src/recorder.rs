//! `segdoom recorder`: everything published under `segdoom/<run>/**` into
//! MCAP files, written by one thread behind a bounded queue so a slow disk
//! slows publishers (zenoh's Block congestion control) instead of losing
//! messages.

use std::sync::mpsc::{Receiver, RecvTimeoutError, sync_channel};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use segdoom_common::keys::ComponentKind;
use segdoom_common::presence::Presence;
use segdoom_common::shutdown::Shutdown;
use zenoh::Wait;

use crate::write::{LogWriter, WriteStats};
use crate::{Error, Result};

/// What a recording did.
#[derive(Debug, Clone, Default)]
pub struct RecordReport {
    /// What the writer wrote.
    pub written: WriteStats,
    /// Messages on keys that carry no segdoom message (skipped).
    pub skipped: u64,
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

/// A subscription to the bus, queued for a writer: subscribe first (before
/// whatever is to be recorded starts), record after.
pub struct Recorder {
    rx: Receiver<(String, u64, Vec<u8>)>,
    sub: zenoh::pubsub::Subscriber<()>,
}

impl Recorder {
    /// Subscribes to `key_expr` (e.g. `segdoom/<run>/**`).
    pub fn subscribe(session: &zenoh::Session, key_expr: &str) -> Result<Self> {
        let (tx, rx) = sync_channel::<(String, u64, Vec<u8>)>(4096);
        let sub = session
            .declare_subscriber(key_expr)
            .callback(move |s| {
                let _ = tx.send((s.key_expr().as_str().to_string(), now_ns(), s.payload().to_bytes().into_owned()));
            })
            .wait()
            .map_err(|e| Error::Bus(format!("cannot subscribe to {key_expr}: {e}")))?;
        tracing::info!(key_expr, "recording");
        Ok(Self { rx, sub })
    }

    /// Writes what arrives into `writer` until shutdown (or `max_messages`);
    /// flushes the open chunk every `flush_every`, so a killed recorder loses
    /// at most that much. With `presence`, stats go out every 5 s.
    pub fn record(
        self,
        mut writer: LogWriter,
        shutdown: &Shutdown,
        flush_every: Duration,
        max_messages: Option<u64>,
        presence: Option<&Presence>,
    ) -> Result<RecordReport> {
        let Self { rx, sub } = self;
        let report = drain(&rx, &mut writer, shutdown, flush_every, max_messages, presence);
        // Undeclaring waits for callbacks in flight: close the queue first so a
        // callback blocked on a full queue returns instead of waiting forever.
        drop(rx);
        drop(sub);
        let report = report?;
        let written = writer.finish()?;
        Ok(RecordReport { written, ..report })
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

fn drain(
    rx: &Receiver<(String, u64, Vec<u8>)>,
    writer: &mut LogWriter,
    shutdown: &Shutdown,
    flush_every: Duration,
    max_messages: Option<u64>,
    presence: Option<&Presence>,
) -> Result<RecordReport> {
    let mut report = RecordReport::default();
    let started = Instant::now();
    let mut last_stats: Option<Instant> = None;
    let mut first: Option<Instant> = None;
    let mut last_flush = Instant::now();
    let mut last_log = Instant::now();
    loop {
        if shutdown.is_triggered() || max_messages.is_some_and(|m| writer.stats().messages >= m) {
            // What is queued still goes in.
            for (key, t, data) in rx.try_iter() {
                write_one(writer, &mut report, &key, t, &data)?;
            }
            break;
        }
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok((key, t, data)) => {
                first.get_or_insert_with(Instant::now);
                write_one(writer, &mut report, &key, t, &data)?;
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if last_flush.elapsed() >= flush_every {
            writer.flush()?;
            last_flush = Instant::now();
        }
        if let Some(p) = presence
            && last_stats.is_none_or(|t| t.elapsed() >= Duration::from_secs(5))
        {
            last_stats = Some(Instant::now());
            if let Err(e) = p.publish_stats(stats_message(p.id().as_str(), writer.stats(), &report, started)) {
                tracing::debug!("cannot publish stats: {e}");
            }
        }
        if last_log.elapsed() >= Duration::from_secs(10) {
            last_log = Instant::now();
            let s = writer.stats();
            tracing::info!(messages = s.messages, megabytes = s.payload_bytes / 1_000_000, "recorded");
        }
    }
    report.seconds = first.map_or(0.0, |f| f.elapsed().as_secs_f64());
    Ok(report)
}

/// The recorder's `ComponentStats` (what `segdoom status` shows).
fn stats_message(id: &str, s: &WriteStats, r: &RecordReport, started: Instant) -> Vec<u8> {
    let secs = started.elapsed().as_secs_f64().max(1e-9);
    let values = [
        ("messages", s.messages as f64),
        ("payload_bytes", s.payload_bytes as f64),
        ("files", s.files.len() as f64),
        ("skipped", r.skipped as f64),
        ("messages_per_second", s.messages as f64 / secs),
    ];
    prost::Message::encode_to_vec(&segdoom_proto::v1::ComponentStats::now(
        id,
        ComponentKind::Recorder.as_str(),
        &values,
    ))
}

fn write_one(writer: &mut LogWriter, report: &mut RecordReport, key: &str, t: u64, data: &[u8]) -> Result<()> {
    match writer.write(key, t, data) {
        Ok(()) => Ok(()),
        Err(Error::UnknownKey(k)) => {
            if report.skipped == 0 {
                tracing::warn!(key = k, "skipping keys that carry no segdoom message");
            }
            report.skipped += 1;
            Ok(())
        }
        Err(e) => Err(e),
    }
}
