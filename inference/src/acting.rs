//! How an actor picks actions: the policy network batched over its
//! environments (no-grad, eval-mode batch norm), or uniformly at random.
//! Weights from the bus replace the network only after every check passes.

use std::time::{Duration, Instant};

use segdoom_policy::obs::preprocess;
use segdoom_policy::{ActPrecision, Inference, LstmState, NetworkSpec, Policy, Representation, SplitMix64};
use segdoom_proto::v1::PolicyWeights;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::client::Client;
use crate::obs::EnvObs;
use crate::outputs::{Choice, LstmRows, Outputs};
use crate::{Error, Result};

/// Which policy acts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PolicyKind {
    /// The thesis network (or SB3's MLP for vectors), weights from the learner.
    #[default]
    Network,
    /// Uniformly random actions (benchmarks, exploration baselines).
    Random,
}

/// Why a `PolicyWeights` was not applied.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejected {
    /// Not a `PolicyWeights` message.
    #[error("not a PolicyWeights message: {0}")]
    Decode(String),
    /// Weights of another run.
    #[error("weights of run {0:?}")]
    OtherRun(String),
    /// Not newer than what acts now.
    #[error("version {got} is not newer than {current}")]
    Old {
        /// The offered version.
        got: u64,
        /// The version acting now.
        current: u64,
    },
    /// A network of another shape.
    #[error("network spec {0}")]
    Spec(String),
    /// The tensors do not load.
    #[error("weights do not load: {0}")]
    Weights(String),
    /// A NaN or an infinity in the tensors.
    #[error("non-finite weights (version {0})")]
    NonFinite(u64),
    /// Further ahead than any learner gets between two weights an actor
    /// sees: a rogue or corrupt version (u64::MAX would lock out every
    /// later real update).
    #[error("version {got} jumps more than {MAX_VERSION_JUMP} past {current}")]
    Jump {
        /// The offered version.
        got: u64,
        /// The version acting now.
        current: u64,
    },
    /// More than one learner start ahead: a rogue or corrupt epoch.
    #[error("epoch {got} is more than one past {current}")]
    EpochJump {
        /// The offered epoch.
        got: u64,
        /// The epoch acting now.
        current: u64,
    },
}

/// How far past the acting version a `PolicyWeights` may be, once the actor
/// acts with a learner's weights: at the thesis' ~0.2 updates/s, 10,000
/// versions are half a day; CartPole's ~10 updates/s a quarter hour of missed
/// weights. An actor still on its seeded network (version 0) takes any.
pub const MAX_VERSION_JUMP: u64 = 10_000;

/// How long no weights within the jump bounds ([`MAX_VERSION_JUMP`], one
/// epoch) may arrive before weights beyond them are taken. While the
/// learner the actor follows lives, its weights keep arriving (every
/// update, and as the answer to `weights/latest`), so a rogue's jump is
/// never taken; an actor cut off across two learner restarts, or past
/// [`MAX_VERSION_JUMP`] updates, hears only the far-ahead learner, and
/// follows it after this long instead of being locked out for good. (A
/// rogue can take actors over only while the real learner is silent this
/// long: without TLS the bus is trusted against impersonation, see the
/// README's trust model.)
pub const LINEAGE_SILENCE: Duration = Duration::from_secs(60);

/// The acting policy and its version.
pub enum Acting {
    /// The network.
    Network {
        /// The network, on its device.
        policy: Box<Policy>,
        /// Its frozen float32 copy that every forward pass here runs
        /// ([`Policy::inference`]: batch norm folded, heads fused), rebuilt
        /// with each new weights.
        frozen: Box<Inference>,
        /// The feature layer's weights in `frozen` (`act_precision`).
        precision: ActPrecision,
        /// The factor of each input channel, as [`preprocess`] scales it.
        scales: Vec<f32>,
        /// Its version (0 = the seeded initialisation).
        version: u64,
        /// The learner epoch of its weights (0 = the seeded initialisation).
        epoch: u64,
        /// Argmax instead of sampling.
        deterministic: bool,
        /// One generator per environment, so what an env samples does not
        /// depend on which others shared its batch (runs repeat).
        seed: u64,
        /// The generators, by env index.
        rngs: Vec<SplitMix64>,
        /// A recurrent network's LSTM state of each env after its last
        /// step, by env index (zero until its first step). Kept as it is
        /// across episodes and new weights (as sb3-contrib's
        /// `_last_lstm_states`): an episode start resets it inside the
        /// forward pass of that step, not here.
        lstm: Vec<LstmRows>,
        /// When weights within the jump bounds last arrived (taken or
        /// not): see [`LINEAGE_SILENCE`].
        heard: Instant,
        /// Central inference (`inference = "central"`): the service that
        /// runs every forward pass instead of `frozen`. The weights still
        /// apply here, so versions, checks and lineage are the same.
        remote: Option<Box<Client>>,
    },
    /// Random actions.
    Random {
        /// The generator.
        rng: SplitMix64,
        /// Number of actions.
        num_actions: usize,
    },
}

impl Acting {
    /// The policy of `kind` for `spec`; the network starts from the seeded
    /// initialisation, version 0.
    pub fn new(kind: PolicyKind, spec: &NetworkSpec, device: &str, seed: u64, deterministic: bool) -> Result<Self> {
        Ok(match kind {
            PolicyKind::Random => Self::Random { rng: SplitMix64(seed), num_actions: spec.num_actions as usize },
            PolicyKind::Network => {
                let device = segdoom_policy::parse_device(device).map_err(policy_err)?;
                let policy = Policy::new(spec.clone(), device, seed).map_err(policy_err)?;
                Self::Network {
                    frozen: Box::new(policy.inference().map_err(policy_err)?),
                    precision: ActPrecision::Float32,
                    scales: input_scales(spec).map_err(tch_err)?,
                    policy: Box::new(policy),
                    version: 0,
                    epoch: 0,
                    deterministic,
                    seed,
                    rngs: Vec::new(),
                    lstm: Vec::new(),
                    heard: Instant::now(),
                    remote: None,
                }
            }
        })
    }

    /// Acts with the feature layer's weights in `precision` from now on
    /// (int8: on the CPU only; a random policy has no network).
    pub fn set_precision(&mut self, precision: ActPrecision) -> Result<()> {
        if let Self::Network { policy, frozen, precision: p, .. } = self {
            **frozen = policy.inference_as(precision).map_err(policy_err)?;
            *p = precision;
        }
        Ok(())
    }

    /// Runs every forward pass on the central inference service `client`
    /// from now on (a random policy has none to run).
    pub fn use_central(&mut self, client: Client) {
        if let Self::Network { remote, .. } = self {
            *remote = Some(Box::new(client));
        }
    }

    /// The local network's outputs for a batch: `states` are the rows' LSTM
    /// states before the step (h, c; recurrent networks, which then also
    /// give the states after it), `starts` zero a row's state inside the
    /// step. What the central inference service runs for its requests; an
    /// actor uses [`Self::act`].
    pub fn evaluate(&self, obs: &[&EnvObs], starts: &[bool], states: Option<(&[f32], &[f32])>) -> Result<Outputs> {
        match self {
            Self::Network { policy, frozen, scales, epoch, version, .. } => {
                evaluate(policy, frozen, scales, obs, starts, states, (*epoch, *version))
            }
            Self::Random { .. } => Err(Error::Config("a random policy has no network to evaluate".into())),
        }
    }

    /// The network spec acting (None when random).
    pub fn spec(&self) -> Option<&NetworkSpec> {
        match self {
            Self::Network { policy, .. } => Some(policy.spec()),
            Self::Random { .. } => None,
        }
    }

    /// The learner epoch of the weights acting now (0 until weights arrive;
    /// always 0 when random).
    pub fn epoch(&self) -> u64 {
        match self {
            Self::Network { epoch, .. } => *epoch,
            Self::Random { .. } => 0,
        }
    }

    /// `(epoch, version)` acting now: weights are newer when this is larger.
    pub fn at(&self) -> (u64, u64) {
        (self.epoch(), self.version())
    }

    /// The version acting now (0 until weights arrive; always 0 when random).
    pub fn version(&self) -> u64 {
        match self {
            Self::Network { version, .. } => *version,
            Self::Random { .. } => 0,
        }
    }

    fn batch(policy: &Policy, scales: &[f32], obs: &[&EnvObs]) -> Result<Tensor> {
        let spec = policy.spec();
        let n = obs.len() as i64;
        let t = if spec.representation == Representation::Vector {
            let flat: Vec<f32> = obs.iter().flat_map(|o| o.vector.iter().copied()).collect();
            if flat.len() != obs.len() * spec.obs_dim as usize {
                return Err(Error::Config(format!("vector observations do not have {} values", spec.obs_dim)));
            }
            Tensor::from_slice(&flat).view([n, i64::from(spec.obs_dim)]).to_device(policy.device())
        } else {
            let (c, h, w) = (i64::from(spec.channels()), i64::from(spec.height), i64::from(spec.width));
            let plane = (h * w) as usize;
            if scales.len() != c as usize || obs.iter().any(|o| o.input.len() != c as usize * plane) {
                return Err(Error::Config(format!("observations are not {c}x{h}x{w}")));
            }
            // The bytes scaled to floats in one pass: [`preprocess`]'s
            // product (byte as f32 times the channel's f32 factor, so the
            // same floats) without its uint8 and float intermediate tensors.
            let mut flat = Vec::with_capacity(obs.len() * c as usize * plane);
            for o in obs {
                for (channel, &scale) in o.input.chunks_exact(plane).zip(scales) {
                    flat.extend(channel.iter().map(|&b| f32::from(b) * scale));
                }
            }
            Tensor::from_slice(&flat).view([n, c, h, w]).to_device(policy.device())
        };
        Ok(t)
    }

    /// Chooses one action per observation, in one batch; `envs[i]` is the
    /// environment of `obs[i]`, `starts[i]` whether `obs[i]` begins an
    /// episode (the first observation after a reset or an engine restart).
    /// A recurrent network acts from each env's LSTM state (zeroed inside
    /// the step where `starts[i]`) and keeps the state after the step; a
    /// feed-forward one ignores `starts`.
    pub fn act(&mut self, envs: &[usize], obs: &[&EnvObs], starts: &[bool]) -> Result<Vec<Choice>> {
        if envs.len() != obs.len() || starts.len() != obs.len() {
            return Err(Error::Config(format!(
                "{} env indices and {} episode starts for {} observations",
                envs.len(),
                starts.len(),
                obs.len()
            )));
        }
        match self {
            Self::Random { rng, num_actions } => {
                let log_prob = -(*num_actions as f32).ln();
                Ok(obs
                    .iter()
                    .map(|_| Choice {
                        action: (rng.next_u64() % *num_actions as u64) as usize,
                        log_prob,
                        value: 0.0,
                        at: (0, 0),
                    })
                    .collect())
            }
            Self::Network {
                policy, frozen, scales, deterministic, seed, rngs, lstm, remote, epoch, version, ..
            } => {
                let hidden = policy.spec().lstm_hidden as usize;
                let states = policy.is_recurrent().then(|| Self::gather(lstm, envs, hidden));
                let states = states.as_ref().map(|(h, c)| (h.as_slice(), c.as_slice()));
                let at = (*epoch, *version);
                let out = match remote {
                    Some(r) => r.act(policy.spec(), obs, starts, states, at)?,
                    None => evaluate(policy, frozen, scales, obs, starts, states, at)?,
                };
                if policy.is_recurrent() {
                    let rows = out.next_h.chunks_exact(hidden).zip(out.next_c.chunks_exact(hidden));
                    for (&env, (h, c)) in envs.iter().zip(rows) {
                        lstm[env] = LstmRows { h: h.to_vec(), c: c.to_vec() };
                    }
                }
                let n = policy.spec().num_actions as usize;
                let mut choices = Vec::with_capacity(obs.len());
                for (row, (&env, &value)) in out.log_probs.chunks_exact(n).zip(envs.iter().zip(&out.values)) {
                    while rngs.len() <= env {
                        let i = rngs.len() as u64;
                        rngs.push(SplitMix64(seed.wrapping_add(0x9e37_79b9_7f4a_7c15u64.wrapping_mul(i + 1))));
                    }
                    let action = if *deterministic { argmax(row) } else { sample(row, &mut rngs[env]) };
                    choices.push(Choice { action, log_prob: row[action], value, at: out.at });
                }
                Ok(choices)
            }
        }
    }

    /// The stored LSTM states of `envs` as flat h and c rows (zeros for an
    /// env not seen yet).
    fn gather(lstm: &mut Vec<LstmRows>, envs: &[usize], hidden: usize) -> (Vec<f32>, Vec<f32>) {
        let (mut h, mut c) = (Vec::with_capacity(envs.len() * hidden), Vec::with_capacity(envs.len() * hidden));
        for &env in envs {
            let rows = Self::rows_of(lstm, env, hidden);
            h.extend_from_slice(&rows.h);
            c.extend_from_slice(&rows.c);
        }
        (h, c)
    }

    /// Env `env`'s stored state, zeros for an env not seen yet (grown so).
    fn rows_of(lstm: &mut Vec<LstmRows>, env: usize, hidden: usize) -> &LstmRows {
        while lstm.len() <= env {
            lstm.push(LstmRows { h: vec![0.0; hidden], c: vec![0.0; hidden] });
        }
        &lstm[env]
    }

    /// Whether the acting network is recurrent (keeps LSTM states).
    pub fn is_recurrent(&self) -> bool {
        matches!(self, Self::Network { policy, .. } if policy.is_recurrent())
    }

    /// A recurrent network's LSTM state of `env` after its last step (as
    /// stored, not reset by an episode start that follows; zeros before its
    /// first step); None for a feed-forward or random policy.
    pub fn lstm_state(&self, env: usize) -> Option<LstmRows> {
        match self {
            Self::Network { policy, lstm, .. } if policy.is_recurrent() => {
                let hidden = policy.spec().lstm_hidden as usize;
                Some(lstm.get(env).cloned().unwrap_or_else(|| LstmRows { h: vec![0.0; hidden], c: vec![0.0; hidden] }))
            }
            _ => None,
        }
    }

    /// The value estimates of observations (0 for the random policy); a
    /// recurrent network starts each from the zero state. Use
    /// [`Self::values_at`] for an env's next or final observation.
    pub fn values(&self, obs: &[&EnvObs]) -> Result<Vec<f32>> {
        match self {
            Self::Random { .. } => Ok(vec![0.0; obs.len()]),
            Self::Network { policy, frozen, scales, remote, epoch, version, .. } => {
                if obs.is_empty() {
                    return Ok(Vec::new());
                }
                let starts = vec![true; obs.len()];
                let hidden = policy.spec().lstm_hidden as usize;
                let zeros = vec![0.0; obs.len() * hidden];
                let states = policy.is_recurrent().then_some((zeros.as_slice(), zeros.as_slice()));
                let at = (*epoch, *version);
                let out = match remote {
                    Some(r) => r.act(policy.spec(), obs, &starts, states, at)?,
                    None => evaluate(policy, frozen, scales, obs, &starts, states, at)?,
                };
                Ok(out.values)
            }
        }
    }

    /// The value estimates of `obs[i]` seen by env `envs[i]` after its last
    /// step: a recurrent network reads it from the env's stored state (zeroed
    /// where `starts[i]`), without storing the state after it. A truncated
    /// episode's final observation: `starts[i] = false` (sb3-contrib's
    /// terminal value); the observation a rollout stops at: its own episode
    /// start. Feed-forward and random policies: [`Self::values`].
    pub fn values_at(&mut self, envs: &[usize], obs: &[&EnvObs], starts: &[bool]) -> Result<Vec<f32>> {
        if envs.len() != obs.len() || starts.len() != obs.len() {
            return Err(Error::Config(format!(
                "{} env indices and {} episode starts for {} observations",
                envs.len(),
                starts.len(),
                obs.len()
            )));
        }
        match self {
            Self::Network { policy, frozen, scales, lstm, remote, epoch, version, .. }
                if policy.is_recurrent() && !obs.is_empty() =>
            {
                let hidden = policy.spec().lstm_hidden as usize;
                let (h, c) = Self::gather(lstm, envs, hidden);
                let at = (*epoch, *version);
                let out = match remote {
                    Some(r) => r.act(policy.spec(), obs, starts, Some((&h, &c)), at)?,
                    None => evaluate(policy, frozen, scales, obs, starts, Some((&h, &c)), at)?,
                };
                Ok(out.values)
            }
            _ => self.values(obs),
        }
    }

    /// Applies weights from the bus if they are for `run`, newer, and for this
    /// network; on any failure the acting network is left untouched.
    /// Returns the new version.
    pub fn apply(&mut self, run: &str, message: &[u8]) -> Result<u64, Rejected> {
        self.apply_at(run, message, Instant::now())
    }

    /// [`Self::apply`] at `now` (tests move the clock).
    fn apply_at(&mut self, run: &str, message: &[u8], now: Instant) -> Result<u64, Rejected> {
        let Self::Network { policy, frozen, precision, version, epoch, heard, .. } = self else {
            return Ok(0);
        };
        let w: PolicyWeights = segdoom_proto::decode(message).map_err(|e| Rejected::Decode(e.to_string()))?;
        if !w.run_id.is_empty() && w.run_id != run {
            return Err(Rejected::OtherRun(w.run_id));
        }
        // A restarted learner (its epoch one more) may count versions from
        // an older checkpoint: any version of the next epoch is newer.
        let fresh = *version == 0 && *epoch == 0;
        // The followed learner (or its successor) is heard, newer or not.
        let within =
            (w.epoch == *epoch && w.version <= version.saturating_add(MAX_VERSION_JUMP)) || w.epoch == *epoch + 1;
        if fresh || within {
            *heard = now;
        }
        // Version 0 is the seeded network's; a learner publishes from 1.
        if w.version == 0 || w.epoch < *epoch || (w.epoch == *epoch && w.version <= *version) {
            return Err(Rejected::Old { got: w.version, current: *version });
        }
        if !fresh && !within && now.saturating_duration_since(*heard) < LINEAGE_SILENCE {
            return Err(if w.epoch > *epoch {
                Rejected::EpochJump { got: w.epoch, current: *epoch }
            } else {
                Rejected::Jump { got: w.version, current: *version }
            });
        }
        let wire = w.spec.ok_or_else(|| Rejected::Spec("missing".into()))?;
        let spec = NetworkSpec::from_wire(&wire).map_err(|e| Rejected::Spec(e.to_string()))?;
        if spec != *policy.spec() {
            return Err(Rejected::Spec(format!("{spec:?}, this actor runs {:?}", policy.spec())));
        }
        // Load into a new network, so a bad file cannot leave a half-loaded one.
        let mut fresh = Policy::new(spec, policy.device(), 0).map_err(|e| Rejected::Weights(e.to_string()))?;
        fresh.load_safetensors(&w.safetensors).map_err(|e| Rejected::Weights(e.to_string()))?;
        if !fresh.is_finite() {
            return Err(Rejected::NonFinite(w.version));
        }
        **frozen = fresh.inference_as(*precision).map_err(|e| Rejected::Weights(e.to_string()))?;
        **policy = fresh;
        *version = w.version;
        *epoch = w.epoch;
        *heard = now;
        Ok(w.version)
    }
}

/// The frozen network's outputs for `obs` (see [`Acting::evaluate`]), made
/// with the weights at `at`.
fn evaluate(
    policy: &Policy,
    frozen: &Inference,
    scales: &[f32],
    obs: &[&EnvObs],
    starts: &[bool],
    states: Option<(&[f32], &[f32])>,
    at: (u64, u64),
) -> Result<Outputs> {
    if starts.len() != obs.len() {
        return Err(Error::Config(format!("{} episode starts for {} observations", starts.len(), obs.len())));
    }
    let x = Acting::batch(policy, scales, obs)?;
    let cpu = |t: &Tensor| Vec::<f32>::try_from(t.to_kind(Kind::Float).to_device(Device::Cpu).flatten(0, -1));
    let (out, next) = match (policy.is_recurrent(), states) {
        (true, Some((h, c))) => {
            let hidden = policy.spec().lstm_hidden as usize;
            if h.len() != obs.len() * hidden || c.len() != h.len() {
                return Err(Error::Config(format!(
                    "LSTM states of {} and {} floats for {} observations of {hidden} units",
                    h.len(),
                    c.len(),
                    obs.len()
                )));
            }
            let state = LstmState::from_rows(h, c, hidden, policy.device()).map_err(policy_err)?;
            let flags: Vec<f32> = starts.iter().map(|&s| if s { 1.0 } else { 0.0 }).collect();
            let flags = Tensor::from_slice(&flags).to_device(policy.device());
            let (out, next) = frozen.step(&x, &state, &flags);
            (out, Some(next.to_rows().map_err(policy_err)?))
        }
        (true, None) => return Err(Error::Config("a recurrent network needs each row's LSTM state".into())),
        (false, Some(_)) => return Err(Error::Config("LSTM states for a feed-forward network".into())),
        (false, None) => (frozen.forward(&x), None),
    };
    let (next_h, next_c) = next.unwrap_or_default();
    Ok(Outputs {
        log_probs: cpu(&out.logits.log_softmax(-1, Kind::Float)).map_err(tch_err)?,
        values: cpu(&out.values).map_err(tch_err)?,
        next_h,
        next_c,
        at,
    })
}

/// The factor of each input channel of `spec`'s images: what [`preprocess`]
/// makes of a one in each (none for vectors).
fn input_scales(spec: &NetworkSpec) -> std::result::Result<Vec<f32>, tch::TchError> {
    if spec.representation == Representation::Vector {
        return Ok(Vec::new());
    }
    let ones = Tensor::ones([1, i64::from(spec.channels()), 1, 1], (Kind::Uint8, Device::Cpu));
    Vec::<f32>::try_from(preprocess(spec, &ones).flatten(0, -1))
}

fn argmax(row: &[f32]) -> usize {
    row.iter().enumerate().fold(0, |best, (i, &v)| if v > row[best] { i } else { best })
}

/// Inverse-CDF sampling from log-probabilities.
pub fn sample(log_p: &[f32], rng: &mut SplitMix64) -> usize {
    let u = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    let mut acc = 0.0;
    for (i, &lp) in log_p.iter().enumerate() {
        acc += f64::from(lp).exp();
        if u < acc {
            return i;
        }
    }
    // Rounding left the sum a hair under 1: the last action with mass.
    log_p.iter().rposition(|&lp| lp > f32::NEG_INFINITY).unwrap_or(0)
}

fn policy_err(e: segdoom_policy::Error) -> Error {
    Error::Config(format!("policy: {e}"))
}

fn tch_err(e: tch::TchError) -> Error {
    Error::Config(format!("inference: {e}"))
}

#[cfg(test)]
mod tests;
