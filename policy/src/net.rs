//! The networks.
//!
//! Thesis CNN (DESIGN.md section 5): Conv(C->32, k5 s4) BN ReLU; Conv(32->64,
//! k4 s2) BN ReLU; Conv(64->64, k3 s1) BN ReLU; flatten (25,088 at 144x256);
//! Linear(->128) BN1d ReLU; then separate policy and value heads of two Tanh
//! layers. SB3's `MlpPolicy` replaces the CNN by a flatten.
//!
//! Initialisation is SB3's `ActorCriticPolicy.init_weights`: orthogonal
//! weights with gain sqrt(2) for the extractor and both MLPs, 0.01 for the
//! action head and 1 for the value head; zero biases; batch norm at weight 1,
//! bias 0.
//!
//! The parts: `init` (that initialisation, from the policy's own seeded
//! generator), `cnn` (the extractor and the heads), `lstm` (sb3-contrib's
//! recurrent core) and `inference` (the frozen copy acting runs).

use tch::nn;
use tch::{Device, Kind, Tensor};

use crate::spec::{NetworkSpec, Representation};
use crate::{Error, Result};
use segdoom_torchkit::SplitMix64;

mod cnn;
mod inference;
mod init;
mod lstm;

use self::cnn::{Cnn, Head, low_copy, matmul_weights};
pub use self::inference::Inference;
use self::init::{Seeder, linear};
use self::lstm::Lstm;
pub use self::lstm::LstmState;

/// The arithmetic of the convolutional extractor's forward and backward
/// passes. Weights, batch-norm statistics, heads, losses and the optimiser
/// stay float32 either way.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// float32 throughout, as SB3 trains (the default).
    #[default]
    F32,
    /// Convolutions and the feature layer in bfloat16 on float32 master
    /// weights, like `torch.autocast(dtype=torch.bfloat16)`: batch norm
    /// normalises bfloat16 activations with float32 statistics, and the
    /// gradients reach the float32 weights through the casts. CPUs with AMX
    /// or AVX-512 BF16 (and GPUs) run these layers 2-3x faster.
    Bf16,
    /// `bf16` on a GPU or on a CPU with native bfloat16 arithmetic (AMX or
    /// AVX-512 BF16), where it pays; `f32` elsewhere, where libtorch would
    /// emulate it slowly.
    Auto,
}

impl Precision {
    /// What [`Precision::Auto`] means on `device`; the others as they are.
    pub fn resolve(self, device: Device) -> Self {
        match self {
            Self::Auto if device.is_cuda() || cpu_has_native_bf16() => Self::Bf16,
            Self::Auto => Self::F32,
            other => other,
        }
    }
}

/// The feature layer's weights when acting ([`Policy::inference_as`]).
/// Training always uses float32.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActPrecision {
    /// float32, as trained (the default).
    #[default]
    Float32,
    /// int8 rows with a float32 scale each, on the CPU: a quarter of the
    /// bytes read at batch 1-2, where the layer is bound by memory
    /// ([`crate::quant`]). Measured on the thesis network on 2 AVX2 cores
    /// (`segdoom bench actor --rows ss,ss_int8`), with its agreement with
    /// float32 on observations from real games.
    Int8,
}

/// Whether this CPU computes bfloat16 natively (Linux: the `amx_bf16` or
/// `avx512_bf16` flag in /proc/cpuinfo).
fn cpu_has_native_bf16() -> bool {
    std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|info| {
        info.lines()
            .filter(|l| l.starts_with("flags"))
            .any(|l| l.split_whitespace().any(|f| f == "amx_bf16" || f == "avx512_bf16"))
    })
}

/// Logits and values of a batch.
#[derive(Debug)]
pub struct PolicyOutput {
    /// Action logits, `[N, num_actions]`.
    pub logits: Tensor,
    /// State values, `[N]`.
    pub values: Tensor,
}

/// An actor-critic network and its variables.
pub struct Policy {
    spec: NetworkSpec,
    precision: Precision,
    /// With bf16: bfloat16 copies of the extractor's matmul weights, by the
    /// weight's name ([`Policy::low_precision_copies`]).
    low: Vec<(String, Tensor)>,
    vs: nn::VarStore,
    cnn: Option<Cnn>,
    pi: Head,
    vf: Head,
    action_net: nn::Linear,
    value_net: nn::Linear,
    lstm: Option<Lstm>,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy").field("spec", &self.spec).field("device", &self.vs.device()).finish()
    }
}

impl Policy {
    /// Builds the network of `spec` on `device`, initialised from `seed`
    /// (deterministic: the same seed gives the same weights).
    pub fn new(spec: NetworkSpec, device: Device, seed: u64) -> Result<Self> {
        spec.validate()?;
        let seeder = &mut Seeder(SplitMix64(seed));
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let width = i64::from(spec.head_width);
        let (cnn, inputs) = match spec.representation {
            Representation::Vector => (None, i64::from(spec.obs_dim)),
            _ => (Some(Cnn::new(&root, &spec, seeder)?), i64::from(spec.features)),
        };
        // The heads read the LSTM's output when there is one.
        let (lstm, inputs) = match spec.lstm_hidden {
            0 => (None, inputs),
            h => (Some(Lstm::new(&root / "lstm_actor", inputs, i64::from(h), seeder)?), i64::from(h)),
        };
        let mlp = &root / "mlp_extractor";
        let pi = Head::new(&mlp / "policy_net", inputs, width, seeder)?;
        let vf = Head::new(&mlp / "value_net", inputs, width, seeder)?;
        // SB3 gains: 0.01 for the action head (near-uniform start), 1 for value.
        let action_net = linear(&root / "action_net", width, i64::from(spec.num_actions), 0.01, seeder)?;
        let value_net = linear(&root / "value_net", width, 1, 1.0, seeder)?;
        Ok(Self { spec, precision: Precision::F32, low: Vec::new(), vs, cnn, pi, vf, action_net, value_net, lstm })
    }

    /// Sets the arithmetic of the convolutional extractor (not saved with
    /// the weights: a compute choice, like the device); `Auto` resolves for
    /// this network's device. bf16 takes bfloat16 copies of the weights as
    /// they are now ([`Policy::low_precision_copies`]).
    pub fn set_precision(&mut self, precision: Precision) {
        self.precision = precision.resolve(self.device());
        self.low = match (self.precision, &self.cnn) {
            (Precision::Bf16, Some(cnn)) => {
                let weights = matmul_weights(&self.vs);
                // Cnn::forward_t takes them by position, a weight and a bias per
                // layer: an extractor without them stays float32 (and
                // `precision()` says so).
                if weights.len() != 2 * (cnn.convs.len() + 1) {
                    self.precision = Precision::F32;
                    return;
                }
                tch::no_grad(|| weights.into_iter().map(|(n, w)| (n, low_copy(&w))).collect())
            }
            _ => Vec::new(),
        };
    }

    /// With bf16, the bfloat16 copies of the convolution and feature-layer
    /// weights the extractor computes with, each named as the float32 weight
    /// it copies; empty otherwise. They are leaves, so a backward pass gives
    /// their gradients (the weights' own, in bfloat16) instead of casting
    /// 3.2M feature-layer gradients back to float32, and the forward pass
    /// casts no weight: together ~10 % of a bf16 step on the thesis network.
    /// An optimiser that changes the weights writes the copies too
    /// (`Adam::step_with`); anything else that does calls
    /// [`Policy::refresh_low_precision`].
    pub fn low_precision_copies(&self) -> &[(String, Tensor)] {
        &self.low
    }

    /// Rewrites the bfloat16 copies from the float32 weights (rounded to
    /// nearest even, as torch casts).
    pub fn refresh_low_precision(&self) -> Result<()> {
        let vars = self.vs.variables();
        tch::no_grad(|| {
            for (name, copy) in &self.low {
                let mut copy = copy.shallow_clone();
                let w = vars.get(name).ok_or_else(|| Error::Weights(format!("no variable {name} to copy")))?;
                copy.f_copy_(w)?;
            }
            Ok(())
        })
    }

    /// What a backward pass differentiates for `params` (named variables of
    /// this network): each one's bfloat16 copy where it has one, else itself.
    pub fn gradient_inputs(&self, params: &[(String, Tensor)]) -> Vec<Tensor> {
        params
            .iter()
            .map(|(name, p)| self.low.iter().find(|(n, _)| n == name).map_or(p, |(_, c)| c).shallow_clone())
            .collect()
    }

    /// The arithmetic of the convolutional extractor.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The kind its image input is best decoded to
    /// ([`crate::obs::decode_batch_as`]): bfloat16 for a bf16 extractor, which
    /// then skips casting it, float32 otherwise.
    pub fn input_kind(&self) -> Kind {
        // The copies exist exactly when the extractor runs in bf16.
        if self.low.is_empty() { Kind::Float } else { Kind::BFloat16 }
    }

    /// The spec this network was built from.
    pub fn spec(&self) -> &NetworkSpec {
        &self.spec
    }

    /// The variables (for optimisers and weight transfer). With bf16, a
    /// change to the weights made through them reaches the forward pass only
    /// after [`Policy::refresh_low_precision`].
    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    /// Mutable variables (see [`Policy::var_store`] on bf16 copies).
    pub fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }

    /// Whether the network has batch norm (the convolutional extractor
    /// does), which cannot train on a minibatch of one sample.
    pub fn has_batch_norm(&self) -> bool {
        self.cnn.is_some()
    }

    /// True when every variable (weights and batch-norm statistics) is
    /// finite: what a learner may publish and an actor may act with.
    pub fn is_finite(&self) -> bool {
        tch::no_grad(|| {
            self.vs.variables().values().all(|v| !v.is_floating_point() || v.isfinite().all().int64_value(&[]) != 0)
        })
    }

    /// The device the variables live on.
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Forward pass on preprocessed float input (`[N, C, H, W]` in 0..1 for
    /// images, `[N, obs_dim]` for vectors). `train` selects batch-norm mode:
    /// batch statistics (and running-stat updates) for PPO updates, running
    /// statistics for acting.
    ///
    /// A recurrent network starts every sample from the zero state here, as
    /// the first step of an episode; [`Policy::forward_seq_t`] carries states.
    pub fn forward_t(&self, obs: &Tensor, train: bool) -> PolicyOutput {
        let features = self.features_t(obs, train);
        match &self.lstm {
            None => self.heads(&features, &features),
            Some(lstm) => {
                let n = features.size()[0];
                let state = LstmState::zeros(n, i64::from(self.spec.lstm_hidden), features.device());
                let starts = Tensor::ones([n], (Kind::Float, features.device()));
                self.recurrent_heads(lstm, &features, n, &state, &starts).0
            }
        }
    }

    /// The extractor's output: the CNN features, or the flattened vector.
    fn features_t(&self, obs: &Tensor, train: bool) -> Tensor {
        match &self.cnn {
            Some(cnn) => cnn.forward_t(obs, train, (!self.low.is_empty()).then_some(&self.low[..])),
            None => obs.flatten(1, -1),
        }
    }

    fn heads(&self, latent_pi: &Tensor, latent_vf: &Tensor) -> PolicyOutput {
        let logits = self.pi.forward(latent_pi).apply(&self.action_net);
        let values = self.vf.forward(latent_vf).apply(&self.value_net).squeeze_dim(-1);
        PolicyOutput { logits, values }
    }

    /// Whether the network is recurrent (has an LSTM state).
    pub fn is_recurrent(&self) -> bool {
        self.lstm.is_some()
    }

    /// Forward pass over `n_seq` sequences of equal length `T`, as
    /// sb3-contrib's `evaluate_actions` and `forward` run them: `obs` holds
    /// `n_seq * T` samples sequence-major (sequence 0's T steps first),
    /// `state` the states `[n_seq, H]` entering each sequence's first step,
    /// `episode_starts` `[n_seq * T]` (1.0 zeroes the state entering that
    /// step). Outputs are per sample in the same order; the state is the one
    /// after each sequence's last step. The extractor's batch norm sees all
    /// `n_seq * T` samples at once (padding included, as in sb3-contrib).
    /// A feed-forward network ignores the state and gives it back.
    pub fn forward_seq_t(
        &self,
        obs: &Tensor,
        n_seq: i64,
        state: &LstmState,
        episode_starts: &Tensor,
        train: bool,
    ) -> (PolicyOutput, LstmState) {
        let features = self.features_t(obs, train);
        match &self.lstm {
            None => {
                (self.heads(&features, &features), LstmState { h: state.h.shallow_clone(), c: state.c.shallow_clone() })
            }
            Some(lstm) => self.recurrent_heads(lstm, &features, n_seq, state, episode_starts),
        }
    }

    fn recurrent_heads(
        &self,
        lstm: &Lstm,
        features: &Tensor,
        n_seq: i64,
        state: &LstmState,
        starts: &Tensor,
    ) -> (PolicyOutput, LstmState) {
        let f = features.size()[1];
        let x = features.view([n_seq, -1, f]);
        let (out, state) = lstm.forward(&x, state, &starts.view([n_seq, -1]));
        let latent_pi = out.flatten(0, 1);
        // shared_lstm: the critic reads the actor's LSTM output, detached.
        (self.heads(&latent_pi, &latent_pi.detach()), state)
    }

    /// Picks actions for a batch in eval mode without gradients: argmax when
    /// `deterministic`, else a sample. Returns `(actions, log_probs, values)`.
    pub fn act(&self, obs: &Tensor, deterministic: bool) -> (Tensor, Tensor, Tensor) {
        tch::no_grad(|| {
            let out = self.forward_t(obs, false);
            let log_p = out.logits.log_softmax(-1, Kind::Float);
            let actions =
                if deterministic { log_p.argmax(-1, false) } else { log_p.exp().multinomial(1, true).squeeze_dim(-1) };
            let lp = log_p.gather(-1, &actions.unsqueeze(-1), false).squeeze_dim(-1);
            (actions, lp, out.values)
        })
    }

    /// Checks `obs` has the shape the spec expects (batch dimension free).
    pub fn check_input(&self, obs: &Tensor) -> Result<()> {
        let s = &self.spec;
        let want: Vec<i64> = match s.representation {
            Representation::Vector => vec![i64::from(s.obs_dim)],
            _ => vec![i64::from(s.channels()), i64::from(s.height), i64::from(s.width)],
        };
        let got = obs.size();
        if got.len() != want.len() + 1 || got[1..] != want[..] {
            return Err(Error::Obs(format!("input shape {got:?}, the network expects [N, {want:?}]")));
        }
        Ok(())
    }
}

/// Floating-point operations of one sample's forward pass of the network of
/// `spec`: 2 per multiply-add of the convolutions, the feature layer, the
/// LSTM step and the heads (biases, batch norm and activations, a few
/// hundred thousand elementwise ops, left out). The thesis SS network at
/// 144x256: 70.3 MFLOP (conv 1: 35x63 outputs x 32 x 25; conv 2: 16x30 x 64
/// x 512; conv 3: 14x28 x 64 x 576; feature layer: 25,088 x 128), RGB+SS
/// 80.9.
pub fn forward_flops(spec: &NetworkSpec) -> f64 {
    let mut macs = 0.0;
    let mut inputs = f64::from(spec.obs_dim);
    if spec.representation != Representation::Vector {
        let (mut c, mut h, mut w) = (f64::from(spec.channels()), spec.height, spec.width);
        for (out, k, s) in [(32u32, 5u32, 4u32), (64, 4, 2), (64, 3, 1)] {
            (h, w) = ((h.saturating_sub(k)) / s + 1, (w.saturating_sub(k)) / s + 1);
            macs += f64::from(h * w * out) * c * f64::from(k * k);
            c = f64::from(out);
        }
        inputs = f64::from(spec.features);
        macs += c * f64::from(h * w) * inputs;
    }
    if spec.lstm_hidden > 0 {
        let hidden = f64::from(spec.lstm_hidden);
        macs += 4.0 * hidden * (inputs + hidden);
        inputs = hidden;
    }
    let width = f64::from(spec.head_width);
    macs += 2.0 * (inputs * width + width * width) + width * (f64::from(spec.num_actions) + 1.0);
    2.0 * macs
}

/// How closely a network's action distributions follow a reference's on
/// the same observations ([`agreement`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Agreement {
    /// Observations compared.
    pub samples: usize,
    /// Mean of `KL(reference || other)` over them, in nats.
    pub mean_kl: f64,
    /// Its largest value.
    pub max_kl: f64,
    /// The fraction whose most likely action is the same.
    pub argmax: f64,
    /// The largest difference of the value estimates.
    pub max_value_diff: f64,
}

/// [`Agreement`] of `other` with `reference`: issue 20 accepts a faster
/// acting precision where mean KL <= 1e-3 and argmax agreement >= 99 %.
pub fn agreement(reference: &PolicyOutput, other: &PolicyOutput) -> Result<Agreement> {
    let (p, q) = (reference.logits.log_softmax(-1, Kind::Double), other.logits.log_softmax(-1, Kind::Double));
    if p.size() != q.size() || reference.values.size() != other.values.size() {
        return Err(Error::Spec(format!(
            "outputs of shapes {:?} and {:?} (values {:?} and {:?})",
            p.size(),
            q.size(),
            reference.values.size(),
            other.values.size()
        )));
    }
    let kl = (p.exp() * (&p - &q)).sum_dim_intlist([-1i64].as_slice(), false, Kind::Double);
    let same = p.argmax(-1, false).eq_tensor(&q.argmax(-1, false)).to_kind(Kind::Double);
    let values = (reference.values.to_kind(Kind::Double) - other.values.to_kind(Kind::Double)).abs();
    let n = kl.size().first().copied().unwrap_or(0);
    if n == 0 {
        return Err(Error::Spec("no observations to compare".into()));
    }
    Ok(Agreement {
        samples: n as usize,
        mean_kl: kl.mean(Kind::Double).f_double_value(&[])?,
        max_kl: kl.max().f_double_value(&[])?,
        argmax: same.mean(Kind::Double).f_double_value(&[])?,
        max_value_diff: values.max().f_double_value(&[])?,
    })
}

/// Categorical log-probabilities of `actions` under `logits`.
pub fn log_prob(logits: &Tensor, actions: &Tensor) -> Tensor {
    logits.log_softmax(-1, Kind::Float).gather(-1, &actions.unsqueeze(-1), false).squeeze_dim(-1)
}

/// Categorical entropy per row of `logits`.
pub fn entropy(logits: &Tensor) -> Tensor {
    let log_p = logits.log_softmax(-1, Kind::Float);
    -(log_p.exp() * log_p).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float)
}

#[cfg(test)]
mod tests;
