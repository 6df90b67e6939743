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

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::RecvTimeoutError;
use std::time::{Duration, Instant};

use prost::Message;
use serde::{Deserialize, Serialize};
use zenoh::Wait;

use segdoom_codec::{ImageCodec, decode_frame, encode_image};
use segdoom_common::keys::{self, RunId};
use segdoom_common::queue::byte_queue;
use segdoom_common::shutdown::Shutdown;
use segdoom_policy::{NetworkSpec, Representation};
use segdoom_proto::v1::{ActReply, ActRequest, EncodedFrame};

use crate::acting::{Acting, Outputs, PolicyKind};
use crate::ask::{Service, Verdict};
use crate::env::EnvObs;
use crate::service::{WeightsSlot, query_latest};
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

/// The service's settings.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// The run whose actors it serves.
    pub run: RunId,
    /// The network every actor of the run acts with.
    pub spec: NetworkSpec,
    /// Inference device: `cpu`, `cuda`, `cuda:N` or `auto`.
    pub device: String,
    /// A batch closes at this many observations...
    pub max_batch: usize,
    /// ...or this long after its first request arrived.
    pub max_wait: Duration,
    /// Bytes of requests it holds before it refuses more.
    pub queue_bytes: usize,
    /// A request older than this when its batch forms is answered
    /// "overloaded" instead (its actor has asked again by then).
    pub request_timeout: Duration,
}

impl ServeConfig {
    /// The defaults for `run`'s `spec`: batches of up to 256 observations
    /// within 1 ms, 64 MiB of requests, 4 s per request.
    pub fn new(run: RunId, spec: NetworkSpec, device: &str) -> Self {
        Self {
            run,
            spec,
            device: device.to_string(),
            max_batch: 256,
            max_wait: Duration::from_millis(1),
            queue_bytes: 64 << 20,
            request_timeout: Duration::from_secs(4),
        }
    }
}

/// What the service did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ServeReport {
    /// Requests answered with outputs.
    pub requests: u64,
    /// Observations in them.
    pub observations: u64,
    /// Forward passes.
    pub batches: u64,
    /// The most observations in one forward pass.
    pub largest_batch: usize,
    /// Requests whose observations came from more than one actor's batch.
    pub multi_actor_batches: u64,
    /// Malformed requests (answered with why).
    pub malformed: u64,
    /// Requests for weights it did not have yet.
    pub behind: u64,
    /// Requests refused for a full queue or answered past their deadline.
    pub overloaded: u64,
    /// Weights messages it did not apply (see the log).
    pub weights_rejected: u64,
    /// The `(epoch, version)` it served last.
    pub at: (u64, u64),
}

struct Queued {
    query: zenoh::query::Query,
    received: Instant,
}

/// One admitted request.
struct Pending {
    query: zenoh::query::Query,
    request_id: u64,
    actor_id: String,
    min: (u64, u64),
    obs: Vec<EnvObs>,
    starts: Vec<bool>,
    h: Vec<f32>,
    c: Vec<f32>,
}

/// Serves central inference for `config.run` on `segdoom/<run>/act` until
/// `shutdown`, with the newest weights the run's learner published (it
/// follows `segdoom/<run>/weights` and asks `weights/latest` at start).
/// Blocking; the network lives on this thread.
pub fn serve(session: &zenoh::Session, config: &ServeConfig, shutdown: &Shutdown) -> Result<ServeReport> {
    let bus = |e: zenoh::Error| Error::Bus(e.to_string());
    let mut acting = Acting::new(PolicyKind::Network, &config.spec, &config.device, 0, false)?;
    let slot = WeightsSlot::default();
    let inbox = slot.clone();
    let _weights = session
        .declare_subscriber(keys::weights(&config.run).map_err(|e| Error::Bus(e.to_string()))?)
        .callback(move |sample| inbox.put(sample.payload().to_bytes().into_owned()))
        .wait()
        .map_err(bus)?;
    let (tx, rx) = byte_queue::<Queued>(config.queue_bytes);
    let refused = Arc::new(AtomicU64::new(0));
    let refusals = refused.clone();
    let key = keys::act(&config.run).map_err(|e| Error::Bus(e.to_string()))?;
    let queryable = session
        .declare_queryable(key.clone())
        .callback(move |query| {
            // On zenoh's threads: queue and return. A refused query is
            // dropped, which ends its asker's get at once with no reply
            // (the client then asks again).
            let bytes = query.payload().map_or(0, zenoh::bytes::ZBytes::len) + 256;
            if !tx.send(Queued { query, received: Instant::now() }, bytes) {
                refusals.fetch_add(1, Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(bus)?;
    if let Some(latest) = query_latest(session, &config.run, Duration::from_millis(500), (0, 0))?.into_iter().next() {
        slot.put(latest);
    }
    tracing::info!(key = %key, device = %config.device, max_batch = config.max_batch,
        max_wait_ms = config.max_wait.as_secs_f64() * 1e3, "central inference ready");
    let mut report = ServeReport::default();
    let apply = |acting: &mut Acting, report: &mut ServeReport| {
        if let Some(bytes) = slot.take() {
            match acting.apply(config.run.as_str(), &bytes) {
                Ok(v) => tracing::debug!(version = v, "central inference: new weights"),
                Err(e) => {
                    report.weights_rejected += 1;
                    tracing::warn!(error = %e, "central inference ignored a PolicyWeights message");
                }
            }
        }
    };
    while !shutdown.is_triggered() {
        let first = match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(q) => q,
            Err(RecvTimeoutError::Timeout) => {
                apply(&mut acting, &mut report);
                continue;
            }
            Err(RecvTimeoutError::Disconnected) => break,
        };
        let deadline = first.received + config.max_wait;
        let mut batch = Vec::new();
        let mut observations = 0;
        let mut next = Some(first);
        while let Some(q) = next.take() {
            if q.received.elapsed() > config.request_timeout {
                report.overloaded += 1;
                reply_error(&q.query, peek_request_id(&q.query), &format!("{OVERLOADED}: waited past its deadline"));
            } else {
                match admit(q, &config.spec) {
                    Ok(p) => {
                        observations += p.obs.len();
                        batch.push(p);
                    }
                    Err(()) => report.malformed += 1,
                }
            }
            if observations >= config.max_batch.max(1) {
                break;
            }
            // Past the deadline, what already waits still joins.
            next = rx.recv_timeout(deadline.saturating_duration_since(Instant::now())).ok();
        }
        apply(&mut acting, &mut report);
        let at = acting.at();
        let (ready, behind): (Vec<Pending>, Vec<Pending>) = batch.into_iter().partition(|p| p.min <= at);
        for p in &behind {
            report.behind += 1;
            let why = format!("{BEHIND}: it has weights {}.{}, {}.{} asked for", at.0, at.1, p.min.0, p.min.1);
            reply_error(&p.query, p.request_id, &why);
        }
        if ready.is_empty() {
            continue;
        }
        if ready.iter().any(|p| p.actor_id != ready[0].actor_id) {
            report.multi_actor_batches += 1;
        }
        answer(&acting, ready, &mut report)?;
        report.at = at;
    }
    drop(queryable);
    while let Ok(q) = rx.recv_timeout(Duration::ZERO) {
        reply_error(&q.query, peek_request_id(&q.query), &format!("{STOPPING}: the learner is stopping"));
    }
    report.overloaded += refused.load(Ordering::Relaxed);
    tracing::info!(
        requests = report.requests,
        observations = report.observations,
        batches = report.batches,
        largest_batch = report.largest_batch,
        malformed = report.malformed,
        behind = report.behind,
        overloaded = report.overloaded,
        "central inference stopped"
    );
    Ok(report)
}

/// One forward pass over every request of `ready`, each answered with its
/// rows.
fn answer(acting: &Acting, ready: Vec<Pending>, report: &mut ServeReport) -> Result<()> {
    let obs: Vec<&EnvObs> = ready.iter().flat_map(|p| p.obs.iter()).collect();
    let starts: Vec<bool> = ready.iter().flat_map(|p| p.starts.iter().copied()).collect();
    let recurrent = acting.is_recurrent();
    let (h, c): (Vec<f32>, Vec<f32>) = if recurrent {
        (
            ready.iter().flat_map(|p| p.h.iter().copied()).collect(),
            ready.iter().flat_map(|p| p.c.iter().copied()).collect(),
        )
    } else {
        Default::default()
    };
    let out = match acting.evaluate(&obs, &starts, recurrent.then_some((&h, &c))) {
        Ok(out) => out,
        Err(e) => {
            // The network failed: every request hears why, and the learner
            // goes on (its actors fail their steps and are told).
            for p in &ready {
                reply_error(&p.query, p.request_id, &format!("the network failed: {e}"));
            }
            tracing::error!(error = %e, "central inference: the forward pass failed");
            return Ok(());
        }
    };
    let Some(spec) = acting.spec() else { return Ok(()) };
    let (actions, hidden) = (spec.num_actions as usize, if recurrent { spec.lstm_hidden as usize } else { 0 });
    report.batches += 1;
    report.largest_batch = report.largest_batch.max(obs.len());
    let mut row = 0;
    for p in ready {
        let n = p.obs.len();
        let r = ActReply {
            request_id: p.request_id,
            error: String::new(),
            epoch: out.at.0,
            version: out.at.1,
            num_actions: actions as u32,
            log_probs: out.log_probs[row * actions..(row + n) * actions].to_vec(),
            values: out.values[row..row + n].to_vec(),
            lstm_h: out.next_h.get(row * hidden..(row + n) * hidden).unwrap_or_default().to_vec(),
            lstm_c: out.next_c.get(row * hidden..(row + n) * hidden).unwrap_or_default().to_vec(),
        };
        row += n;
        report.requests += 1;
        report.observations += n as u64;
        reply(&p.query, &r);
    }
    Ok(())
}

/// Decodes and checks a request against `spec`, or answers it with why.
fn admit(mut q: Queued, spec: &NetworkSpec) -> std::result::Result<Pending, ()> {
    let payload = q.query.payload_mut().map(std::mem::take).unwrap_or_default();
    let decoded = segdoom_proto::decode::<ActRequest>(&payload.to_bytes()).map_err(|e| (0, e.to_string()));
    match decoded.and_then(|r| check(r, spec)) {
        Ok((req, obs)) => Ok(Pending {
            query: q.query,
            request_id: req.request_id,
            actor_id: req.actor_id,
            min: (req.min_epoch, req.min_version),
            starts: if req.episode_starts.is_empty() { vec![false; obs.len()] } else { req.episode_starts },
            obs,
            h: req.lstm_h,
            c: req.lstm_c,
        }),
        Err((request_id, why)) => {
            tracing::warn!(request_id, "bad act request: {why}");
            reply_error(&q.query, request_id, &format!("bad request: {why}"));
            Err(())
        }
    }
}

/// A request's observations, once every field fits `spec`.
fn check(req: ActRequest, spec: &NetworkSpec) -> std::result::Result<(ActRequest, Vec<EnvObs>), (u64, String)> {
    let id = req.request_id;
    let fail = |why: String| Err((id, why));
    let obs: Vec<EnvObs> = if spec.representation == Representation::Vector {
        let dim = spec.obs_dim as usize;
        if !req.inputs.is_empty() || dim == 0 || !req.vectors.len().is_multiple_of(dim) {
            return fail(format!(
                "{} floats and {} images for {dim}-float vectors",
                req.vectors.len(),
                req.inputs.len()
            ));
        }
        if req.vectors.iter().any(|x| !x.is_finite()) {
            return fail("non-finite observation".into());
        }
        req.vectors.chunks_exact(dim).map(|v| EnvObs { vector: v.to_vec(), ..EnvObs::default() }).collect()
    } else {
        let (rows, width) = (spec.channels() * spec.height, spec.width);
        if !req.vectors.is_empty() {
            return fail("vector inputs for an image network".into());
        }
        let mut obs = Vec::with_capacity(req.inputs.len());
        for f in &req.inputs {
            obs.push(EnvObs { input: image_of(f, rows, width).map_err(|why| (id, why))?, ..EnvObs::default() });
        }
        obs
    };
    let n = obs.len();
    if !(1..=MAX_OBSERVATIONS).contains(&n) {
        return fail(format!("{n} observations: send 1 to {MAX_OBSERVATIONS}"));
    }
    if !req.episode_starts.is_empty() && req.episode_starts.len() != n {
        return fail(format!("{} episode starts for {n} observations", req.episode_starts.len()));
    }
    let hidden = if spec.is_recurrent() { spec.lstm_hidden as usize } else { 0 };
    if req.lstm_h.len() != n * hidden || req.lstm_c.len() != n * hidden {
        return fail(format!(
            "LSTM states of {} and {} floats, {} wanted",
            req.lstm_h.len(),
            req.lstm_c.len(),
            n * hidden
        ));
    }
    if req.lstm_h.iter().chain(&req.lstm_c).any(|x| !x.is_finite()) {
        return fail("non-finite LSTM state".into());
    }
    Ok((req, obs))
}

/// An image input: a `rows x width x 1` frame (the network's planes
/// stacked), decoded with its header checked first.
fn image_of(f: &EncodedFrame, rows: u32, width: u32) -> std::result::Result<Vec<u8>, String> {
    if (f.height, f.width, f.channels, f.num_classes) != (rows, width, 1, 0) {
        return Err(format!(
            "a {}x{}x{} frame ({} classes); this network reads {rows}x{width}x1 images",
            f.height, f.width, f.channels, f.num_classes
        ));
    }
    let mut out = vec![0; rows as usize * width as usize];
    decode_frame(f, &mut out).map_err(|e| e.to_string())?;
    Ok(out)
}

fn reply(query: &zenoh::query::Query, message: &ActReply) {
    if let Err(e) = query.reply(query.key_expr().clone(), message.encode_to_vec()).wait() {
        tracing::warn!("cannot reply to an act request: {e}");
    }
}

fn reply_error(query: &zenoh::query::Query, request_id: u64, error: &str) {
    reply(query, &ActReply { request_id, error: error.into(), ..ActReply::default() });
}

/// The request id of a query's request, or 0 where it has none.
fn peek_request_id(query: &zenoh::query::Query) -> u64 {
    query.payload().and_then(|p| segdoom_proto::decode::<ActRequest>(&p.to_bytes()).ok()).map_or(0, |r| r.request_id)
}

#[cfg(test)]
mod tests {
    use super::*;
    use segdoom_common::bus::{BusArgs, free_loopback_endpoint};
    use segdoom_policy::Policy;

    fn sessions() -> (zenoh::Session, zenoh::Session) {
        let ep = free_loopback_endpoint().unwrap();
        let server = zenoh::open(BusArgs::loopback(vec![ep.clone()], vec![]).zenoh_config().unwrap()).wait().unwrap();
        let actor = zenoh::open(BusArgs::loopback(vec![], vec![ep]).zenoh_config().unwrap()).wait().unwrap();
        (server, actor)
    }

    fn observations(spec: &NetworkSpec, n: usize, t: usize) -> Vec<EnvObs> {
        (0..n)
            .map(|e| {
                if spec.representation == Representation::Vector {
                    let vector =
                        (0..spec.obs_dim as usize).map(|k| ((e * 7 + t * 3 + k) as f32 * 0.37).sin()).collect();
                    EnvObs { vector, ..EnvObs::default() }
                } else {
                    let len = (spec.channels() * spec.height * spec.width) as usize;
                    // Masks and frames with runs, as the engine's are.
                    let input = (0..len).map(|j| ((j / 13 + e * 5 + t * 11) % 9) as u8 * 3).collect();
                    EnvObs { input, ..EnvObs::default() }
                }
            })
            .collect()
    }

    /// Central and local inference on the same weights give the same
    /// actions, log-probs, values and LSTM states, for two actors whose
    /// requests share the service's batches; the service answers "behind"
    /// until it has the weights the actors hold, and refuses bad requests
    /// with why.
    #[test]
    fn central_inference_equals_local_on_the_same_weights() {
        let specs = [
            NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 40),
            NetworkSpec::thesis(Representation::RgbSs, 1).with_frame(36, 40),
            NetworkSpec::mlp(4, 3).with_lstm(8),
        ];
        for spec in specs {
            let (server, actor) = sessions();
            let run = RunId::new("central").unwrap();
            let trained = Policy::new(spec.clone(), tch::Device::Cpu, 99).unwrap();
            let weights = trained.to_weights_message("central", 3, 1).unwrap();
            let mut config = ServeConfig::new(run.clone(), spec.clone(), "cpu");
            // Long enough that the two actors' requests, sent in step with
            // each other, meet.
            config.max_wait = Duration::from_millis(30);
            let (stop, shutdown) = Shutdown::new();
            let report = std::thread::scope(|s| {
                let service = s.spawn(|| serve(&server, &config, &shutdown).unwrap());
                let publisher = actor.declare_publisher(keys::weights(&run).unwrap()).wait().unwrap();
                let actors: Vec<_> = (0..2u64)
                    .map(|a| {
                        let (actor, spec, weights, run) = (&actor, &spec, &weights, &run);
                        s.spawn(move || {
                            let mut local = Acting::new(PolicyKind::Network, spec, "cpu", 5 + a, false).unwrap();
                            let mut central = Acting::new(PolicyKind::Network, spec, "cpu", 5 + a, false).unwrap();
                            assert_eq!(local.apply("central", weights), Ok(3));
                            assert_eq!(central.apply("central", weights), Ok(3));
                            let client = Client::new(actor, run, &format!("a{a}"), Duration::from_secs(2), 3).unwrap();
                            central.use_central(client);
                            let envs = [0, 1, 2];
                            for t in 0..6 {
                                let obs = observations(spec, 3, t + 10 * a as usize);
                                let refs: Vec<&EnvObs> = obs.iter().collect();
                                let starts = [t == 0, false, t == 3];
                                let got = central.act(&envs, &refs, &starts).unwrap();
                                let want = local.act(&envs, &refs, &starts).unwrap();
                                for (k, (g, w)) in got.iter().zip(&want).enumerate() {
                                    let what = format!("{:?} actor {a} step {t} env {k}", spec.representation);
                                    assert_eq!((g.action, g.at), (w.action, (1, 3)), "{what}");
                                    assert!((g.log_prob - w.log_prob).abs() <= 1e-5, "{what}: {g:?} {w:?}");
                                    assert!((g.value - w.value).abs() <= 1e-5 * w.value.abs().max(1.0), "{what}");
                                    let (gs, ws) = (central.lstm_state(k), local.lstm_state(k));
                                    if let (Some(gs), Some(ws)) = (gs, ws) {
                                        for (x, y) in gs.h.iter().chain(&gs.c).zip(ws.h.iter().chain(&ws.c)) {
                                            assert!((x - y).abs() <= 1e-5, "{what}: LSTM state");
                                        }
                                    }
                                }
                            }
                            let obs = observations(spec, 2, 99);
                            let refs: Vec<&EnvObs> = obs.iter().collect();
                            let (g, w) = (central.values(&refs).unwrap(), local.values(&refs).unwrap());
                            assert!(
                                g.iter().zip(&w).all(|(x, y)| (x - y).abs() <= 1e-5 * y.abs().max(1.0)),
                                "{g:?} {w:?}"
                            );
                            let (g, w) = (
                                central.values_at(&[1, 2], &refs, &[false, true]).unwrap(),
                                local.values_at(&[1, 2], &refs, &[false, true]).unwrap(),
                            );
                            assert!(
                                g.iter().zip(&w).all(|(x, y)| (x - y).abs() <= 1e-5 * y.abs().max(1.0)),
                                "{g:?} {w:?}"
                            );
                        })
                    })
                    .collect();
                // The service has no weights yet: the actors' first
                // requests hear "behind" and ask again until these arrive.
                std::thread::sleep(Duration::from_millis(700));
                publisher.put(weights.clone()).wait().unwrap();
                let joined: Vec<_> = actors.into_iter().map(|a| a.join()).collect();
                if let Some(Err(panic)) = joined.into_iter().find(Result::is_err) {
                    // Stop the service first, so a failed check fails the
                    // test instead of hanging it.
                    stop.trigger();
                    std::panic::resume_unwind(panic);
                }
                // Malformed requests are answered with why.
                let key = keys::act(&run).unwrap();
                let ask = |payload: Vec<u8>| -> ActReply {
                    let replies =
                        actor.get(key.clone()).payload(payload).timeout(Duration::from_secs(2)).wait().unwrap();
                    let r = replies.recv().unwrap().into_result().unwrap();
                    segdoom_proto::decode::<ActReply>(&r.payload().to_bytes()).unwrap()
                };
                assert!(ask(b"\xff\xff garbage".to_vec()).error.starts_with("bad request"));
                let wrong = ActRequest {
                    request_id: 7,
                    inputs: vec![encode_image(ImageCodec::Lz4, &[0; 12], 3, 4, 1).unwrap()],
                    vectors: vec![0.5; 3],
                    ..ActRequest::default()
                };
                let r = ask(wrong.encode_to_vec());
                assert!(r.request_id == 7 && r.error.starts_with("bad request"), "{r:?}");
                stop.trigger();
                service.join().unwrap()
            });
            assert_eq!(report.at, (1, 3));
            assert!(report.behind >= 1, "the first requests came before the weights: {report:?}");
            assert_eq!(report.malformed, 2, "{report:?}");
            assert!(report.multi_actor_batches >= 1, "the actors' requests never shared a batch: {report:?}");
            assert!(report.largest_batch >= 6, "{report:?}");
            assert_eq!(report.requests, 2 * (6 + 2), "{report:?}");
        }
    }

    /// A request for newer weights than the service ever gets fails with
    /// a message that says what to do; so does a run with no service.
    #[test]
    fn no_service_or_one_left_behind_is_a_clear_error() {
        let spec = NetworkSpec::mlp(4, 2);
        let (server, actor) = sessions();
        let run = RunId::new("lonely").unwrap();
        let client = Client::new(&actor, &run, "a", Duration::from_millis(300), 2).unwrap();
        let obs = observations(&spec, 1, 0);
        let refs: Vec<&EnvObs> = obs.iter().collect();
        let err = client.act(&spec, &refs, &[false], None, (0, 0)).unwrap_err().to_string();
        assert!(err.contains("start this run's learner") && err.contains("inference = \"local\""), "{err}");
        let config = ServeConfig::new(run.clone(), spec.clone(), "cpu");
        let (stop, shutdown) = Shutdown::new();
        std::thread::scope(|s| {
            let service = s.spawn(|| serve(&server, &config, &shutdown).unwrap());
            std::thread::sleep(Duration::from_millis(700));
            // Version 0 (the seeded network) is served at once.
            let out = client.act(&spec, &refs, &[false], None, (0, 0));
            let behind = client.act(&spec, &refs, &[false], None, (1, 5));
            stop.trigger();
            let report = service.join().unwrap();
            let out = out.unwrap();
            assert_eq!((out.log_probs.len(), out.values.len(), out.at), (2, 1, (0, 0)));
            let err = behind.unwrap_err().to_string();
            assert!(err.contains(BEHIND) && err.contains("1.5 asked for"), "{err}");
            assert!(report.behind >= 2 && report.requests == 1, "{report:?}");
        });
    }
}
