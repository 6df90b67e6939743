//! The recurrent core: sb3-contrib's shared LSTM.

use tch::nn;
use tch::{Device, Kind, Tensor};

use super::init::Seeder;
use crate::{Error, Result};

/// sb3-contrib's `lstm_actor` (`torch.nn.LSTM`, one layer, PyTorch's gate
/// order i, f, g, o), shared by actor and critic: the value head reads its
/// output detached, so only the policy loss trains it and the extractor
/// (`shared_lstm = True`: "only the actor gradient is used").
pub(super) struct Lstm {
    pub(super) w_ih: Tensor,
    pub(super) w_hh: Tensor,
    pub(super) b_ih: Tensor,
    pub(super) b_hh: Tensor,
}

impl Lstm {
    /// PyTorch's LSTM initialisation, U(-1/sqrt(H), 1/sqrt(H)) for every
    /// weight and bias (sb3-contrib leaves it so: its orthogonal init skips
    /// the LSTM), from the policy's own seeded generator.
    pub(super) fn new(p: nn::Path, inputs: i64, hidden: i64, seeder: &mut Seeder) -> Result<Self> {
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
    pub(super) fn forward(&self, x: &Tensor, state: &LstmState, starts: &Tensor) -> (Tensor, LstmState) {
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
