//! Adam (Kingma & Ba 2015) on tensors, step for step as `torch.optim.Adam`
//! (the single-tensor path, no weight decay, no AMSGrad) with SB3's eps of
//! 1e-5. Written here so its moments can be saved and a resumed run
//! continues exactly.

use std::collections::BTreeMap;

use tch::{Kind, Tensor};

use crate::{Error, Result};

/// Adam's state for a set of named parameters.
#[derive(Debug)]
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: i64,
    exp_avg: BTreeMap<String, Tensor>,
    exp_avg_sq: BTreeMap<String, Tensor>,
}

impl Adam {
    /// Adam with PyTorch's betas (0.9, 0.999) and SB3's eps 1e-5.
    pub fn new(lr: f64) -> Self {
        Self { lr, beta1: 0.9, beta2: 0.999, eps: 1e-5, step: 0, exp_avg: BTreeMap::new(), exp_avg_sq: BTreeMap::new() }
    }

    /// Adam with PyTorch's betas and the given eps (PyTorch's default: 1e-8).
    pub fn with_eps(lr: f64, eps: f64) -> Self {
        Self { eps, ..Self::new(lr) }
    }

    /// Steps taken.
    pub fn steps(&self) -> i64 {
        self.step
    }

    /// One update of every parameter that has a gradient.
    pub fn step(&mut self, params: &[(String, Tensor)]) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        let step_size = self.lr / bc1;
        let bc2_sqrt = bc2.sqrt();
        tch::no_grad(|| {
            for (name, p) in params {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let m = self.exp_avg.entry(name.clone()).or_insert_with(|| p.zeros_like());
                let v = self.exp_avg_sq.entry(name.clone()).or_insert_with(|| p.zeros_like());
                // exp_avg.lerp_(grad, 1 - beta1), as torch does.
                let _ = m.lerp_(&g, 1.0 - self.beta1);
                let _ = v.g_mul_scalar_(self.beta2).addcmul_(&g, &g.g_mul_scalar(1.0 - self.beta2));
                let denom = (v.sqrt() / bc2_sqrt) + self.eps;
                let mut p = p.shallow_clone();
                let _ = p.addcdiv_(&m.g_mul_scalar(-step_size), &denom);
            }
        });
    }

    /// The moments and step count as named tensors (for a checkpoint).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![("step".to_string(), Tensor::from_slice(&[self.step]))];
        for (k, v) in &self.exp_avg {
            out.push((format!("exp_avg.{k}"), v.shallow_clone()));
        }
        for (k, v) in &self.exp_avg_sq {
            out.push((format!("exp_avg_sq.{k}"), v.shallow_clone()));
        }
        out
    }

    /// Restores [`Adam::state`] onto `device`.
    pub fn load_state(&mut self, named: Vec<(String, Tensor)>, device: tch::Device) -> Result<()> {
        let (mut m, mut v, mut step) = (BTreeMap::new(), BTreeMap::new(), None);
        for (k, t) in named {
            if k == "step" {
                step = Some(i64::try_from(&t.to_kind(Kind::Int64)).map_err(|e| Error::Checkpoint(e.to_string()))?);
            } else if let Some(name) = k.strip_prefix("exp_avg_sq.") {
                v.insert(name.to_string(), t.to_device(device));
            } else if let Some(name) = k.strip_prefix("exp_avg.") {
                m.insert(name.to_string(), t.to_device(device));
            } else {
                return Err(Error::Checkpoint(format!("unexpected optimizer tensor {k}")));
            }
        }
        self.step = step.ok_or_else(|| Error::Checkpoint("optimizer state without a step count".into()))?;
        self.exp_avg = m;
        self.exp_avg_sq = v;
        Ok(())
    }
}

/// Scales the gradients so their global L2 norm is at most `max_norm`, as
/// `torch.nn.utils.clip_grad_norm_`; returns the norm before clipping.
pub fn clip_grad_norm(params: &[(String, Tensor)], max_norm: f64) -> f64 {
    tch::no_grad(|| {
        let grads: Vec<Tensor> = params.iter().map(|(_, p)| p.grad()).filter(Tensor::defined).collect();
        if grads.is_empty() {
            return 0.0;
        }
        let norms: Vec<Tensor> = grads.iter().map(|g| g.norm()).collect();
        let total = Tensor::stack(&norms, 0).norm();
        let coef = (max_norm / (f64::try_from(&total).unwrap_or(f64::NAN) + 1e-6)).min(1.0);
        for g in &grads {
            let mut g = g.shallow_clone();
            let _ = g.g_mul_scalar_(coef);
        }
        f64::try_from(&total).unwrap_or(f64::NAN)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_steps_by_hand() {
        // f(x) = x^2 at x = 1: grad 2, then grad 2*(x1).
        let x = Tensor::from_slice(&[1.0f64]).set_requires_grad(true);
        let params = vec![("x".to_string(), x.shallow_clone())];
        let mut adam = Adam::new(0.1);
        (&x * &x).sum(Kind::Double).backward();
        adam.step(&params);
        // m = 0.2, v = 0.004; mhat = 2, vhat = 4 -> x -= 0.1 * 2 / (2 + 1e-5).
        let x1 = 1.0 - 0.1 * 2.0 / (2.0 + 1e-5);
        assert!((f64::try_from(&x).unwrap() - x1).abs() < 1e-12);
        let _ = x.grad().zero_();
        (&x * &x).sum(Kind::Double).backward();
        adam.step(&params);
        let g = 2.0 * x1;
        let (m, v) = (0.9 * 0.2 + 0.1 * g, 0.999 * 0.004 + 0.001 * g * g);
        let (mh, vh) = (m / (1.0 - 0.81), v / (1.0 - 0.999f64.powi(2)));
        let x2 = x1 - 0.1 * mh / (vh.sqrt() + 1e-5);
        assert!((f64::try_from(&x).unwrap() - x2).abs() < 1e-12);
        // State round trip.
        let mut restored = Adam::new(0.1);
        restored.load_state(adam.state(), tch::Device::Cpu).unwrap();
        assert_eq!(restored.steps(), 2);
    }

    #[test]
    fn clipping_matches_torch() {
        let a = Tensor::from_slice(&[3.0f32]).set_requires_grad(true);
        let b = Tensor::from_slice(&[4.0f32]).set_requires_grad(true);
        (&a * 3.0 + &b * 4.0).sum(Kind::Float).backward(); // grads 3, 4: norm 5
        let params = vec![("a".into(), a.shallow_clone()), ("b".into(), b.shallow_clone())];
        let norm = clip_grad_norm(&params, 0.5);
        assert!((norm - 5.0).abs() < 1e-5);
        let ga = f64::try_from(&a.grad()).unwrap();
        assert!((ga - 3.0 * 0.5 / (5.0 + 1e-6)).abs() < 1e-6, "{ga}");
    }
}
