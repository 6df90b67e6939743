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

/// `messages` moved to run `run`: each key's run part replaced, and the
/// `run_id` inside the messages that carry one. A replay goes to a run of
/// its own by default, so a recording never lands on a live run's keys
/// (its weights would reach that run's actors, its rollouts its learner).
/// Messages whose key is not a segdoom key (image topics) are kept as they
/// are.
pub fn rerun(messages: &[&LogMessage], run: &segdoom_common::keys::RunId) -> Result<Vec<LogMessage>> {
    use prost::Message;
    use segdoom_proto::v1;
    fn with_run<M: Message + Default>(data: &[u8], set: impl FnOnce(&mut M)) -> Result<Vec<u8>> {
        let mut m: M = segdoom_proto::decode(data).map_err(|e| Error::Bus(e.to_string()))?;
        set(&mut m);
        Ok(m.encode_to_vec())
    }
    let new = run.as_str().to_string();
    messages
        .iter()
        .map(|m| {
            let Some(parts) = segdoom_common::keys::parse(&m.topic) else { return Ok((*m).clone()) };
            let topic = match parts.rest {
                Some(rest) => format!("segdoom/{new}/{}/{rest}", parts.topic),
                None => format!("segdoom/{new}/{}", parts.topic),
            };
            let data = match m.message_type.as_str() {
                "segdoom.v1.RolloutChunk" => with_run::<v1::RolloutChunk>(&m.data, |c| c.run_id.clone_from(&new))?,
                "segdoom.v1.EpisodeSummary" => with_run::<v1::EpisodeSummary>(&m.data, |e| e.run_id.clone_from(&new))?,
                "segdoom.v1.PolicyWeights" => with_run::<v1::PolicyWeights>(&m.data, |w| w.run_id.clone_from(&new))?,
                "segdoom.v1.CaptureFrame" => with_run::<v1::CaptureFrame>(&m.data, |f| f.run_id.clone_from(&new))?,
                _ => m.data.clone(),
            };
            Ok(LogMessage { topic, data, ..(*m).clone() })
        })
        .collect()
}
