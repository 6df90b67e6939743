//! Central inference (`inference = "central"` in `[actor]`), as SEED RL
//! does it: actors send the observations their environments wait on to
//! `segdoom/<run>/act`, and one service in the learner's process answers
//! every actor's requests with batched forward passes, on the learner's
//! device. For hosts whose actors have no spare CPU, or where the GPU sits
//! with the learner.
//!
//! What stays with the actor, so the rollouts on the wire and the learner
//! are the same as with local inference:
//! - sampling: a reply carries the log-probabilities of every action, and
//!   the actor samples (or takes the argmax) with its own per-env
//!   generators, so a seed picks the same actions locally and centrally;
//! - recurrent state: a request carries each env's LSTM state before the
//!   step and its episode starts, the reply the states after it, so the
//!   service keeps nothing per actor and a restarted service loses nothing;
//! - weights: the actor still applies every `PolicyWeights` (its version,
//!   its checks and the learner lineage rules are unchanged) and asks for
//!   at least that version; the service answers "behind" until it has it,
//!   and the reply names the weights it used, which the rollout step
//!   records, so sync mode stays on-policy.

use std::time::Duration;

use prost::Message;
use serde::{Deserialize, Serialize};

use segdoom_codec::{ImageCodec, encode_image};
use segdoom_common::ask::{Service, Verdict};
use segdoom_common::keys::{self, RunId};
use segdoom_policy::{NetworkSpec, Representation};
use segdoom_proto::v1::{ActReply, ActRequest};

use crate::obs::EnvObs;
use crate::outputs::Outputs;
use crate::{Error, Result};

/// Where an actor's forward passes run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InferenceMode {
    /// In the actor, on its own copy of the weights.
    #[default]
    Local,
    /// On the learner's process (`segdoom/<run>/act`), batched over every
    /// actor.
    Central,
}

/// How the service's "not these weights yet" errors begin: the actor asks
/// again (the weights are on their way).
pub const BEHIND: &str = "inference service behind";
/// How the service's errors for a full queue or a passed deadline begin:
/// worth asking again, unlike a refused request.
pub const OVERLOADED: &str = "inference service overloaded";
/// What a stopping service answers what it still holds.
pub const STOPPING: &str = "inference service stopping";

/// The most observations one request may carry (an actor has at most 64
/// environments).
pub const MAX_OBSERVATIONS: usize = 64;

/// A handle on the central inference service, for one actor.
pub struct Client {
    service: Service,
}

impl Client {
    /// A client of `run`'s service; each request waits up to `timeout` and
    /// is tried `attempts` times ("behind" and "overloaded" answers do not
    /// use attempts up, within the time the attempts would have taken).
    pub fn new(
        session: &zenoh::Session,
        run: &RunId,
        actor_id: &str,
        timeout: Duration,
        attempts: u32,
    ) -> Result<Self> {
        let key = keys::act(run).map_err(|e| Error::Bus(e.to_string()))?;
        Ok(Self { service: Service::new(session, key, actor_id, timeout, attempts) })
    }

    /// The service's outputs for `obs` (with `starts` and, recurrent, the
    /// rows' LSTM states before the step), from weights at `at` or newer.
    pub(crate) fn act(
        &self,
        spec: &NetworkSpec,
        obs: &[&EnvObs],
        starts: &[bool],
        states: Option<(&[f32], &[f32])>,
        at: (u64, u64),
    ) -> Result<Outputs> {
        let s = &self.service;
        let request_id = s.request_id();
        let payload = request(spec, &s.actor_id, request_id, obs, starts, states, at)?.encode_to_vec();
        // "Behind" (weights on their way) and "overloaded" answers are
        // asked again without using an attempt up.
        let judge = |bytes: &[u8]| {
            let Ok(r) = segdoom_proto::decode::<ActReply>(bytes) else {
                tracing::warn!(key = %s.key, "an undecodable act reply; waiting for another");
                return Verdict::Skip;
            };
            if r.request_id != request_id {
                return Verdict::Skip;
            }
            if r.error.starts_with(BEHIND) || r.error.starts_with(OVERLOADED) || r.error.starts_with(STOPPING) {
                tracing::debug!(key = %s.key, "{}", r.error);
                return Verdict::Again(r.error);
            }
            Verdict::Done(outputs_of(r, spec, obs.len(), at))
        };
        let silent = |attempt| {
            tracing::warn!(
                key = %s.key,
                attempt,
                attempts = s.attempts,
                "no answer from the inference service within {:.1} s: is this run's learner running \
                 (it serves central inference)?",
                s.timeout.as_secs_f64()
            );
        };
        let last = match s.ask(&payload, Duration::from_millis(2), judge, silent)? {
            Ok(outputs) => return outputs,
            Err(last) => last,
        };
        Err(Error::Bus(format!(
            "the central inference service on {} gave no outputs within {} attempts of {:.1} s (last: {last}); \
             start this run's learner, or set inference = \"local\" in [actor]",
            s.key,
            s.attempts,
            s.timeout.as_secs_f64()
        )))
    }
}

/// The request for `obs`: image inputs as LZ4 frames of their planes.
pub fn request(
    spec: &NetworkSpec,
    actor_id: &str,
    request_id: u64,
    obs: &[&EnvObs],
    starts: &[bool],
    states: Option<(&[f32], &[f32])>,
    at: (u64, u64),
) -> Result<ActRequest> {
    let mut req = ActRequest {
        actor_id: actor_id.to_string(),
        request_id,
        min_epoch: at.0,
        min_version: at.1,
        episode_starts: starts.to_vec(),
        ..ActRequest::default()
    };
    if spec.representation == Representation::Vector {
        req.vectors = obs.iter().flat_map(|o| o.vector.iter().copied()).collect();
    } else {
        let (rows, width) = (spec.channels() * spec.height, spec.width);
        for o in obs {
            req.inputs.push(encode_image(ImageCodec::Lz4, &o.input, rows, width, 1)?);
        }
    }
    if let Some((h, c)) = states {
        req.lstm_h = h.to_vec();
        req.lstm_c = c.to_vec();
    }
    Ok(req)
}

/// A reply checked against what was asked: `n` observations of `spec`,
/// from weights at `at` or newer.
fn outputs_of(r: ActReply, spec: &NetworkSpec, n: usize, at: (u64, u64)) -> Result<Outputs> {
    let bad = |why: String| Err(Error::Bus(format!("the central inference service's reply: {why}")));
    if !r.error.is_empty() {
        return bad(format!("refused: {}", r.error));
    }
    let actions = spec.num_actions as usize;
    let hidden = if spec.is_recurrent() { spec.lstm_hidden as usize } else { 0 };
    if r.num_actions as usize != actions || r.log_probs.len() != n * actions || r.values.len() != n {
        return bad(format!(
            "{} log-probs of {} actions and {} values for {n} observations of {actions} actions",
            r.log_probs.len(),
            r.num_actions,
            r.values.len()
        ));
    }
    if r.lstm_h.len() != n * hidden || r.lstm_c.len() != n * hidden {
        return bad(format!("LSTM states of {} and {} floats, {} wanted", r.lstm_h.len(), r.lstm_c.len(), n * hidden));
    }
    if (r.epoch, r.version) < at {
        return bad(format!("weights {}.{} older than the {}.{} asked for", r.epoch, r.version, at.0, at.1));
    }
    let finite = |v: &[f32]| v.iter().all(|x| !x.is_nan() && *x != f32::INFINITY);
    if !finite(&r.log_probs) || !finite(&r.values) || !finite(&r.lstm_h) || !finite(&r.lstm_c) {
        return bad("non-finite outputs".into());
    }
    Ok(Outputs {
        log_probs: r.log_probs,
        values: r.values,
        next_h: r.lstm_h,
        next_c: r.lstm_c,
        at: (r.epoch, r.version),
    })
}
