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
                let h =
                    Hyper { w1: 1.0 - self.beta1, beta2: self.beta2, eps: self.eps, bc2_sqrt, neg_step: -step_size };
                if !fused_cpu_step(p, &g, m, v, &h) {
                    // exp_avg.lerp_(grad, 1 - beta1), as torch does.
                    let _ = m.lerp_(&g, h.w1);
                    let _ = v.g_mul_scalar_(self.beta2).addcmul_(&g, &g.g_mul_scalar(1.0 - self.beta2));
                    let denom = (v.sqrt() / bc2_sqrt) + self.eps;
                    let mut p = p.shallow_clone();
                    let _ = p.addcdiv_(&m.g_mul_scalar(-step_size), &denom);
                }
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

    /// Writes [`Adam::state`] as a `.safetensors` file (on the CPU, through a
    /// temporary file and a rename).
    pub fn save(&self, path: &std::path::Path) -> Result<()> {
        let cpu: Vec<(String, Tensor)> =
            self.state().into_iter().map(|(k, t)| (k, t.to_device(tch::Device::Cpu))).collect();
        let refs: Vec<(&str, &Tensor)> = cpu.iter().map(|(k, t)| (k.as_str(), t)).collect();
        let e = |x: &dyn std::fmt::Display| Error::Checkpoint(format!("{}: {x}", path.display()));
        let tmp = segdoom_policy::weights::temporary_path(path);
        Tensor::write_safetensors(&refs, &tmp).map_err(|x| e(&x))?;
        std::fs::rename(&tmp, path).map_err(|x| e(&x))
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

/// The per-step constants of one Adam update.
struct Hyper {
    w1: f64,
    beta2: f64,
    eps: f64,
    bc2_sqrt: f64,
    neg_step: f64,
}

/// Elements below which splitting an update over threads costs more than it saves.
const PARALLEL_MIN: usize = 1 << 16;

/// Adam on float32 CPU tensors in one pass over memory: torch's
/// single-tensor Adam makes seven passes and five temporaries per
/// parameter, which made it ~14 % of a PPO step on the thesis network (its
/// 25,088 x 128 feature layer alone holds 3.2M weights). Same arithmetic,
/// element by element, in the order torch's ops apply it. Returns `false`
/// (touching nothing) unless all four tensors are contiguous float32 CPU
/// tensors of one size, for the tensor-op path to handle.
fn fused_cpu_step(p: &Tensor, g: &Tensor, m: &Tensor, v: &Tensor, h: &Hyper) -> bool {
    let n = p.numel();
    let ok =
        |t: &Tensor| t.device() == tch::Device::Cpu && t.kind() == Kind::Float && t.is_contiguous() && t.numel() == n;
    if !(ok(p) && ok(g) && ok(m) && ok(v)) || n == 0 {
        return false;
    }
    let ptrs = [p.data_ptr(), g.data_ptr(), m.data_ptr(), v.data_ptr()];
    if (0..4).any(|i| (i + 1..4).any(|j| ptrs[i] == ptrs[j])) {
        return false;
    }
    // SAFETY: the four tensors are contiguous float32 CPU tensors of `n`
    // elements (checked above) with distinct storages (a gradient and
    // moments created by `zeros_like` never share the parameter's), and no
    // other code touches them while `no_grad` holds this step.
    let (p, g, m, v) = unsafe {
        (
            std::slice::from_raw_parts_mut(ptrs[0].cast::<f32>(), n),
            std::slice::from_raw_parts(ptrs[1].cast::<f32>().cast_const(), n),
            std::slice::from_raw_parts_mut(ptrs[2].cast::<f32>(), n),
            std::slice::from_raw_parts_mut(ptrs[3].cast::<f32>(), n),
        )
    };
    let threads = (tch::get_num_threads().max(1) as usize).min(n.div_ceil(PARALLEL_MIN)).max(1);
    if threads == 1 {
        adam_slices(p, g, m, v, h);
        return true;
    }
    let chunk = n.div_ceil(threads);
    std::thread::scope(|s| {
        for (((p, g), m), v) in
            p.chunks_mut(chunk).zip(g.chunks(chunk)).zip(m.chunks_mut(chunk)).zip(v.chunks_mut(chunk))
        {
            s.spawn(move || adam_slices(p, g, m, v, h));
        }
    });
    true
}

fn adam_slices(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], h: &Hyper) {
    let (w1, b2, c2) = (h.w1 as f32, h.beta2 as f32, (1.0 - h.beta2) as f32);
    let (bc2_sqrt, eps, neg_step) = (h.bc2_sqrt as f32, h.eps as f32, h.neg_step as f32);
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        // lerp_(g, w1) with w1 < 0.5: m + w1 * (g - m).
        *m += w1 * (g - *m);
        // mul_(beta2).addcmul_(g, g * (1 - beta2)).
        *v = *v * b2 + g * (g * c2);
        // addcdiv_(m * -step, sqrt(v) / sqrt(bc2) + eps).
        *p += (*m * neg_step) / (v.sqrt() / bc2_sqrt + eps);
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
    fn fused_step_matches_the_tensor_ops() {
        // Float32 (fused) against float64 (tensor ops) on the same values,
        // over three steps, on a tensor big enough to be split over threads.
        let n = 3 * PARALLEL_MIN as i64 + 17;
        let init = Tensor::randn([n], (Kind::Float, tch::Device::Cpu));
        let x32 = init.copy().set_requires_grad(true);
        let x64 = init.to_kind(Kind::Double).set_requires_grad(true);
        let (p32, p64) = (vec![("x".to_string(), x32.shallow_clone())], vec![("x".to_string(), x64.shallow_clone())]);
        let (mut a32, mut a64) = (Adam::new(1e-2), Adam::new(1e-2));
        for _ in 0..3 {
            for (x, p, a) in [(&x32, &p32, &mut a32), (&x64, &p64, &mut a64)] {
                let mut g = x.grad();
                if g.defined() {
                    let _ = g.zero_();
                }
                (x * x * x).sum(x.kind()).backward();
                a.step(p);
            }
        }
        let diff = f64::try_from((x32.to_kind(Kind::Double) - &x64).abs().max()).unwrap();
        let moved = f64::try_from((&x64 - init.to_kind(Kind::Double)).abs().max()).unwrap();
        assert!(moved > 1e-2, "the parameters moved {moved}");
        assert!(diff < 1e-5, "fused float32 Adam is {diff} away from float64 tensor ops");
        let m32 = &a32.state()[1].1;
        let m64 = &a64.state()[1].1;
        assert!(m32.to_kind(Kind::Double).allclose(m64, 1e-4, 1e-5, false), "first moments agree");
    }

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
