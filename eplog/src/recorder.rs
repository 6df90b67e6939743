//! `segdoom recorder`: everything published under `segdoom/<run>/**` into
//! MCAP files, written by one thread behind a bounded queue so a slow disk
//! slows publishers (zenoh's Block congestion control) instead of losing
//! messages.

use std::sync::mpsc::{Receiver, RecvTimeoutError, sync_channel};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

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

/// Records `key_expr` (e.g. `segdoom/<run>/**`) into `writer` until shutdown
/// (or `max_messages`); flushes the open chunk every `flush_every`, so a
/// killed recorder loses at most that much.
pub fn record(
    session: &zenoh::Session,
    key_expr: &str,
    mut writer: LogWriter,
    shutdown: &Shutdown,
    flush_every: Duration,
    max_messages: Option<u64>,
) -> Result<RecordReport> {
    let (tx, rx) = sync_channel::<(String, u64, Vec<u8>)>(4096);
    let sub = session
        .declare_subscriber(key_expr)
        .callback(move |s| {
            let _ = tx.send((s.key_expr().as_str().to_string(), now_ns(), s.payload().to_bytes().into_owned()));
        })
        .wait()
        .map_err(|e| Error::Bus(format!("cannot subscribe to {key_expr}: {e}")))?;
    tracing::info!(key_expr, "recording");
    let report = drain(&rx, &mut writer, shutdown, flush_every, max_messages);
    // Undeclaring waits for callbacks in flight: close the queue first so a
    // callback blocked on a full queue returns instead of waiting forever.
    drop(rx);
    drop(sub);
    let report = report?;
    let written = writer.finish()?;
    Ok(RecordReport { written, ..report })
}

fn drain(
    rx: &Receiver<(String, u64, Vec<u8>)>,
    writer: &mut LogWriter,
    shutdown: &Shutdown,
    flush_every: Duration,
    max_messages: Option<u64>,
) -> Result<RecordReport> {
    let mut report = RecordReport::default();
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
        if last_log.elapsed() >= Duration::from_secs(10) {
            last_log = Instant::now();
            let s = writer.stats();
            tracing::info!(messages = s.messages, megabytes = s.payload_bytes / 1_000_000, "recorded");
        }
    }
    report.seconds = first.map_or(0.0, |f| f.elapsed().as_secs_f64());
    Ok(report)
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
