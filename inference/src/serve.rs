//! The central inference service (`inference = "central"` in `[actor]`),
//! run in the learner's process: every actor's requests on
//! `segdoom/<run>/act` answered with batched forward passes of the newest
//! weights the run's learner published (see [`crate::client`] for what stays
//! with the actor). Batching, bounds, deadlines and refusals are
//! `segdoom_common::batching`'s, as the segmentation service's.

use std::time::Duration;

use prost::Message;
use serde::Serialize;
use zenoh::Wait;
use zenoh::bytes::ZBytes;

use segdoom_codec::decode_frame;
use segdoom_common::batching;
use segdoom_common::keys::{self, RunId};
use segdoom_common::shutdown::Shutdown;
use segdoom_policy::{NetworkSpec, Representation};
use segdoom_proto::v1::{ActReply, ActRequest, EncodedFrame};

use crate::acting::{Acting, PolicyKind};
use crate::client::{BEHIND, MAX_OBSERVATIONS, OVERLOADED, STOPPING};
use crate::inbox::{WeightsSlot, query_latest};
use crate::obs::EnvObs;
use crate::{Error, Result};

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

/// One admitted request.
struct Request {
    request_id: u64,
    actor_id: String,
    min: (u64, u64),
    obs: Vec<EnvObs>,
    starts: Vec<bool>,
    h: Vec<f32>,
    c: Vec<f32>,
}

type Pending = batching::Pending<Request>;

/// What a queued request costs beyond its payload (the query itself).
const QUERY_OVERHEAD: usize = 256;

/// Serves central inference for `config.run` on `segdoom/<run>/act` until
/// `shutdown`, with the newest weights the run's learner published (it
/// follows `segdoom/<run>/weights` and asks `weights/latest` at start).
/// Blocking; the network lives on this thread.
pub fn serve(session: &zenoh::Session, config: &ServeConfig, shutdown: &Shutdown) -> Result<ServeReport> {
    let bus = |e: zenoh::Error| Error::Bus(e.to_string());
    let acting = Acting::new(PolicyKind::Network, &config.spec, &config.device, 0, false)?;
    let slot = WeightsSlot::default();
    let inbox = slot.clone();
    let _weights = session
        .declare_subscriber(keys::weights(&config.run).map_err(|e| Error::Bus(e.to_string()))?)
        .callback(move |sample| inbox.put(sample.payload().to_bytes().into_owned()))
        .wait()
        .map_err(bus)?;
    let key = keys::act(&config.run).map_err(|e| Error::Bus(e.to_string()))?;
    let limits = batching::Limits {
        max_items: config.max_batch,
        // Observations are bounded per request (MAX_OBSERVATIONS); a batch
        // closes on their count alone.
        max_bytes: usize::MAX,
        max_wait: config.max_wait,
        queue_bytes: config.queue_bytes,
        overhead: QUERY_OVERHEAD,
        request_timeout: config.request_timeout,
    };
    let refusals = batching::Refusals {
        // A refused query is dropped, which ends its asker's get at once
        // with no reply (the client then asks again).
        queue_full: None,
        deadline_passed: format!("{OVERLOADED}: waited past its deadline"),
        stopping: format!("{STOPPING}: the learner is stopping"),
    };
    let protocol = batching::Protocol { peek_id: peek_request_id, error_reply };
    let server = batching::Server::declare(session, key.clone(), "inference", limits, refusals, protocol)?;
    if let Some(latest) = query_latest(session, &config.run, Duration::from_millis(500), (0, 0))?.into_iter().next() {
        slot.put(latest);
    }
    tracing::info!(key = %key, device = %config.device, max_batch = config.max_batch,
        max_wait_ms = config.max_wait.as_secs_f64() * 1e3, "central inference ready");
    let mut worker = Inference { acting, slot, config, report: ServeReport::default() };
    let counts = server.run(&mut worker, shutdown)?;
    let mut report = worker.report;
    report.malformed = counts.malformed;
    report.overloaded = counts.expired + counts.refused;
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

/// The service's side of the batching loop: the network, its weights inbox
/// and what it did.
struct Inference<'a> {
    acting: Acting,
    slot: WeightsSlot,
    config: &'a ServeConfig,
    report: ServeReport,
}

impl Inference<'_> {
    /// Applies the newest weights message, if one came.
    fn apply(&mut self) {
        if let Some(bytes) = self.slot.take() {
            match self.acting.apply(self.config.run.as_str(), &bytes) {
                Ok(v) => tracing::debug!(version = v, "central inference: new weights"),
                Err(e) => {
                    self.report.weights_rejected += 1;
                    tracing::warn!(error = %e, "central inference ignored a PolicyWeights message");
                }
            }
        }
    }
}

impl batching::Worker for Inference<'_> {
    type Request = Request;
    type Error = Error;

    fn admit(&mut self, payload: ZBytes) -> std::result::Result<Request, (u64, String)> {
        admit(&payload, &self.config.spec).map_err(|(request_id, why)| {
            tracing::warn!(request_id, "bad act request: {why}");
            (request_id, format!("bad request: {why}"))
        })
    }

    fn size(&self, request: &Request) -> (usize, usize) {
        (request.obs.len(), 0)
    }

    fn request_id(&self, request: &Request) -> u64 {
        request.request_id
    }

    fn idle(&mut self, _counts: &batching::Counts) {
        self.apply();
    }

    fn answer(&mut self, batch: Vec<Pending>) -> Result<()> {
        self.apply();
        let at = self.acting.at();
        let (ready, behind): (Vec<Pending>, Vec<Pending>) = batch.into_iter().partition(|p| p.request.min <= at);
        for p in &behind {
            self.report.behind += 1;
            let min = p.request.min;
            let why = format!("{BEHIND}: it has weights {}.{}, {}.{} asked for", at.0, at.1, min.0, min.1);
            batching::reply(&p.query, error_reply(p.request.request_id, &why));
        }
        if ready.is_empty() {
            return Ok(());
        }
        if ready.iter().any(|p| p.request.actor_id != ready[0].request.actor_id) {
            self.report.multi_actor_batches += 1;
        }
        answer(&self.acting, ready, &mut self.report)?;
        self.report.at = at;
        Ok(())
    }
}

/// One forward pass over every request of `ready`, each answered with its
/// rows.
fn answer(acting: &Acting, ready: Vec<Pending>, report: &mut ServeReport) -> Result<()> {
    let obs: Vec<&EnvObs> = ready.iter().flat_map(|p| p.request.obs.iter()).collect();
    let starts: Vec<bool> = ready.iter().flat_map(|p| p.request.starts.iter().copied()).collect();
    let recurrent = acting.is_recurrent();
    let (h, c): (Vec<f32>, Vec<f32>) = if recurrent {
        (
            ready.iter().flat_map(|p| p.request.h.iter().copied()).collect(),
            ready.iter().flat_map(|p| p.request.c.iter().copied()).collect(),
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
                batching::reply(&p.query, error_reply(p.request.request_id, &format!("the network failed: {e}")));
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
        let n = p.request.obs.len();
        let r = ActReply {
            request_id: p.request.request_id,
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
        batching::reply(&p.query, r.encode_to_vec());
    }
    Ok(())
}

/// Decodes and checks a request against `spec`: the request, or its id
/// (0 where it has none) and why not.
fn admit(payload: &ZBytes, spec: &NetworkSpec) -> std::result::Result<Request, (u64, String)> {
    let decoded = segdoom_proto::decode::<ActRequest>(&payload.to_bytes()).map_err(|e| (0, e.to_string()));
    let (req, obs) = decoded.and_then(|r| check(r, spec))?;
    Ok(Request {
        request_id: req.request_id,
        actor_id: req.actor_id,
        min: (req.min_epoch, req.min_version),
        starts: if req.episode_starts.is_empty() { vec![false; obs.len()] } else { req.episode_starts },
        obs,
        h: req.lstm_h,
        c: req.lstm_c,
    })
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

/// An error answer to request `request_id`, encoded.
fn error_reply(request_id: u64, error: &str) -> Vec<u8> {
    ActReply { request_id, error: error.into(), ..ActReply::default() }.encode_to_vec()
}

/// The request id of a request's payload, or 0 where it has none.
fn peek_request_id(payload: &ZBytes) -> u64 {
    segdoom_proto::decode::<ActRequest>(&payload.to_bytes()).map_or(0, |r| r.request_id)
}

#[cfg(test)]
mod tests;
