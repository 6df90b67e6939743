//! How an actor picks actions: the policy network batched over its
//! environments (no-grad, eval-mode batch norm), or uniformly at random.
//! Weights from the bus replace the network only after every check passes.

use std::time::{Duration, Instant};

use segdoom_policy::obs::preprocess;
use segdoom_policy::{ActPrecision, Inference, LstmState, NetworkSpec, Policy, Representation, SplitMix64};
use segdoom_proto::v1::PolicyWeights;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::central::Client;
use crate::env::EnvObs;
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

/// One action choice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Choice {
    /// The action index.
    pub action: usize,
    /// Its log-probability under the acting policy.
    pub log_prob: f32,
    /// The policy's value estimate of the observation.
    pub value: f32,
    /// The `(epoch, version)` of the weights that chose it: the acting
    /// weights, or under central inference the service's (these or newer).
    pub at: (u64, u64),
}

/// What the network made of a batch of observations, in their order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Outputs {
    /// `log_softmax` of the logits, `num_actions` per observation.
    pub log_probs: Vec<f32>,
    /// The value estimates.
    pub values: Vec<f32>,
    /// A recurrent network's LSTM state after the step, `lstm_hidden`
    /// floats of h per observation (empty feed-forward).
    pub next_h: Vec<f32>,
    /// The same of c.
    pub next_c: Vec<f32>,
    /// The `(epoch, version)` of the weights that produced them.
    pub at: (u64, u64),
}

/// One environment's LSTM state as host rows: `h` and `c`, `lstm_hidden`
/// floats each (what a `RolloutChunk`'s `EnvSteps.lstm_hidden` /
/// `lstm_cell` carry).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LstmRows {
    /// The hidden state.
    pub h: Vec<f32>,
    /// The cell state.
    pub c: Vec<f32>,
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
mod tests {
    use super::*;
    use prost::Message;

    fn weights(run: &str, version: u64, policy: &Policy) -> Vec<u8> {
        policy.to_weights_message(run, version, 1).unwrap()
    }

    #[test]
    fn only_good_newer_weights_for_this_network_apply() {
        let spec = NetworkSpec::mlp(4, 2);
        let mut acting = Acting::new(PolicyKind::Network, &spec, "cpu", 1, true).unwrap();
        let obs = EnvObs { vector: vec![0.1, -0.2, 0.3, 0.0], ..EnvObs::default() };
        let before = acting.values(&[&obs]).unwrap();
        let trained = Policy::new(spec.clone(), Device::Cpu, 99).unwrap();
        let other = Policy::new(NetworkSpec::mlp(4, 3), Device::Cpu, 5).unwrap();

        assert!(matches!(acting.apply("r", b"\xff\xff garbage"), Err(Rejected::Decode(_))));
        assert!(matches!(acting.apply("r", &weights("other", 3, &trained)), Err(Rejected::OtherRun(_))));
        assert!(matches!(acting.apply("r", &weights("r", 0, &trained)), Err(Rejected::Old { .. })));
        assert!(matches!(acting.apply("r", &weights("r", 3, &other)), Err(Rejected::Spec(_))));
        let mut corrupt = PolicyWeights::decode(weights("r", 3, &trained).as_slice()).unwrap();
        corrupt.safetensors = corrupt.safetensors.slice(..100);
        assert!(matches!(acting.apply("r", &corrupt.encode_to_vec()), Err(Rejected::Weights(_))));
        let poisoned = Policy::new(spec.clone(), Device::Cpu, 98).unwrap();
        tch::no_grad(|| {
            let mut w = poisoned.var_store().variables().into_values().next().unwrap();
            let _ = w.fill_(f64::NAN);
        });
        assert!(!poisoned.is_finite());
        assert!(matches!(acting.apply("r", &weights("r", 3, &poisoned)), Err(Rejected::NonFinite(3))));
        assert_eq!(acting.version(), 0);
        assert_eq!(acting.values(&[&obs]).unwrap(), before, "rejected weights never touch the network");

        assert_eq!(acting.apply("r", &weights("r", 3, &trained)), Ok(3));
        assert_eq!(acting.version(), 3);
        let want = tch::no_grad(|| trained.forward_t(&Tensor::from_slice(&obs.vector).view([1, 4]), false).values);
        // The frozen copy acts: the same function, up to float32 rounding.
        let (got, want) = (acting.values(&[&obs]).unwrap(), Vec::<f32>::try_from(want).unwrap());
        assert!(got.len() == 1 && (got[0] - want[0]).abs() <= 1e-5 * want[0].abs().max(1e-3), "{got:?} {want:?}");
        assert!(matches!(acting.apply("r", &weights("r", 3, &trained)), Err(Rejected::Old { .. })), "replays");
        let rogue = weights("r", u64::MAX, &trained);
        let restarted = |version: u64, epoch: u64| trained.to_weights_message("r", version, epoch).unwrap();
        assert!(matches!(acting.apply("r", &rogue), Err(Rejected::Jump { .. })), "no lock-out by u64::MAX");
        assert_eq!(acting.apply("r", &weights("r", 3 + MAX_VERSION_JUMP, &trained)), Ok(3 + MAX_VERSION_JUMP));
        // A learner restarted from an older checkpoint: epoch 2, version 2.
        assert_eq!(acting.apply("r", &restarted(2, 2)), Ok(2));
        assert_eq!(acting.at(), (2, 2));
        assert!(matches!(acting.apply("r", &restarted(50, 1)), Err(Rejected::Old { .. })), "the dead learner's");
        assert!(matches!(acting.apply("r", &restarted(3, 4)), Err(Rejected::EpochJump { got: 4, current: 2 })));
        assert_eq!(acting.apply("r", &restarted(3, 2)), Ok(3));

        // Jumps are taken only once the followed learner has been silent for
        // LINEAGE_SILENCE: its weights, even ones not newer, count as heard.
        let t0 = Instant::now();
        let later = |s: u64| t0 + Duration::from_secs(s);
        assert!(matches!(acting.apply_at("r", &restarted(3, 2), later(20)), Err(Rejected::Old { .. })));
        let rogue = restarted(u64::MAX, 2);
        assert!(matches!(acting.apply_at("r", &rogue, later(75)), Err(Rejected::Jump { .. })), "heard at 20 s");
        assert!(matches!(acting.apply_at("r", &restarted(9, 4), later(79)), Err(Rejected::EpochJump { .. })));
        assert_eq!(acting.apply_at("r", &restarted(9, 4), later(81)), Ok(9), "silent since 20 s: follow epoch 4");
        assert_eq!(acting.at(), (4, 9));
        assert!(matches!(acting.apply_at("r", &restarted(10, 3), later(82)), Err(Rejected::Old { .. })));
        let far = trained.to_weights_message("r", 10 + MAX_VERSION_JUMP, 4).unwrap();
        assert!(matches!(acting.apply_at("r", &far, later(90)), Err(Rejected::Jump { .. })));
        assert_eq!(acting.apply_at("r", &far, later(142)), Ok(10 + MAX_VERSION_JUMP), "silent since 81 s");
    }

    #[test]
    fn recurrent_acting_carries_each_envs_lstm_state() {
        let spec = NetworkSpec::mlp(4, 3).with_lstm(8);
        let mut acting = Acting::new(PolicyKind::Network, &spec, "cpu", 7, false).unwrap();
        assert!(acting.is_recurrent());
        assert_eq!(acting.lstm_state(5), Some(LstmRows { h: vec![0.0; 8], c: vec![0.0; 8] }), "zero at first");
        // The same seeded network stepped by hand, one env at a time.
        let policy = Policy::new(spec.clone(), Device::Cpu, 7).unwrap();
        let mut by_hand: Vec<LstmState> = (0..2).map(|_| LstmState::zeros(1, 8, Device::Cpu)).collect();
        let obs = |env: usize, t: usize| EnvObs {
            vector: (0..4).map(|k| ((env * 7 + t * 3 + k) as f32 * 0.37).sin()).collect(),
            ..EnvObs::default()
        };
        let rows = |s: &LstmState| {
            let (h, c) = s.to_rows().unwrap();
            LstmRows { h, c }
        };
        // (ready envs, episode starts): env 1 starts an episode at step 3,
        // and acts alone at step 4.
        let plan: [(&[usize], &[bool]); 6] = [
            (&[0, 1], &[true, true]),
            (&[0, 1], &[false, false]),
            (&[0, 1], &[false, false]),
            (&[0, 1], &[false, true]),
            (&[1], &[false]),
            (&[0, 1], &[false, false]),
        ];
        for (t, (envs, starts)) in plan.into_iter().enumerate() {
            let o: Vec<EnvObs> = envs.iter().map(|&e| obs(e, t)).collect();
            let refs: Vec<&EnvObs> = o.iter().collect();
            let choices = acting.act(envs, &refs, starts).unwrap();
            for (k, &env) in envs.iter().enumerate() {
                let x = Tensor::from_slice(&o[k].vector).view([1, 4]);
                let flag = Tensor::from_slice(&[if starts[k] { 1.0f32 } else { 0.0 }]);
                let (out, next) = tch::no_grad(|| policy.forward_seq_t(&x, 1, &by_hand[env], &flag, false));
                let log_p = Vec::<f32>::try_from(out.logits.log_softmax(-1, Kind::Float).flatten(0, -1)).unwrap();
                let value = f32::try_from(out.values.flatten(0, -1).get(0)).unwrap();
                let c = choices[k];
                assert!((c.log_prob - log_p[c.action]).abs() < 1e-5, "step {t} env {env}: {c:?} vs {log_p:?}");
                assert!((c.value - value).abs() < 1e-5, "step {t} env {env}");
                by_hand[env] = next;
                let (got, want) = (acting.lstm_state(env).unwrap(), rows(&by_hand[env]));
                for (a, b) in got.h.iter().chain(&got.c).zip(want.h.iter().chain(&want.c)) {
                    assert!((a - b).abs() < 1e-5, "step {t} env {env}: state {got:?} vs {want:?}");
                }
            }
            if t == 3 {
                // Env 1's first step of an episode equals a fresh start;
                // env 0 kept its memory.
                let fresh = tch::no_grad(|| policy.forward_t(&Tensor::from_slice(&o[1].vector).view([1, 4]), false));
                assert!((choices[1].value - f32::try_from(fresh.values.get(0)).unwrap()).abs() < 1e-5);
                let fresh0 = tch::no_grad(|| policy.forward_t(&Tensor::from_slice(&o[0].vector).view([1, 4]), false));
                assert!((choices[0].value - f32::try_from(fresh0.values.get(0)).unwrap()).abs() > 1e-6);
            }
        }
        // Values from an env's state leave it as it was.
        let before = acting.lstm_state(0).unwrap();
        let next = obs(0, 9);
        let x = Tensor::from_slice(&next.vector).view([1, 4]);
        for start in [false, true] {
            let flag = Tensor::from_slice(&[if start { 1.0f32 } else { 0.0 }]);
            let want = tch::no_grad(|| policy.forward_seq_t(&x, 1, &by_hand[0], &flag, false).0.values);
            let got = acting.values_at(&[0], &[&next], &[start]).unwrap();
            assert!((got[0] - f32::try_from(want.get(0)).unwrap()).abs() < 1e-5, "start {start}");
        }
        assert_eq!(acting.lstm_state(0).unwrap(), before);
        // New weights keep the states (sb3-contrib keeps _last_lstm_states).
        let trained = Policy::new(spec.clone(), Device::Cpu, 99).unwrap();
        assert_eq!(acting.apply("r", &weights("r", 1, &trained)), Ok(1));
        assert_eq!(acting.lstm_state(0).unwrap(), before);
        // A feed-forward policy has no state.
        let ff = Acting::new(PolicyKind::Network, &NetworkSpec::mlp(4, 3), "cpu", 7, false).unwrap();
        assert!(!ff.is_recurrent() && ff.lstm_state(0).is_none());
        assert!(acting.act(&[0], &[&next], &[]).is_err(), "one start flag per observation");
    }

    #[test]
    fn batched_choices_and_the_random_policy() {
        let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 40);
        let mut acting = Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap();
        let obs: Vec<EnvObs> = (0..3).map(|i| EnvObs { input: vec![i as u8; 36 * 40], ..EnvObs::default() }).collect();
        let refs: Vec<&EnvObs> = obs.iter().collect();
        let choices = acting.act(&[0, 1, 2], &refs, &[false; 3]).unwrap();
        assert_eq!(choices.len(), 3);
        assert!(choices.iter().all(|c| c.action < 18 && c.log_prob < 0.0 && c.log_prob > -10.0));
        let bad = EnvObs { input: vec![0; 10], ..EnvObs::default() };
        assert!(acting.act(&[0], &[&bad], &[false]).is_err(), "a wrong-sized observation is an error");
        // An env samples the same actions whoever shares its batch.
        let mut a = Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap();
        let mut b = Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap();
        let alone: Vec<usize> = (0..20).map(|_| a.act(&[1], &refs[1..2], &[false]).unwrap()[0].action).collect();
        let shared: Vec<usize> = (0..20).map(|_| b.act(&[0, 1], &refs[..2], &[false; 2]).unwrap()[1].action).collect();
        assert_eq!(alone, shared);
        // Sampling follows the probabilities: 0.1 / 0.9.
        let mut rng = SplitMix64(5);
        let ones = (0..10_000).filter(|_| sample(&[0.1f32.ln(), 0.9f32.ln()], &mut rng) == 1).count();
        assert!((8800..9200).contains(&ones), "{ones}");
        let mut random = Acting::new(PolicyKind::Random, &spec, "cpu", 3, false).unwrap();
        let mut seen = [false; 18];
        for _ in 0..200 {
            let c = random.act(&[0, 1, 2], &refs, &[true; 3]).unwrap();
            for c in c {
                seen[c.action] = true;
                assert!((c.log_prob - (1.0f32 / 18.0).ln()).abs() < 1e-6);
            }
        }
        assert!(seen.iter().all(|&s| s), "every action comes up");
        assert!(Acting::new(PolicyKind::Network, &spec, "tpu", 0, false).is_err());
    }

    #[test]
    fn int8_acting_stays_int8_across_new_weights() {
        let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 40);
        let (mut f32_acting, mut int8) = (
            Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap(),
            Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap(),
        );
        int8.set_precision(ActPrecision::Int8).unwrap();
        let obs: Vec<EnvObs> = (0..4)
            .map(|i| EnvObs {
                input: (0..36 * 40).map(|j| ((j / 7 + i * 40) % 256) as u8).collect(),
                ..EnvObs::default()
            })
            .collect();
        let refs: Vec<&EnvObs> = obs.iter().collect();
        // The values differ by the rounding of the feature layer only: by
        // less than 5 % of their size.
        let differ = |a: &Acting, b: &Acting| {
            let (x, y) = (a.values(&refs).unwrap(), b.values(&refs).unwrap());
            let size = x.iter().fold(0f32, |m, v| m.max(v.abs()));
            x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max) / size
        };
        let d0 = differ(&f32_acting, &int8);
        assert!(d0 > 0.0 && d0 < 0.05, "int8 acts: {d0}");
        // New weights keep the precision acting.
        let trained = Policy::new(spec.clone(), Device::Cpu, 9).unwrap();
        let message = weights("r", 1, &trained);
        assert_eq!(f32_acting.apply("r", &message), Ok(1));
        assert_eq!(int8.apply("r", &message), Ok(1));
        let d1 = differ(&f32_acting, &int8);
        assert!(d1 > 0.0 && d1 < 0.05 && d1 != d0, "still int8, on the new weights: {d1} (was {d0})");
        int8.set_precision(ActPrecision::Float32).unwrap();
        assert_eq!(differ(&f32_acting, &int8), 0.0, "float32 again: the same network");
        // A random policy has no network to set.
        let mut random = Acting::new(PolicyKind::Random, &spec, "cpu", 3, false).unwrap();
        assert!(random.set_precision(ActPrecision::Int8).is_ok());
    }

    /// The batch is what `preprocess` makes of the observations' bytes,
    /// float for float.
    #[test]
    fn batches_scale_the_bytes_as_preprocess() {
        for repr in [Representation::Ss, Representation::RgbSs, Representation::SsStack] {
            let spec = NetworkSpec::thesis(repr, 4).with_frame(36, 40);
            let acting = Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap();
            let Acting::Network { policy, scales, .. } = &acting else { unreachable!() };
            let c = spec.channels() as usize;
            let obs: Vec<EnvObs> = (0..3)
                .map(|i| EnvObs {
                    input: (0..c * 36 * 40).map(|j| ((j * 7 + i) % 256) as u8).collect(),
                    ..EnvObs::default()
                })
                .collect();
            let refs: Vec<&EnvObs> = obs.iter().collect();
            let got = Acting::batch(policy, scales, &refs).unwrap();
            let bytes: Vec<u8> = obs.iter().flat_map(|o| o.input.iter().copied()).collect();
            let want = preprocess(&spec, &Tensor::from_slice(&bytes).view([3, c as i64, 36, 40]));
            assert!(got.equal(&want), "{repr:?}");
        }
    }

    /// Where an acting step's time goes at the thesis frame, 2 envs:
    /// `cargo test --release -p segdoom-actor --lib profile_act -- --ignored
    /// --nocapture`. "cold": after writing 64 MiB, as the engine's frames
    /// push the weights out of the caches between two steps.
    #[test]
    #[ignore = "a timing profile, not a check"]
    fn profile_act() {
        let mut evict = Tensor::zeros([16 << 20], (Kind::Float, Device::Cpu));
        for repr in [Representation::Ss, Representation::RgbSs] {
            let spec = NetworkSpec::thesis(repr, 1);
            let mut acting = Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap();
            let pixels = (spec.channels() * spec.height * spec.width) as usize;
            let obs: Vec<EnvObs> =
                (0..2).map(|i| EnvObs { input: vec![i as u8 + 1; pixels], ..EnvObs::default() }).collect();
            let refs: Vec<&EnvObs> = obs.iter().collect();
            let Acting::Network { policy, scales, .. } = &acting else { unreachable!() };
            let (x, frozen) = (Acting::batch(policy, scales, &refs).unwrap(), policy.inference().unwrap());
            let mut time = |cold: bool, f: &mut dyn FnMut()| {
                let mut t = Vec::new();
                for _ in 0..60 {
                    if cold {
                        let _ = evict.fill_(1.0);
                    }
                    let start = Instant::now();
                    f();
                    t.push(start.elapsed().as_secs_f64() * 1e3);
                }
                t.sort_by(f64::total_cmp);
                t[30]
            };
            let (batch_warm, fwd_warm, fwd_cold) = {
                let Acting::Network { policy, scales, .. } = &acting else { unreachable!() };
                (
                    time(false, &mut || drop(Acting::batch(policy, scales, &refs).unwrap())),
                    time(false, &mut || drop(frozen.forward(&x))),
                    time(true, &mut || drop(frozen.forward(&x))),
                )
            };
            let act_warm = time(false, &mut || drop(acting.act(&[0, 1], &refs, &[false; 2]).unwrap()));
            let act_cold = time(true, &mut || drop(acting.act(&[0, 1], &refs, &[false; 2]).unwrap()));
            println!(
                "{repr:?} threads {}: batch {batch_warm:.3} ms; forward warm {fwd_warm:.3} cold {fwd_cold:.3} ms; \
                 act warm {act_warm:.3} cold {act_cold:.3} ms",
                tch::get_num_threads()
            );
        }
    }
}
