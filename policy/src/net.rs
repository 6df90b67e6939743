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

use tch::nn;
use tch::{Device, Kind, Tensor};

use crate::quant::Int8Linear;
use crate::spec::{NetworkSpec, Representation, conv_out};
use crate::{Error, Result};
use segdoom_torchkit::SplitMix64;

/// Draws initial weights from its own seeded generator, so the same seed
/// gives the same network even while other threads use libtorch's global
/// generator (tch::manual_seed would race with them).
pub(crate) struct Seeder(SplitMix64);

impl Seeder {
    fn uniform(&mut self) -> f64 {
        ((self.0.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// Standard normal samples (Box-Muller).
    fn normal(&mut self, n: usize) -> Vec<f32> {
        (0..n)
            .map(|_| {
                let (u, v) = (self.uniform(), self.uniform());
                ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
            })
            .collect()
    }

    /// `torch.nn.init.orthogonal_` for a weight of shape `dims`: QR of a
    /// normal [dims[0], rest] matrix, signs fixed by diag(R), scaled by `gain`.
    fn orthogonal(&mut self, dims: &[i64], gain: f64) -> Result<Tensor> {
        let rows = dims[0];
        let cols: i64 = dims[1..].iter().product();
        let mut flat = Tensor::from_slice(&self.normal((rows * cols) as usize)).f_view([rows, cols])?;
        if rows < cols {
            flat = flat.f_t_()?;
        }
        let (q, r) = Tensor::f_linalg_qr(&flat, "reduced")?;
        let mut q = q * r.f_diag(0)?.f_sign()?;
        if rows < cols {
            q = q.f_t_()?;
        }
        Ok((q * gain).f_contiguous()?.f_view(dims)?)
    }

    /// `n` draws from U(-k, k).
    fn uniform_in(&mut self, n: usize, k: f64) -> Vec<f32> {
        (0..n).map(|_| ((2.0 * self.uniform() - 1.0) * k) as f32).collect()
    }

    /// Overwrites `weight` with an orthogonal draw. (tch's own
    /// `Init::Orthogonal` also returns the flattened matrix for conv weights
    /// without reshaping it back.)
    fn init(&mut self, weight: &mut Tensor, gain: f64) -> Result<()> {
        let q = self.orthogonal(&weight.size(), gain)?.f_to_device(weight.device())?;
        tch::no_grad(|| weight.f_copy_(&q))?;
        Ok(())
    }
}

fn linear(p: nn::Path, i: i64, o: i64, gain: f64, seeder: &mut Seeder) -> Result<nn::Linear> {
    let cfg = nn::LinearConfig { ws_init: nn::Init::Const(0.), bs_init: Some(nn::Init::Const(0.)), bias: true };
    let mut l = nn::linear(p, i, o, cfg);
    seeder.init(&mut l.ws, gain)?;
    Ok(l)
}

fn conv(p: nn::Path, i: i64, o: i64, k: i64, stride: i64, seeder: &mut Seeder) -> Result<nn::Conv2D> {
    let cfg =
        nn::ConvConfig { stride, ws_init: nn::Init::Const(0.), bs_init: nn::Init::Const(0.), ..Default::default() };
    let mut c = nn::conv2d(p, i, o, k, cfg);
    seeder.init(&mut c.ws, std::f64::consts::SQRT_2)?;
    Ok(c)
}

/// PyTorch's batch-norm initialisation (tch's default draws the weight
/// uniformly from 0..1).
fn batch_norm() -> nn::BatchNormConfig {
    nn::BatchNormConfig {
        eps: BN_EPS,
        ws_init: nn::Init::Const(1.),
        bs_init: nn::Init::Const(0.),
        ..Default::default()
    }
}

/// Batch norm's epsilon (PyTorch's and SB3's default), which
/// [`Policy::inference`] folds into the weights.
const BN_EPS: f64 = 1e-5;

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

/// The largest batch the int8 feature layer computes; larger ones run in
/// float32, where libtorch's matmul is faster than the int8 kernel's one
/// thread (at 25,088 x 128 on one AVX2 core: batch 4, 0.76 against 0.85 ms;
/// batch 32, 4.99 against 3.40: `quant::tests::int8_profile`).
const INT8_MAX_BATCH: i64 = 8;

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

struct Cnn {
    convs: Vec<(nn::Conv2D, nn::BatchNorm)>,
    strides: Vec<i64>,
    linear: nn::Linear,
    bn: nn::BatchNorm,
}

/// The variables of the extractor's convolutions and feature layer, by name,
/// in the order [`Cnn::forward_t`] takes them: weight and bias of each.
fn matmul_weights(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let vars = vs.variables();
    let names =
        (0..3).map(|i| format!("features_extractor.cnn.{}", 3 * i)).chain(["features_extractor.linear.0".into()]);
    names
        .flat_map(|layer| ["weight", "bias"].map(|w| format!("{layer}.{w}")))
        .filter_map(|name| vars.get(&name).map(|t| (name, t.shallow_clone())))
        .collect()
}

/// A bfloat16 leaf copy of `t` that gradients stop at.
fn low_copy(t: &Tensor) -> Tensor {
    t.detach().to_kind(Kind::BFloat16).set_requires_grad(true)
}

impl Cnn {
    fn new(p: &nn::Path, spec: &NetworkSpec, seeder: &mut Seeder) -> Result<Self> {
        let cnn = p / "features_extractor" / "cnn";
        let layers = [(spec.channels() as i64, 32, 5, 4), (32, 64, 4, 2), (64, 64, 3, 1)];
        // Indices as in SB3's nn.Sequential: conv, bn, relu, conv, bn, relu, ...
        let convs = layers
            .iter()
            .enumerate()
            .map(|(i, &(c_in, c_out, k, s))| {
                let conv = conv(&cnn / (3 * i).to_string(), c_in, c_out, k, s, seeder)?;
                let bn = nn::batch_norm2d(&cnn / (3 * i + 1).to_string(), c_out, batch_norm());
                Ok((conv, bn))
            })
            .collect::<Result<_>>()?;
        let flat = i64::from(64 * conv_out(spec.height).unwrap_or(1) * conv_out(spec.width).unwrap_or(1));
        let lin = p / "features_extractor" / "linear";
        let features = i64::from(spec.features);
        Ok(Self {
            convs,
            strides: layers.iter().map(|l| l.3).collect(),
            linear: linear(&lin / "0", flat, features, std::f64::consts::SQRT_2, seeder)?,
            bn: nn::batch_norm1d(&lin / "1", features, batch_norm()),
        })
    }

    /// `low`: bfloat16 copies of the weights ([`matmul_weights`]' order) to
    /// compute the convolutions and the feature layer with; `None` runs them
    /// in float32 on the weights themselves.
    fn forward_t(&self, x: &Tensor, train: bool, low: Option<&[(String, Tensor)]>) -> Tensor {
        // Layer i's weight and bias (the convolutions, then the feature layer).
        let layer = |i: usize| -> (&Tensor, Option<&Tensor>) {
            match low {
                Some(l) => (&l[2 * i].1, l.get(2 * i + 1).map(|b| &b.1)),
                None if i < self.convs.len() => (&self.convs[i].0.ws, self.convs[i].0.bs.as_ref()),
                None => (&self.linear.ws, self.linear.bs.as_ref()),
            }
        };
        // NCHW, although channels-last runs this forward and backward 1.3-1.4x
        // as fast at the thesis' batch of 32 on the CPU. libtorch's
        // channels-last batch norm sums each thread's rows in float32: on one
        // thread SS gradients stray from float64's by 1.9e-2 of their scale
        // (NCHW: 1.3e-5; `tests::profile_update_layouts`), and the update
        // failed its comparison with SB3's (learner/tests/sb3_update.rs) in
        // 9 of 10 runs: the biases that feed a batch norm then move its
        // outputs by more than float rounding.
        let mut x = if low.is_some() { x.to_kind(Kind::BFloat16) } else { x.shallow_clone() };
        for (i, ((_, bn), &stride)) in self.convs.iter().zip(&self.strides).enumerate() {
            let (w, b) = layer(i);
            x = x.conv2d(w, b, [stride, stride], [0, 0], [1, 1], 1).apply_t(bn, train).relu();
        }
        let (w, b) = layer(self.convs.len());
        let x = x.flatten(1, -1).linear(w, b);
        x.apply_t(&self.bn, train).relu().to_kind(Kind::Float)
    }
}

struct Head {
    l0: nn::Linear,
    l2: nn::Linear,
}

impl Head {
    fn new(p: nn::Path, inputs: i64, width: i64, seeder: &mut Seeder) -> Result<Self> {
        let g = std::f64::consts::SQRT_2;
        Ok(Self { l0: linear(&p / "0", inputs, width, g, seeder)?, l2: linear(&p / "2", width, width, g, seeder)? })
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        x.apply(&self.l0).tanh().apply(&self.l2).tanh()
    }
}

/// sb3-contrib's `lstm_actor` (`torch.nn.LSTM`, one layer, PyTorch's gate
/// order i, f, g, o), shared by actor and critic: the value head reads its
/// output detached, so only the policy loss trains it and the extractor
/// (`shared_lstm = True`: "only the actor gradient is used").
struct Lstm {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
}

impl Lstm {
    /// PyTorch's LSTM initialisation, U(-1/sqrt(H), 1/sqrt(H)) for every
    /// weight and bias (sb3-contrib leaves it so: its orthogonal init skips
    /// the LSTM), from the policy's own seeded generator.
    fn new(p: nn::Path, inputs: i64, hidden: i64, seeder: &mut Seeder) -> Result<Self> {
        let k = 1.0 / (hidden as f64).sqrt();
        let mut var = |name: &str, dims: &[i64]| -> Result<Tensor> {
            let mut t = p.zeros(name, dims);
            let n: i64 = dims.iter().product();
            let init = Tensor::from_slice(&seeder.uniform_in(n as usize, k)).f_view(dims)?.f_to_device(t.device())?;
            tch::no_grad(|| t.f_copy_(&init))?;
            Ok(t)
        };
        Ok(Self {
            w_ih: var("weight_ih_l0", &[4 * hidden, inputs])?,
            w_hh: var("weight_hh_l0", &[4 * hidden, hidden])?,
            b_ih: var("bias_ih_l0", &[4 * hidden])?,
            b_hh: var("bias_hh_l0", &[4 * hidden])?,
        })
    }

    /// `x`: `[n_seq, T, inputs]`; `starts`: `[n_seq, T]` (1.0 where a step
    /// begins an episode: the state entering it is zeroed, as sb3-contrib's
    /// `_process_sequence` multiplies it by `1 - episode_start`). Returns the
    /// outputs `[n_seq, T, H]` and the state after the last step.
    fn forward(&self, x: &Tensor, state: &LstmState, starts: &Tensor) -> (Tensor, LstmState) {
        let t_len = x.size()[1];
        // The input half of every step's gates in one matmul, as torch's
        // own LSTM computes it.
        let xg = x.linear(&self.w_ih, Some(&self.b_ih));
        let keep = (-starts.to_kind(Kind::Float) + 1.0).unsqueeze(-1);
        let (mut h, mut c) = (state.h.shallow_clone(), state.c.shallow_clone());
        let mut out = Vec::with_capacity(t_len as usize);
        for t in 0..t_len {
            let k = keep.select(1, t);
            let (h_in, c_in) = (&h * &k, &c * &k);
            let gates = xg.select(1, t) + h_in.linear(&self.w_hh, Some(&self.b_hh));
            let g = gates.chunk(4, -1);
            c = g[1].sigmoid() * c_in + g[0].sigmoid() * g[2].tanh();
            h = g[3].sigmoid() * c.tanh();
            out.push(h.shallow_clone());
        }
        (Tensor::stack(&out, 1), LstmState { h, c })
    }
}

/// The LSTM state of a batch of environments (or sequences): `h` and `c`,
/// `[N, lstm_hidden]` each, float32.
#[derive(Debug)]
pub struct LstmState {
    /// The hidden state.
    pub h: Tensor,
    /// The cell state.
    pub c: Tensor,
}

impl LstmState {
    /// The zero state of `n` environments (sb3-contrib's initial state).
    pub fn zeros(n: i64, hidden: i64, device: Device) -> Self {
        let z = || Tensor::zeros([n, hidden], (Kind::Float, device));
        Self { h: z(), c: z() }
    }

    /// A state from flat rows (`n` rows of `hidden` floats each for h and c).
    pub fn from_rows(h: &[f32], c: &[f32], hidden: usize, device: Device) -> Result<Self> {
        if h.len() != c.len() || hidden == 0 || !h.len().is_multiple_of(hidden) {
            return Err(Error::Obs(format!(
                "an LSTM state of {} and {} floats is not whole rows of {hidden}",
                h.len(),
                c.len()
            )));
        }
        let n = (h.len() / hidden) as i64;
        let t = |v: &[f32]| Tensor::from_slice(v).view([n, hidden as i64]).to_device(device);
        Ok(Self { h: t(h), c: t(c) })
    }

    /// Rows of h and c as flat host vectors (for the wire).
    pub fn to_rows(&self) -> Result<(Vec<f32>, Vec<f32>)> {
        let v = |t: &Tensor| Vec::<f32>::try_from(t.to_kind(Kind::Float).to_device(Device::Cpu).flatten(0, -1));
        Ok((v(&self.h)?, v(&self.c)?))
    }

    /// A copy cut off from any graph.
    pub fn detach(&self) -> Self {
        Self { h: self.h.detach(), c: self.c.detach() }
    }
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

/// A frozen float32 copy of a [`Policy`] for acting ([`Policy::inference`]):
/// eval-mode batch norm folded into the convolution and feature-layer
/// weights before it, the policy and value heads fused into three matmuls,
/// convolutions in channels-last, no autograd. The same function as
/// [`Policy::forward_t`] with `train = false` (up to float32 rounding)
/// without the four batch-norm ops and with one matmul chain for both
/// heads. At 144x256, batch 2, on 2 AVX2 cores: 1.81 ms against
/// forward_t's 2.04 ms (SS), 2.08 against 2.12 ms (RGB+SS), of which the
/// convolutions run at ~70 GFLOP/s (a large matmul: ~160) and the feature
/// layer, 12.8 MFLOP on 12.5 MiB of weights, is bound by memory (0.5 ms
/// warm, 0.7 ms cold): see `tests::profile_inference`. It copies the
/// weights: rebuild it when they change.
pub struct Inference {
    /// Folded convolutions: weight, bias, stride.
    convs: Vec<(Tensor, Tensor, i64)>,
    /// The folded feature layer (None: SB3's MLP policy, a flatten).
    feature: Option<(Tensor, Tensor)>,
    /// The same with int8 weights (`ActPrecision::Int8`, CPU only), used
    /// instead of `feature`.
    feature_int8: Option<Int8Linear>,
    /// The LSTM: `[W_ih | W_hh]` (one matmul for both halves of the gates)
    /// and `b_ih + b_hh`.
    lstm: Option<(Tensor, Tensor)>,
    /// The fused heads: the two first layers side by side, the two second
    /// layers block-diagonal, and `[action_net, 0; 0, value_net]`.
    heads: [(Tensor, Tensor); 3],
    num_actions: i64,
    hidden: i64,
    channels_last: bool,
}

impl std::fmt::Debug for Inference {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Inference").field("convs", &self.convs.len()).field("lstm", &self.lstm.is_some()).finish()
    }
}

/// `t` with NHWC strides under its NCHW shape: what libtorch's convolutions
/// take as channels-last (tch has no `memory_format` argument).
///
/// The strides are set outright. libtorch ignores a size-1 dimension's stride
/// when it asks whether a tensor is contiguous, so permuting a one-channel
/// tensor (an SS observation) and back kept its NCHW strides, and the first
/// convolution ran NCHW: acting's SS forward pass (batch 2) took ~1.15x as
/// long that way (`tests::profile_inference`, folded NCHW against
/// channels-last).
fn to_channels_last(t: &Tensor) -> Tensor {
    let s = t.size();
    let [n, c, h, w] = s[..] else { return t.shallow_clone() };
    t.permute([0, 2, 3, 1]).contiguous().as_strided([n, c, h, w], [h * w * c, 1, w * c, c], None)
}

/// Eval-mode batch norm after a layer of weight `w` (`[out, ...]`) and bias
/// `b`, folded into them: `bn(w x + b) = (s w) x + s (b - mean) + beta` with
/// `s = gamma / sqrt(var + eps)`. Computed in float64, returned float32.
fn fold(w: &Tensor, b: Option<&Tensor>, bn: &nn::BatchNorm) -> Result<(Tensor, Tensor)> {
    let d = |t: &Tensor| t.detach().to_kind(Kind::Double);
    let out = w.size()[0];
    let ones = || Tensor::ones([out], (Kind::Double, w.device()));
    let gamma = bn.ws.as_ref().map_or_else(ones, d);
    let beta = bn.bs.as_ref().map_or_else(|| ones() * 0.0, d);
    let s = gamma / (d(&bn.running_var) + BN_EPS).f_sqrt()?;
    let mut shape = vec![out];
    shape.resize(w.dim(), 1);
    let w = d(w) * s.f_view(shape.as_slice())?;
    let b = b.map_or_else(|| ones() * 0.0, d);
    let b = (b - d(&bn.running_mean)) * s + beta;
    Ok((w.f_to_kind(Kind::Float)?.f_contiguous()?, b.f_to_kind(Kind::Float)?))
}

/// A linear layer's weight and bias, detached float32.
fn frozen(l: &nn::Linear) -> (Tensor, Tensor) {
    let w = l.ws.detach().to_kind(Kind::Float);
    let b = l.bs.as_ref().map_or_else(|| Tensor::zeros([w.size()[0]], (Kind::Float, w.device())), |b| b.detach());
    (w, b.to_kind(Kind::Float))
}

/// `[a, 0; 0, b]`.
fn block_diag(a: &Tensor, b: &Tensor) -> Tensor {
    let (sa, sb) = (a.size(), b.size());
    let opts = (Kind::Float, a.device());
    let top = Tensor::cat(&[a.shallow_clone(), Tensor::zeros([sa[0], sb[1]], opts)], 1);
    let bottom = Tensor::cat(&[Tensor::zeros([sb[0], sa[1]], opts), b.shallow_clone()], 1);
    Tensor::cat(&[top, bottom], 0)
}

impl Policy {
    /// A frozen float32 copy of this network for acting ([`Inference`]),
    /// from the weights and batch-norm statistics as they are now.
    pub fn inference(&self) -> Result<Inference> {
        self.inference_with(true, ActPrecision::Float32)
    }

    /// [`Policy::inference`] with the feature layer's weights in
    /// `precision` (int8: on the CPU only).
    pub fn inference_as(&self, precision: ActPrecision) -> Result<Inference> {
        self.inference_with(true, precision)
    }

    /// [`Policy::inference_as`] with the convolutions in NCHW or in
    /// channels-last (the profile compares them).
    fn inference_with(&self, channels_last: bool, precision: ActPrecision) -> Result<Inference> {
        if precision == ActPrecision::Int8 && self.device() != Device::Cpu {
            return Err(Error::Spec(format!(
                "int8 acting runs on the CPU, not {:?}: use act_precision = \"float32\" there",
                self.device()
            )));
        }
        tch::no_grad(|| {
            let (convs, feature) = match &self.cnn {
                Some(cnn) => {
                    let mut convs = Vec::with_capacity(cnn.convs.len());
                    for ((conv, bn), &stride) in cnn.convs.iter().zip(&cnn.strides) {
                        let (w, b) = fold(&conv.ws, conv.bs.as_ref(), bn)?;
                        convs.push((if channels_last { to_channels_last(&w) } else { w }, b, stride));
                    }
                    let (w, b) = fold(&cnn.linear.ws, cnn.linear.bs.as_ref(), &cnn.bn)?;
                    // The flatten reads NCHW order; a channels-last activation
                    // is made contiguous first (6 KiB a sample).
                    (convs, Some((w, b)))
                }
                None => (Vec::new(), None),
            };
            let lstm = self.lstm.as_ref().map(|l| {
                let w = Tensor::cat(&[l.w_ih.detach(), l.w_hh.detach()], 1);
                (w, l.b_ih.detach() + l.b_hh.detach())
            });
            let ((p0, pb0), (v0, vb0)) = (frozen(&self.pi.l0), frozen(&self.vf.l0));
            let ((p2, pb2), (v2, vb2)) = (frozen(&self.pi.l2), frozen(&self.vf.l2));
            let ((a, ab), (v, vb)) = (frozen(&self.action_net), frozen(&self.value_net));
            let heads = [
                (Tensor::cat(&[p0, v0], 0), Tensor::cat(&[pb0, vb0], 0)),
                (block_diag(&p2, &v2), Tensor::cat(&[pb2, vb2], 0)),
                (block_diag(&a, &v), Tensor::cat(&[ab, vb], 0)),
            ];
            let feature_int8 = match (&feature, precision) {
                (Some((w, b)), ActPrecision::Int8) => Some(Int8Linear::new(w, b)?),
                _ => None,
            };
            Ok(Inference {
                convs,
                feature,
                feature_int8,
                lstm,
                heads,
                num_actions: i64::from(self.spec.num_actions),
                hidden: i64::from(self.spec.lstm_hidden),
                channels_last,
            })
        })
    }
}

impl Inference {
    /// The extractor's features of preprocessed input (as
    /// [`Policy::forward_t`] takes it).
    fn features(&self, obs: &Tensor) -> Tensor {
        let Some((w, b)) = &self.feature else {
            return obs.flatten(1, -1);
        };
        let mut x = if self.channels_last { to_channels_last(obs) } else { obs.shallow_clone() };
        for (w, b, stride) in &self.convs {
            x = x.conv2d(w, Some(b), [*stride, *stride], [0, 0], [1, 1], 1);
            let _ = x.relu_();
        }
        let x = x.contiguous().flatten(1, -1);
        let mut x = match &self.feature_int8 {
            // Only built from a valid float32 layer, for its input width.
            Some(q) if x.size()[0] <= INT8_MAX_BATCH => q.forward(&x).unwrap_or_else(|_| x.linear(w, Some(b))),
            _ => x.linear(w, Some(b)),
        };
        let _ = x.relu_();
        x
    }

    fn heads(&self, latent: &Tensor) -> PolicyOutput {
        let [(w0, b0), (w2, b2), (w, b)] = &self.heads;
        let out = latent.linear(w0, Some(b0)).tanh_().linear(w2, Some(b2)).tanh_().linear(w, Some(b));
        // Contiguous, as forward_t's: readers copy them to host vectors.
        let (logits, values) = (out.narrow(1, 0, self.num_actions), out.select(1, self.num_actions));
        PolicyOutput { logits: logits.contiguous(), values: values.contiguous() }
    }

    /// One LSTM step from `(h, c)` (zero when `state` is None) for the
    /// samples whose `keep` is 1 (0 zeroes the state entering the step).
    fn lstm_step(&self, w: &Tensor, b: &Tensor, x: &Tensor, state: Option<(&LstmState, &Tensor)>) -> LstmState {
        let n = x.size()[0];
        let (h, c) = match state {
            Some((s, keep)) => (&s.h * keep, &s.c * keep),
            None => {
                let z = || Tensor::zeros([n, self.hidden], (Kind::Float, x.device()));
                (z(), z())
            }
        };
        let gates = Tensor::cat(&[x.shallow_clone(), h], 1).linear(w, Some(b));
        let g = gates.chunk(4, -1);
        let c = g[1].sigmoid() * c + g[0].sigmoid() * g[2].tanh();
        let h = g[3].sigmoid() * c.tanh();
        LstmState { h, c }
    }

    /// [`Policy::forward_t`] in eval mode: a recurrent network starts every
    /// sample from the zero state.
    pub fn forward(&self, obs: &Tensor) -> PolicyOutput {
        tch::no_grad(|| {
            let features = self.features(obs);
            match &self.lstm {
                None => self.heads(&features),
                Some((w, b)) => self.heads(&self.lstm_step(w, b, &features, None).h),
            }
        })
    }

    /// One step of each of `N` environments in eval mode: what
    /// [`Policy::forward_seq_t`] gives for `N` sequences of length one.
    /// `state`: `[N, H]` each; `starts`: `[N]`, 1.0 zeroes the state
    /// entering the step. A feed-forward network gives the state back.
    pub fn step(&self, obs: &Tensor, state: &LstmState, starts: &Tensor) -> (PolicyOutput, LstmState) {
        tch::no_grad(|| {
            let features = self.features(obs);
            match &self.lstm {
                None => (self.heads(&features), LstmState { h: state.h.shallow_clone(), c: state.c.shallow_clone() }),
                Some((w, b)) => {
                    let keep = (-starts.to_kind(Kind::Float) + 1.0).unsqueeze(-1);
                    let next = self.lstm_step(w, b, &features, Some((state, &keep)));
                    (self.heads(&next.h), next)
                }
            }
        })
    }

    /// Whether the network is recurrent.
    pub fn is_recurrent(&self) -> bool {
        self.lstm.is_some()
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
mod tests {
    use super::*;

    #[test]
    fn conv_weights_are_orthogonal_rows() {
        let p = Policy::new(NetworkSpec::thesis(Representation::Ss, 1), Device::Cpu, 0).expect("build");
        let w = &p.var_store().variables()["features_extractor.cnn.3.weight"];
        assert_eq!(w.size(), [64, 32, 4, 4]);
        // 64 rows of 512: orthonormal rows scaled by the gain sqrt(2).
        let m = w.view([64, 512]);
        let gram = m.matmul(&m.tr()) / 2.0;
        let eye = Tensor::eye(64, (Kind::Float, Device::Cpu));
        assert!(gram.allclose(&eye, 1e-4, 1e-4, false));
        // Batch norm starts as the identity, as in PyTorch.
        let bn = &p.var_store().variables()["features_extractor.cnn.1.weight"];
        assert!(bn.allclose(&Tensor::ones([32], (Kind::Float, Device::Cpu)), 0., 0., false));
    }

    #[test]
    fn flatten_size_matches_the_thesis() {
        assert_eq!(conv_out(144), Some(14));
        assert_eq!(conv_out(256), Some(28));
        assert_eq!(64 * 14 * 28, 25_088);
        assert_eq!(conv_out(33), Some(1));
        assert_eq!(conv_out(32), None);
    }

    #[test]
    fn shapes_modes_and_determinism() {
        let spec = NetworkSpec::thesis(Representation::RgbSs, 1).with_frame(72, 128);
        let a = Policy::new(spec.clone(), Device::Cpu, 7).expect("build");
        let b = Policy::new(spec, Device::Cpu, 7).expect("build");
        let x = Tensor::rand([3, 4, 72, 128], (Kind::Float, Device::Cpu));
        a.check_input(&x).expect("shape");
        let (oa, ob) = (a.forward_t(&x, false), b.forward_t(&x, false));
        assert_eq!(oa.logits.size(), [3, 18]);
        assert_eq!(oa.values.size(), [3]);
        assert!(oa.logits.allclose(&ob.logits, 0., 0., false), "same seed, same network");
        // Train mode normalises with batch statistics: a different function.
        let t = a.forward_t(&x, true);
        assert!(!t.logits.allclose(&oa.logits, 1e-6, 1e-6, false));
        // The action head starts near uniform (gain 0.01).
        assert!(f64::try_from(oa.logits.abs().max()).expect("scalar") < 0.5);
        let (actions, lp, v) = a.act(&x, true);
        assert_eq!((actions.size(), lp.size(), v.size()), (vec![3], vec![3], vec![3]));
        assert!(a.check_input(&Tensor::zeros([3, 3, 72, 128], (Kind::Float, Device::Cpu))).is_err());
    }

    #[test]
    fn mlp_policy_for_vectors() {
        let p = Policy::new(NetworkSpec::mlp(4, 2), Device::Cpu, 0).expect("build");
        let out = p.forward_t(&Tensor::zeros([5, 4], (Kind::Float, Device::Cpu)), false);
        assert_eq!(out.logits.size(), [5, 2]);
        let names: Vec<String> = p.var_store().variables().into_keys().collect();
        assert!(names.contains(&"mlp_extractor.policy_net.0.weight".to_string()), "{names:?}");
        assert_eq!(names.len(), 12);
    }

    #[test]
    fn bf16_extractor_tracks_f32_and_trains_through_its_copies() {
        let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(72, 128);
        let mut p = Policy::new(spec.clone(), Device::Cpu, 3).expect("build");
        let x = Tensor::rand([8, 1, 72, 128], (Kind::Float, Device::Cpu));
        let f32_out = p.forward_t(&x, true);
        assert!(p.low_precision_copies().is_empty(), "float32 keeps no copies");
        p.set_precision(Precision::Bf16);
        let out = p.forward_t(&x, true);
        assert_eq!(out.logits.kind(), Kind::Float, "heads stay float32");
        // bfloat16 keeps 8 bits of mantissa: close to, but not equal to, f32.
        let diff = f64::try_from((&out.values - &f32_out.values).abs().max()).expect("scalar");
        let scale = f64::try_from(f32_out.values.abs().max()).expect("scalar");
        assert!(diff > 0.0, "the bf16 path must not be the f32 one");
        assert!(diff < 0.05 * scale.max(1e-3), "diff {diff} against values up to {scale}");
        // It computes with bfloat16 copies of its matmul weights: the weights rounded.
        let vars = p.var_store().variables();
        let copies = p.low_precision_copies();
        assert_eq!(copies.len(), 8, "3 convolutions and the feature layer, weight and bias each");
        for (name, c) in copies {
            assert_eq!(c.kind(), Kind::BFloat16, "{name}");
            assert!(c.equal(&vars[name].to_kind(Kind::BFloat16)), "{name} is not its weight rounded");
        }
        // Gradients stop at the copies (bfloat16); the rest are float32.
        let mut params: Vec<(String, Tensor)> = vars.into_iter().filter(|(_, t)| t.requires_grad()).collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let loss = out.values.sum(Kind::Float) + out.logits.sum(Kind::Float);
        let grads = Tensor::run_backward(&[loss], &p.gradient_inputs(&params), false, false);
        for ((name, _), g) in params.iter().zip(&grads) {
            let copied = p.low_precision_copies().iter().any(|(n, _)| n == name);
            assert_eq!(g.kind(), if copied { Kind::BFloat16 } else { Kind::Float }, "{name}");
            assert!(f64::try_from(g.abs().sum(Kind::Float)).expect("scalar") > 0.0, "{name} got no gradient");
        }
        // New weights from outside refresh the copies.
        let before = p.low_precision_copies()[0].1.copy();
        let other = Policy::new(spec, Device::Cpu, 9).expect("build").to_safetensors().expect("bytes");
        p.load_safetensors(&other).expect("load");
        let (name, now) = &p.low_precision_copies()[0];
        assert!(!now.equal(&before), "the copy must follow the loaded weights");
        assert!(now.equal(&p.var_store().variables()[name].to_kind(Kind::BFloat16)));
    }

    /// The LSTM under sb3-contrib's names, carried across steps: stepping
    /// one observation at a time gives what one pass over the sequences
    /// gives, an episode start zeroes the state entering it, and the value
    /// loss trains neither the LSTM nor the extractor (shared_lstm).
    #[test]
    fn the_lstm_carries_state_resets_at_episode_starts_and_only_the_actor_trains_it() {
        let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 36).with_lstm(16);
        let p = Policy::new(spec, Device::Cpu, 3).expect("build");
        let vars = p.var_store().variables();
        for (name, dims) in [
            ("lstm_actor.weight_ih_l0", vec![64, 128]),
            ("lstm_actor.weight_hh_l0", vec![64, 16]),
            ("lstm_actor.bias_ih_l0", vec![64]),
            ("lstm_actor.bias_hh_l0", vec![64]),
            ("mlp_extractor.policy_net.0.weight", vec![64, 16]),
        ] {
            assert_eq!(vars[name].size(), dims, "{name}");
        }
        assert!(f64::try_from(vars["lstm_actor.weight_hh_l0"].abs().max()).unwrap() <= 0.25, "U(-1/sqrt(16), ..)");
        let (n_seq, t) = (2i64, 5i64);
        let obs = Tensor::rand([n_seq * t, 1, 36, 36], (Kind::Float, Device::Cpu));
        let state = LstmState {
            h: Tensor::randn([n_seq, 16], (Kind::Float, Device::Cpu)) * 0.3,
            c: Tensor::randn([n_seq, 16], (Kind::Float, Device::Cpu)) * 0.3,
        };
        // Sequence 1 starts an episode at its step 3.
        let mut starts = vec![0f32; (n_seq * t) as usize];
        starts[(t + 3) as usize] = 1.0;
        let starts = Tensor::from_slice(&starts);
        let (whole, last) = tch::no_grad(|| p.forward_seq_t(&obs, n_seq, &state, &starts, false));
        let mut s = state.detach();
        let mut stepped = Vec::new();
        for i in 0..t {
            let rows = Tensor::from_slice(&[i, t + i]);
            let (out, next) = tch::no_grad(|| {
                p.forward_seq_t(&obs.index_select(0, &rows), n_seq, &s, &starts.index_select(0, &rows), false)
            });
            stepped.push(out.logits);
            s = next;
        }
        let stepped = Tensor::stack(&stepped, 1).view([n_seq * t, -1]);
        assert!(whole.logits.allclose(&stepped, 1e-5, 1e-6, false));
        assert!(last.h.allclose(&s.h, 1e-5, 1e-6, false) && last.c.allclose(&s.c, 1e-5, 1e-6, false));
        // From its episode start on, sequence 1 is what a zero state gives.
        let tail = Tensor::from_slice(&[t + 3, t + 4]);
        let fresh = LstmState::zeros(1, 16, Device::Cpu);
        let (restart, _) = tch::no_grad(|| {
            p.forward_seq_t(&obs.index_select(0, &tail), 1, &fresh, &Tensor::from_slice(&[1f32, 0.]), false)
        });
        assert!(whole.logits.index_select(0, &tail).allclose(&restart.logits, 1e-5, 1e-6, false));
        // ...and before it the carried state matters.
        let head = Tensor::from_slice(&[t, t + 1]);
        let (cold, _) = tch::no_grad(|| {
            p.forward_seq_t(&obs.index_select(0, &head), 1, &fresh, &Tensor::from_slice(&[0f32, 0.]), false)
        });
        assert!(!whole.logits.index_select(0, &head).allclose(&cold.logits, 1e-4, 1e-5, false));
        // forward_t is every sample's first step.
        let (first, _) = tch::no_grad(|| {
            p.forward_seq_t(
                &obs,
                n_seq * t,
                &LstmState::zeros(n_seq * t, 16, Device::Cpu),
                &Tensor::zeros([n_seq * t], (Kind::Float, Device::Cpu)),
                false,
            )
        });
        assert!(tch::no_grad(|| p.forward_t(&obs, false)).logits.allclose(&first.logits, 1e-6, 1e-7, false));
        // The value loss reaches the value head only.
        let (out, _) = p.forward_seq_t(&obs, n_seq, &state, &starts, true);
        let names = ["lstm_actor.weight_ih_l0", "features_extractor.linear.0.weight", "value_net.weight"];
        let inputs: Vec<Tensor> = names.iter().map(|n| vars[*n].shallow_clone()).collect();
        let grads = Tensor::run_backward(&[out.values.sum(Kind::Float)], &inputs, false, true);
        // (An input the loss does not reach gets an undefined gradient.)
        let reached = |g: &Tensor| g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0;
        assert!(!reached(&grads[0]), "the value loss trains the LSTM");
        assert!(!reached(&grads[1]), "the value loss trains the extractor");
        assert!(reached(&grads[2]));
    }

    /// Batch-norm layers (their weight, bias and running statistics) set
    /// away from the identity they start as, so folding them is tested.
    /// `n` uniform samples in [0, 1) from our own seeded generator: tests
    /// run in parallel threads, which share libtorch's global one.
    fn uniform(seeder: &mut Seeder, n: usize) -> Tensor {
        Tensor::from_slice(&(0..n).map(|_| seeder.uniform() as f32).collect::<Vec<_>>())
    }

    fn randomise_batch_norm(p: &Policy) {
        let vars = p.var_store().variables();
        let mut seeder = Seeder(SplitMix64(7));
        tch::no_grad(|| {
            // Sorted: the same names get the same draws in every run.
            let mut names: Vec<&str> = vars.keys().filter_map(|n| n.strip_suffix(".running_mean")).collect();
            names.sort_unstable();
            for name in names {
                let n = vars[&format!("{name}.running_mean")].size()[0] as usize;
                let s = &mut seeder;
                for (var, value) in [
                    ("running_mean", Tensor::from_slice(&s.normal(n)) * 0.3),
                    ("running_var", uniform(s, n) * 1.5 + 0.2),
                    ("weight", uniform(s, n) + 0.5),
                    ("bias", Tensor::from_slice(&s.normal(n)) * 0.2),
                ] {
                    let mut t = vars[&format!("{name}.{var}")].shallow_clone();
                    t.copy_(&value);
                }
            }
        });
    }

    /// The largest difference of `a` and `b` relative to `b`'s largest value.
    fn rel_diff(a: &Tensor, b: &Tensor) -> f64 {
        let d = f64::try_from((a - b).abs().max()).unwrap();
        d / f64::try_from(b.abs().max()).unwrap().max(1e-6)
    }

    /// The folded network is the eval-mode network: logits (hence the
    /// action distribution) and values within float32 rounding, for the
    /// thesis representations, channels-last or not, and the MLP policy.
    #[test]
    fn inference_equals_the_eval_mode_forward_pass() {
        for repr in [Representation::Ss, Representation::RgbSs, Representation::SsStack] {
            let spec = NetworkSpec::thesis(repr, 4).with_frame(72, 128);
            let p = Policy::new(spec.clone(), Device::Cpu, 11).unwrap();
            randomise_batch_norm(&p);
            let x = Tensor::rand([3, i64::from(spec.channels()), 72, 128], (Kind::Float, Device::Cpu));
            let want = tch::no_grad(|| p.forward_t(&x, false));
            for channels_last in [true, false] {
                let got = p.inference_with(channels_last, ActPrecision::Float32).unwrap().forward(&x);
                assert_eq!(got.logits.size(), want.logits.size());
                assert_eq!(got.values.size(), want.values.size());
                let (dl, dv) = (rel_diff(&got.logits, &want.logits), rel_diff(&got.values, &want.values));
                assert!(dl < 1e-4 && dv < 1e-4, "{repr:?} channels_last {channels_last}: logits {dl}, values {dv}");
                let (pg, pw) = (got.logits.softmax(-1, Kind::Float), want.logits.softmax(-1, Kind::Float));
                assert!(f64::try_from((pg - pw).abs().max()).unwrap() < 1e-5, "action probabilities differ");
            }
        }
        let p = Policy::new(NetworkSpec::mlp(4, 3), Device::Cpu, 2).unwrap();
        let x = Tensor::randn([5, 4], (Kind::Float, Device::Cpu));
        let (got, want) = (p.inference().unwrap().forward(&x), tch::no_grad(|| p.forward_t(&x, false)));
        assert!(rel_diff(&got.logits, &want.logits) < 1e-5 && rel_diff(&got.values, &want.values) < 1e-5);
    }

    /// A recurrent network's frozen step is one step of `forward_seq_t`,
    /// state and episode starts included.
    #[test]
    fn inference_steps_the_lstm_as_forward_seq_t() {
        let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 36).with_lstm(16);
        let p = Policy::new(spec, Device::Cpu, 5).unwrap();
        randomise_batch_norm(&p);
        let inf = p.inference().unwrap();
        assert!(inf.is_recurrent());
        let opts = (Kind::Float, Device::Cpu);
        let obs = Tensor::rand([3, 1, 36, 36], opts);
        let state = LstmState { h: Tensor::randn([3, 16], opts) * 0.3, c: Tensor::randn([3, 16], opts) * 0.3 };
        let starts = Tensor::from_slice(&[0f32, 1., 0.]);
        let (want, want_s) = tch::no_grad(|| p.forward_seq_t(&obs, 3, &state, &starts, false));
        let (got, got_s) = inf.step(&obs, &state, &starts);
        assert!(rel_diff(&got.logits, &want.logits) < 1e-4 && rel_diff(&got.values, &want.values) < 1e-4);
        assert!(rel_diff(&got_s.h, &want_s.h) < 1e-4 && rel_diff(&got_s.c, &want_s.c) < 1e-4);
        let zero = tch::no_grad(|| p.forward_t(&obs, false));
        assert!(rel_diff(&inf.forward(&obs).logits, &zero.logits) < 1e-4, "forward starts from the zero state");
    }

    /// Blocky class masks as a mask observation looks (regions of one
    /// class), `n` of them, preprocessed for `spec`.
    fn mask_like(spec: &NetworkSpec, n: i64) -> Tensor {
        let c = i64::from(spec.channels());
        let mut seeder = Seeder(SplitMix64(11));
        let coarse = (uniform(&mut seeder, (n * c * 9 * 16) as usize) * 256.0).floor().view([n, c, 9, 16]);
        let full = coarse.upsample_nearest2d([i64::from(spec.height), i64::from(spec.width)], None, None);
        crate::obs::preprocess(spec, &full.to_kind(Kind::Uint8))
    }

    #[test]
    fn int8_acting_keeps_the_action_distribution() {
        // Every input is drawn from seeded generators of our own, so the
        // figures are the same in every run, whatever runs beside it.
        for repr in [Representation::Ss, Representation::RgbSs] {
            let spec = NetworkSpec::thesis(repr, 1);
            let p = Policy::new(spec.clone(), Device::Cpu, 5).unwrap();
            randomise_batch_norm(&p);
            // The seeded action head (gain 0.01) gives uniform actions, on
            // which any precision agrees: scaled to a trained policy's (the
            // thesis runs here reach ~2.6 nats of the 2.89 of 18 actions).
            let vars = p.var_store().variables();
            tch::no_grad(|| {
                let mut w = vars["action_net.weight"].shallow_clone();
                let _ = w.g_mul_scalar_(100.0);
            });
            let x = mask_like(&spec, 200);
            let (f32_net, int8_net) = (p.inference().unwrap(), p.inference_as(ActPrecision::Int8).unwrap());
            // Acting's batches (int8 computes up to INT8_MAX_BATCH at once).
            let parts: Vec<(PolicyOutput, PolicyOutput)> =
                x.split(INT8_MAX_BATCH, 0).iter().map(|p| (f32_net.forward(p), int8_net.forward(p))).collect();
            let cat = |f: fn(&(PolicyOutput, PolicyOutput)) -> &PolicyOutput| PolicyOutput {
                logits: Tensor::cat(&parts.iter().map(|p| f(p).logits.shallow_clone()).collect::<Vec<_>>(), 0),
                values: Tensor::cat(&parts.iter().map(|p| f(p).values.shallow_clone()).collect::<Vec<_>>(), 0),
            };
            let (want, got) = (cat(|p| &p.0), cat(|p| &p.1));
            // A larger batch runs the float32 layer.
            let big = x.narrow(0, 0, INT8_MAX_BATCH + 1);
            assert!(f32_net.forward(&big).logits.equal(&int8_net.forward(&big).logits), "{repr:?}");
            let entropy = f64::try_from(entropy(&want.logits).mean(Kind::Float)).unwrap();
            assert!(entropy < 2.75, "{repr:?}: the reference is as peaked as a trained one ({entropy:.2} nats)");
            let a = agreement(&want, &got).unwrap();
            // Issue 20's KL bound. Its argmax bound (99 %) is checked on real
            // games with trained policies (`segdoom bench actor --rows
            // ss_int8 --policy`, 99.4 % there): these random blocks and
            // weights leave more near-ties between the two likeliest
            // actions, which any rounding flips (97.5 % here).
            assert!(a.mean_kl <= 1e-3 && a.argmax >= 0.95, "{repr:?}: {a:?}");
            assert!(a.mean_kl > 0.0, "{repr:?}: the int8 layer ran ({a:?})");
            assert_eq!(agreement(&want, &want).unwrap().mean_kl, 0.0);
        }
        // A network without a feature layer (SB3's MLP policy) has nothing
        // to quantise: the same outputs.
        let mlp = Policy::new(NetworkSpec::mlp(4, 2), Device::Cpu, 1).unwrap();
        let v = Tensor::randn([5, 4], (Kind::Float, Device::Cpu));
        let (a, b) = (mlp.inference().unwrap().forward(&v), mlp.inference_as(ActPrecision::Int8).unwrap().forward(&v));
        assert!(a.logits.equal(&b.logits) && a.values.equal(&b.values));
    }

    /// The extractor's layers applied to `x` in the layout it comes in
    /// (libtorch keeps a channels-last input channels-last throughout).
    fn features_in(cnn: &Cnn, x: &Tensor, train: bool) -> Tensor {
        let mut x = x.shallow_clone();
        for ((conv, bn), &s) in cnn.convs.iter().zip(&cnn.strides) {
            x = x.conv2d(&conv.ws, conv.bs.as_ref(), [s, s], [0, 0], [1, 1], 1).apply_t(bn, train).relu();
        }
        x.flatten(1, -1).linear(&cnn.linear.ws, cnn.linear.bs.as_ref()).apply_t(&cnn.bn, train).relu()
    }

    /// The extractor in float64, NCHW, with leaf copies of the convolution
    /// weights to read gradients from: the ground truth for the layouts.
    fn f64_features(cnn: &Cnn, x: &Tensor, train: bool) -> (Tensor, Vec<Tensor>) {
        let d = |t: &Tensor| t.detach().to_kind(Kind::Double);
        let bn = |x: &Tensor, bn: &nn::BatchNorm| {
            let (w, b) = (bn.ws.as_ref().map(d), bn.bs.as_ref().map(d));
            let (m, v) = (d(&bn.running_mean), d(&bn.running_var));
            Tensor::batch_norm(x, w.as_ref(), b.as_ref(), Some(&m), Some(&v), train, 0.1, BN_EPS, false)
        };
        let mut x = d(x);
        let mut leaves = Vec::new();
        for ((conv, norm), &s) in cnn.convs.iter().zip(&cnn.strides) {
            let w = d(&conv.ws).set_requires_grad(true);
            x = bn(&x.conv2d(&w, conv.bs.as_ref().map(d).as_ref(), [s, s], [0, 0], [1, 1], 1), norm).relu();
            leaves.push(w);
        }
        let x = x.flatten(1, -1).linear(&d(&cnn.linear.ws), cnn.linear.bs.as_ref().map(d).as_ref());
        (bn(&x, &cnn.bn).relu(), leaves)
    }

    #[test]
    fn channels_last_has_nhwc_strides_whatever_the_channels() {
        for [n, c, h, w] in [[2i64, 1, 5, 7], [2, 4, 5, 7], [1, 3, 6, 4], [1, 1, 3, 3]] {
            let t = Tensor::arange(n * c * h * w, (Kind::Float, Device::Cpu)).view([n, c, h, w]);
            let cl = to_channels_last(&t);
            assert!(cl.equal(&t), "{:?}: values moved", t.size());
            assert_eq!(cl.stride(), [h * w * c, 1, w * c, c], "{:?}", t.size());
            // What the strides are for: libtorch runs the convolution
            // channels-last (its output says so), one channel or not. With
            // one channel, permuting and back kept NCHW strides here.
            let k = Tensor::ones([8, c, 2, 2], (Kind::Float, Device::Cpu));
            let out = cl.conv2d(&k, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1);
            assert_eq!(out.stride()[1], 1, "{:?}: the convolution ran NCHW", t.size());
            assert!(out.allclose(&t.conv2d(&k, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1), 1e-5, 1e-5, false));
        }
        // Anything but 4-d passes through.
        let v = Tensor::ones([3, 4], (Kind::Float, Device::Cpu));
        assert_eq!(to_channels_last(&v).stride(), v.stride());
    }

    /// Why the update stays NCHW: its forward and backward at the thesis
    /// batch in both layouts, time and the convolution gradients' distance to
    /// float64's: `cargo test --release -p segdoom-policy --lib
    /// profile_update_layouts -- --ignored --nocapture`.
    #[test]
    #[ignore = "a timing profile, not a check"]
    fn profile_update_layouts() {
        for repr in [Representation::Ss, Representation::RgbSs] {
            let spec = NetworkSpec::thesis(repr, 1);
            let p = Policy::new(spec.clone(), Device::Cpu, 1).unwrap();
            let cnn = p.cnn.as_ref().unwrap();
            let shape = [32, i64::from(spec.channels()), i64::from(spec.height), i64::from(spec.width)];
            let x = Tensor::rand(shape, (Kind::Float, Device::Cpu));
            let weights: Vec<Tensor> = cnn.convs.iter().map(|(c, _)| c.ws.shallow_clone()).collect();
            let gradients = |f: &dyn Fn() -> Tensor| {
                for w in &weights {
                    let mut g = w.grad();
                    if g.defined() {
                        let _ = g.zero_();
                    }
                }
                let out = f();
                (&out * &out).sum(Kind::Float).backward();
                weights.iter().map(|w| w.grad().copy()).collect::<Vec<_>>()
            };
            let (out, leaves) = f64_features(cnn, &x, true);
            (&out * &out).sum(Kind::Double).backward();
            let exact: Vec<Tensor> = leaves.iter().map(|l| l.grad().to_kind(Kind::Float)).collect();
            let error = |g: Vec<Tensor>| g.iter().zip(&exact).map(|(g, e)| rel_diff(g, e)).fold(0.0, f64::max);
            for threads in [1, 2] {
                tch::set_num_threads(threads);
                let nchw = || features_in(cnn, &x, true);
                let cl = || features_in(cnn, &to_channels_last(&x), true);
                let (en, ec) = (error(gradients(&nchw)), error(gradients(&cl)));
                let step = |f: &dyn Fn() -> Tensor| time_ms(|| f().sum(Kind::Float).backward());
                let (tn, tc) = (step(&nchw), step(&cl));
                println!(
                    "{repr:?}, threads {threads}, batch 32, extractor forward+backward: NCHW {tn:.1} ms, \
                     channels-last {tc:.1} ms ({:.2}x); convolution gradients from float64's: NCHW {en:.1e}, \
                     channels-last {ec:.1e}",
                    tn / tc
                );
            }
        }
    }

    /// Milliseconds per call of `f`, the median of 7 rounds of 20 calls.
    fn time_ms(mut f: impl FnMut()) -> f64 {
        for _ in 0..10 {
            f();
        }
        let mut rounds: Vec<f64> = (0..7)
            .map(|_| {
                let t = std::time::Instant::now();
                for _ in 0..20 {
                    f();
                }
                t.elapsed().as_secs_f64() * 1e3 / 20.0
            })
            .collect();
        rounds.sort_by(f64::total_cmp);
        rounds[3]
    }

    /// The profile of acting's forward pass at the thesis frame, batch 2
    /// (two envs), for the variants: `cargo test --release -p
    /// segdoom-policy --lib profile_inference -- --ignored --nocapture`.
    #[test]
    #[ignore = "a timing profile, not a check"]
    fn profile_inference() {
        let opts = (Kind::Float, Device::Cpu);
        let n = 1024;
        let (a, b) = (Tensor::rand([n, n], opts), Tensor::rand([n, n], opts));
        for threads in [1, 2] {
            tch::set_num_threads(threads);
            let ms = time_ms(|| {
                let _ = a.matmul(&b);
            });
            println!("threads {threads}: {n}^3 matmul {ms:.2} ms = {:.1} GFLOP/s", 2.0 * (n as f64).powi(3) / ms / 1e6);
        }
        // What the engine's frames do to the caches between two actions.
        let mut evict = Tensor::zeros([16 << 20], opts);
        for repr in [Representation::Ss, Representation::RgbSs] {
            let spec = NetworkSpec::thesis(repr, 1);
            let p = Policy::new(spec.clone(), Device::Cpu, 1).unwrap();
            randomise_batch_norm(&p);
            let x = Tensor::rand([2, i64::from(spec.channels()), 144, 256], opts);
            let (nchw, cl) = (
                p.inference_with(false, ActPrecision::Float32).unwrap(),
                p.inference_with(true, ActPrecision::Float32).unwrap(),
            );
            println!("{repr:?}: {:.1} MFLOP a sample", forward_flops(&spec) / 1e6);
            for threads in [1, 2] {
                tch::set_num_threads(threads);
                // Layer by layer, channels-last.
                let mut h = to_channels_last(&x);
                let mut layers = Vec::new();
                for (w, b, s) in &cl.convs {
                    let conv = |h: &Tensor| h.conv2d(w, Some(b), [*s, *s], [0, 0], [1, 1], 1).relu();
                    layers.push(format!("{:.3}", time_ms(|| drop(conv(&h)))));
                    h = conv(&h);
                }
                // The same convolutions as one im2col and one matmul each (NCHW).
                let mut h2 = x.shallow_clone();
                let mut unfolded = Vec::new();
                for (w, b, s) in &nchw.convs {
                    let k = w.size()[2];
                    let conv = |h: &Tensor| {
                        let (hh, ww) = (h.size()[2], h.size()[3]);
                        let cols = h.im2col([k, k], [1, 1], [0, 0], [*s, *s]);
                        let out = w.view([w.size()[0], -1]).matmul(&cols) + b.view([1, -1, 1]);
                        out.view([h.size()[0], w.size()[0], (hh - k) / s + 1, (ww - k) / s + 1]).relu()
                    };
                    unfolded.push(format!("{:.3}", time_ms(|| drop(conv(&h2)))));
                    h2 = conv(&h2);
                }
                println!("  threads {threads}: im2col convolutions {} ms", unfolded.join(" "));
                let flat = h.contiguous().flatten(1, -1);
                let (w, b) = cl.feature.as_ref().unwrap();
                layers.push(format!("{:.3}", time_ms(|| drop(flat.linear(w, Some(b)).relu()))));
                let mut cold = Vec::new();
                for _ in 0..20 {
                    let _ = evict.fill_(1.0);
                    let t = std::time::Instant::now();
                    let _ = flat.linear(w, Some(b)).relu();
                    cold.push(t.elapsed().as_secs_f64() * 1e3);
                }
                cold.sort_by(f64::total_cmp);
                let f = flat.linear(w, Some(b)).relu();
                layers.push(format!("{:.3}", time_ms(|| drop(cl.heads(&f)))));
                let eval = time_ms(|| drop(tch::no_grad(|| p.forward_t(&x, false))));
                let folded = time_ms(|| drop(nchw.forward(&x)));
                let last = time_ms(|| drop(cl.forward(&x)));
                println!(
                    "  threads {threads}, batch 2: forward_t {eval:.3} ms, folded NCHW {folded:.3} ms, folded \
                     channels-last {last:.3} ms; its layers (conv 1-3, feature, heads) {} ms; feature layer after \
                     evicting the caches {:.3} ms",
                    layers.join(" "),
                    cold[10]
                );
            }
        }
    }

    #[test]
    fn flop_count_of_the_thesis_network() {
        let ss = forward_flops(&NetworkSpec::thesis(Representation::Ss, 1));
        let convs = 2.0 * (35.0 * 63.0 * 32.0 * 25.0 + 16.0 * 30.0 * 64.0 * 512.0 + 14.0 * 28.0 * 64.0 * 576.0);
        let heads = 2.0 * (2.0 * (128.0 * 64.0 + 64.0 * 64.0) + 64.0 * 19.0);
        assert_eq!(ss, convs + 2.0 * 25_088.0 * 128.0 + heads);
        assert!((ss / 1e6 - 70.3).abs() < 0.1, "{ss}");
        let rgb_ss = forward_flops(&NetworkSpec::thesis(Representation::RgbSs, 1));
        assert_eq!(rgb_ss - ss, 2.0 * 35.0 * 63.0 * 32.0 * 25.0 * 3.0, "three more input channels");
    }
}
