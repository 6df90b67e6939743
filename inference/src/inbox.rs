//! The weights inbox: the newest `PolicyWeights` message a subscriber
//! received and nobody has looked at yet (older unread ones are dropped:
//! only the newest can be applied), and asking
//! `segdoom/<run>/weights/latest` at start. The actor and the central
//! inference service both follow the learner's weights through it.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use segdoom_common::keys::{self, RunId};
use segdoom_proto::v1::PolicyWeights;
use zenoh::Wait;

use crate::{Error, Result};

/// The newest weights message not yet looked at.
#[derive(Debug, Clone, Default)]
pub struct WeightsSlot(Arc<Mutex<Option<Vec<u8>>>>);

impl WeightsSlot {
    /// Keeps `bytes`, replacing what was not taken yet.
    pub fn put(&self, bytes: Vec<u8>) {
        *self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(bytes);
    }

    /// The newest message, once.
    pub fn take(&self) -> Option<Vec<u8>> {
        self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take()
    }
}

/// Asks `segdoom/<run>/weights/latest`; returns the replies newer than
/// `newer_than` (`(epoch, version)`), newest first (undecodable ones count as
/// `(0, 0)`, so at the start they are still offered and their rejection is
/// logged).
pub fn query_latest(
    session: &zenoh::Session,
    run: &RunId,
    timeout: Duration,
    newer_than: (u64, u64),
) -> Result<Vec<Vec<u8>>> {
    let replies = session.get(keys::weights_latest(run).map_err(bus_err)?).timeout(timeout).wait().map_err(bus_err)?;
    let mut found: Vec<((u64, u64), Vec<u8>)> = Vec::new();
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        let bytes = sample.payload().to_bytes().into_owned();
        let at = segdoom_proto::decode::<PolicyWeights>(&bytes).map_or((0, 0), |w| (w.epoch, w.version));
        if newer_than != (0, 0) && at <= newer_than {
            continue;
        }
        found.push((at, bytes));
    }
    found.sort_by_key(|f| std::cmp::Reverse(f.0));
    Ok(found.into_iter().map(|(_, b)| b).collect())
}

fn bus_err(e: impl std::fmt::Display) -> Error {
    Error::Bus(e.to_string())
}
