//! Masks from the segmentation service (`ss_source = "model"`): the actor
//! sends each RGB frame to `segdoom/<run>/segment` and acts on the predicted
//! mask, as the thesis' real-time agents did (there with one DeepLabV3 copy
//! per environment; here one batched service for every actor).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use prost::Message;
use zenoh::Wait;
use zenoh::key_expr::KeyExpr;

use segdoom_codec::{ImageCodec, encode_image};
use segdoom_common::keys::{self, RunId};
use segdoom_proto::v1::{SegmentReply, SegmentRequest};

use crate::{Error, Result};

/// Where an SS observation comes from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SsSource {
    /// The labels buffer (perfect masks; the thesis' "SS" agents).
    #[default]
    GroundTruth,
    /// The segmentation service's predictions (`segdoom segmenter serve`);
    /// the thesis' real-time agents.
    Model,
}

/// A handle on the segmentation service, shared by an actor's environments.
#[derive(Clone)]
pub struct SegmentClient {
    session: zenoh::Session,
    key: KeyExpr<'static>,
    actor_id: String,
    timeout: Duration,
    attempts: u32,
    next_id: Arc<AtomicU64>,
}

impl std::fmt::Debug for SegmentClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SegmentClient").field("key", &self.key.as_str()).field("timeout", &self.timeout).finish()
    }
}

/// Two handles are the same service when they ask the same key.
impl PartialEq for SegmentClient {
    fn eq(&self, other: &Self) -> bool {
        self.key == other.key
    }
}

impl SegmentClient {
    /// A client of `run`'s service; each request waits up to `timeout` and is
    /// tried `attempts` times before the step fails.
    pub fn new(
        session: &zenoh::Session,
        run: &RunId,
        actor_id: &str,
        timeout: Duration,
        attempts: u32,
    ) -> Result<Self> {
        Ok(Self {
            session: session.clone(),
            key: keys::segment(run).map_err(|e| Error::Bus(e.to_string()))?,
            actor_id: actor_id.to_string(),
            timeout,
            attempts: attempts.max(1),
            next_id: Arc::new(AtomicU64::new(0)),
        })
    }

    /// The predicted mask (`height x width` class ids) of one RGB frame
    /// (`height x width x 3`).
    pub fn segment(&self, rgb: &[u8], height: u32, width: u32) -> Result<Vec<u8>> {
        let request_id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let payload = SegmentRequest {
            actor_id: self.actor_id.clone(),
            request_id,
            rgb: vec![encode_image(ImageCodec::Lz4, rgb, height, width, 3)?],
        }
        .encode_to_vec();
        // Overload replies do not use up attempts, but the whole wait stays
        // within what the attempts would have taken.
        let budget = Instant::now() + self.timeout * self.attempts;
        let mut attempt = 0;
        while attempt < self.attempts {
            attempt += 1;
            let replies = self
                .session
                .get(self.key.clone())
                .payload(payload.clone())
                .timeout(self.timeout)
                .wait()
                .map_err(|e| Error::Bus(e.to_string()))?;
            let mut overloaded = false;
            while let Ok(reply) = replies.recv() {
                let Ok(sample) = reply.result() else { continue };
                let Ok(r) = segdoom_proto::decode::<SegmentReply>(&sample.payload().to_bytes()) else {
                    tracing::warn!(key = %self.key, "an undecodable segment reply; waiting for another");
                    continue;
                };
                if r.request_id != request_id {
                    continue;
                }
                // An overloaded service (a full queue, a passed deadline)
                // is asked again, as one that did not answer is.
                if r.error.starts_with(OVERLOADED) {
                    tracing::warn!(key = %self.key, attempt, "{}", r.error);
                    overloaded = true;
                    break;
                }
                return mask_of(&r, height, width);
            }
            if overloaded && Instant::now() < budget {
                attempt -= 1;
                std::thread::sleep(Duration::from_millis(50 + self.next_id.load(Ordering::Relaxed) % 200));
                continue;
            }
            tracing::warn!(
                key = %self.key,
                attempt,
                attempts = self.attempts,
                "no mask from the segmentation service within {:.1} s: is `segdoom segmenter serve --run {}` \
                 running and reachable?",
                self.timeout.as_secs_f64(),
                segdoom_common::keys::parse(self.key.as_str()).map_or("RUN", |k| k.run)
            );
        }
        Err(Error::Segment(format!(
            "the segmentation service on {} did not answer (or was overloaded for) {} requests of {:.1} s each; \
             start `segdoom segmenter serve` for this run, or set ss_source = \"ground_truth\"",
            self.key,
            self.attempts,
            self.timeout.as_secs_f64()
        )))
    }
}

/// How the segmentation service's errors for an overload begin (a full
/// queue, a passed deadline): worth asking again, unlike a refused frame.
pub const OVERLOADED: &str = "segmenter overloaded";

fn mask_of(r: &SegmentReply, height: u32, width: u32) -> Result<Vec<u8>> {
    if !r.error.is_empty() {
        return Err(Error::Segment(format!("the segmentation service refused the frame: {}", r.error)));
    }
    let [m] = r.masks.as_slice() else {
        return Err(Error::Segment(format!("{} masks for one frame", r.masks.len())));
    };
    let classes = segdoom_common::classes::NUM_CLASSES as u32;
    if !(1..=classes).contains(&m.num_classes) {
        return Err(Error::Segment(format!("a mask of {} classes; segdoom has {classes}", m.num_classes)));
    }
    if (m.height, m.width, m.channels) != (height, width, 1) {
        return Err(Error::Segment(format!(
            "a {}x{}x{} mask for a {width}x{height} frame",
            m.width, m.height, m.channels
        )));
    }
    let mut out = vec![0u8; (height * width) as usize];
    segdoom_codec::decode_frame(m, &mut out)?;
    Ok(out)
}
