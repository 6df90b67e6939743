//! The frozen copy of a policy that acting runs ([`Inference`]).

use tch::nn;
use tch::{Device, Kind, Tensor};

use super::init::BN_EPS;
use super::{ActPrecision, LstmState, Policy, PolicyOutput};
use crate::quant::Int8Linear;
use crate::{Error, Result};

/// The largest batch the int8 feature layer computes; larger ones run in
/// float32, where libtorch's matmul is faster than the int8 kernel's one
/// thread (at 25,088 x 128 on one AVX2 core: batch 4, 0.76 against 0.85 ms;
/// batch 32, 4.99 against 3.40: `quant::tests::int8_profile`).
pub(super) const INT8_MAX_BATCH: i64 = 8;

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
    pub(super) convs: Vec<(Tensor, Tensor, i64)>,
    /// The folded feature layer (None: SB3's MLP policy, a flatten).
    pub(super) feature: Option<(Tensor, Tensor)>,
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
pub(super) fn to_channels_last(t: &Tensor) -> Tensor {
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
    pub(super) fn inference_with(&self, channels_last: bool, precision: ActPrecision) -> Result<Inference> {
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

    pub(super) fn heads(&self, latent: &Tensor) -> PolicyOutput {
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
