//! Masks from the segmentation service (`ss_source = "model"`): the actor
//! sends each RGB frame to `segdoom/<run>/segment` and acts on the predicted
//! mask, as the thesis' real-time agents did (there with one DeepLabV3 copy
//! per environment; here one batched service for every actor).

use std::time::Duration;

use prost::Message;

use segdoom_codec::{ImageCodec, encode_image};
use segdoom_common::keys::{self, RunId};
use segdoom_proto::v1::{SegmentReply, SegmentRequest};

use crate::{Error, Result};
use segdoom_common::ask::{Service, Verdict};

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
    service: Service,
}

impl std::fmt::Debug for SegmentClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = &self.service;
        f.debug_struct("SegmentClient").field("key", &s.key.as_str()).field("timeout", &s.timeout).finish()
    }
}

/// Two handles are the same service when they ask the same key.
impl PartialEq for SegmentClient {
    fn eq(&self, other: &Self) -> bool {
        self.service.key == other.service.key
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
        let key = keys::segment(run).map_err(|e| Error::Bus(e.to_string()))?;
        Ok(Self { service: Service::new(session, key, actor_id, timeout, attempts) })
    }

    /// The predicted mask (`height x width` class ids) of one RGB frame
    /// (`height x width x 3`).
    pub fn segment(&self, rgb: &[u8], height: u32, width: u32) -> Result<Vec<u8>> {
        let s = &self.service;
        let request_id = s.request_id();
        let payload = SegmentRequest {
            actor_id: s.actor_id.clone(),
            request_id,
            rgb: vec![encode_image(ImageCodec::Lz4, rgb, height, width, 3)?],
        }
        .encode_to_vec();
        // Overload replies do not use up attempts, but the whole wait stays
        // within what the attempts would have taken.
        let judge = |bytes: &[u8]| {
            let Ok(r) = segdoom_proto::decode::<SegmentReply>(bytes) else {
                tracing::warn!(key = %s.key, "an undecodable segment reply; waiting for another");
                return Verdict::Skip;
            };
            if r.request_id != request_id {
                return Verdict::Skip;
            }
            // An overloaded service (a full queue, a passed deadline) is
            // asked again, as one that did not answer is.
            if r.error.starts_with(OVERLOADED) {
                tracing::warn!(key = %s.key, "{}", r.error);
                return Verdict::Again(r.error);
            }
            Verdict::Done(mask_of(&r, height, width))
        };
        let silent = |attempt| {
            tracing::warn!(
                key = %s.key,
                attempt,
                attempts = s.attempts,
                "no mask from the segmentation service within {:.1} s: is `segdoom segmenter serve --run {}` \
                 running and reachable?",
                s.timeout.as_secs_f64(),
                segdoom_common::keys::parse(s.key.as_str()).map_or("RUN", |k| k.run)
            );
        };
        if let Ok(mask) = s.ask(&payload, Duration::from_millis(50 + request_id % 200), judge, silent)? {
            return mask;
        }
        Err(Error::Segment(format!(
            "the segmentation service on {} did not answer (or was overloaded for) {} requests of {:.1} s each; \
             start `segdoom segmenter serve` for this run, or set ss_source = \"ground_truth\"",
            s.key,
            s.attempts,
            s.timeout.as_secs_f64()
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
