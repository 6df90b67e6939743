//! Putting a recording back on the bus, at its recorded pace or faster.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use segdoom_common::shutdown::Shutdown;
use zenoh::Wait;

use crate::read::LogMessage;
use crate::{Error, Result};

/// Publishes `messages` on their recorded keys (lossless), `speed` times
/// their recorded pace (0: as fast as possible), until `shutdown`; returns
/// how many went out.
pub fn publish(session: &zenoh::Session, messages: &[&LogMessage], speed: f64, shutdown: &Shutdown) -> Result<usize> {
    let Some(first) = messages.first() else { return Ok(0) };
    // Give subscribers a moment to find us, as a live publisher would have.
    std::thread::sleep(Duration::from_millis(500));
    let t0 = first.log_time;
    let started = Instant::now();
    let mut publishers = BTreeMap::new();
    let mut sent = 0;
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
                .map_err(|e| Error::Bus(format!("cannot publish on {}: {e}", m.topic)))?;
            publishers.insert(m.topic.clone(), p);
        }
        if let Some(p) = publishers.get(&m.topic) {
            p.put(m.data.clone()).wait().map_err(|e| Error::Bus(format!("publish {}: {e}", m.topic)))?;
            sent += 1;
        }
        if i % 10_000 == 9_999 {
            tracing::info!(published = i + 1, of = messages.len(), "replaying");
        }
    }
    // Let the last messages leave before the caller closes the session.
    std::thread::sleep(Duration::from_millis(500));
    Ok(sent)
}
