//! SB3's initialisation (`ActorCriticPolicy.init_weights`, the module
//! docs) from the policy's own seeded generator.

use tch::Tensor;
use tch::nn;

use crate::Result;
use segdoom_torchkit::SplitMix64;

/// Draws initial weights from its own seeded generator, so the same seed
/// gives the same network even while other threads use libtorch's global
/// generator (tch::manual_seed would race with them).
pub(crate) struct Seeder(pub(super) SplitMix64);

impl Seeder {
    pub(super) fn uniform(&mut self) -> f64 {
        ((self.0.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// Standard normal samples (Box-Muller).
    pub(super) fn normal(&mut self, n: usize) -> Vec<f32> {
        (0..n)
            .map(|_| {
                let (u, v) = (self.uniform(), self.uniform());
                ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
            })
            .collect()
    }

    /// `torch.nn.init.orthogonal_` for a weight of shape `dims`: QR of a
    /// normal [dims[0], rest] matrix, signs fixed by diag(R), scaled by `gain`.
    pub(super) fn orthogonal(&mut self, dims: &[i64], gain: f64) -> Result<Tensor> {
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
    pub(super) fn uniform_in(&mut self, n: usize, k: f64) -> Vec<f32> {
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

pub(super) fn linear(p: nn::Path, i: i64, o: i64, gain: f64, seeder: &mut Seeder) -> Result<nn::Linear> {
    let cfg = nn::LinearConfig { ws_init: nn::Init::Const(0.), bs_init: Some(nn::Init::Const(0.)), bias: true };
    let mut l = nn::linear(p, i, o, cfg);
    seeder.init(&mut l.ws, gain)?;
    Ok(l)
}

pub(super) fn conv(p: nn::Path, i: i64, o: i64, k: i64, stride: i64, seeder: &mut Seeder) -> Result<nn::Conv2D> {
    let cfg =
        nn::ConvConfig { stride, ws_init: nn::Init::Const(0.), bs_init: nn::Init::Const(0.), ..Default::default() };
    let mut c = nn::conv2d(p, i, o, k, cfg);
    seeder.init(&mut c.ws, std::f64::consts::SQRT_2)?;
    Ok(c)
}

/// PyTorch's batch-norm initialisation (tch's default draws the weight
/// uniformly from 0..1).
pub(super) fn batch_norm() -> nn::BatchNormConfig {
    nn::BatchNormConfig {
        eps: BN_EPS,
        ws_init: nn::Init::Const(1.),
        bs_init: nn::Init::Const(0.),
        ..Default::default()
    }
}

/// Batch norm's epsilon (PyTorch's and SB3's default), which
/// [`super::Policy::inference`] folds into the weights.
pub(super) const BN_EPS: f64 = 1e-5;
