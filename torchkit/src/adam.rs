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

    /// One update of every parameter that has a gradient (`p.grad()`). A
    /// bf16 policy's copied weights get their gradients on the copies, not
    /// in `.grad`: train it with [`Adam::step_with`] as `ppo::step` does.
    pub fn step(&mut self, params: &[(String, Tensor)]) {
        let grads: Vec<Tensor> = params.iter().map(|(_, p)| p.grad()).collect();
        self.step_with(params, &grads, 1.0, &[]);
    }

    /// One update of each of `params` from its gradient in `grads` (the same
    /// order; undefined ones are skipped), multiplied by `scale` first: the
    /// coefficient of [`grad_norm_scale`], applied here rather than in a
    /// pass of its own (the same product of the gradient and the factor in
    /// float32 as scaling the gradient in place first). A gradient may be bfloat16 (the gradient of a bf16 copy:
    /// `Policy::low_precision_copies`); each parameter named in `copies` gets
    /// its copy rewritten from the updated value.
    pub fn step_with(
        &mut self,
        params: &[(String, Tensor)],
        grads: &[Tensor],
        scale: f64,
        copies: &[(String, Tensor)],
    ) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        let step_size = self.lr / bc1;
        let bc2_sqrt = bc2.sqrt();
        tch::no_grad(|| {
            for ((name, p), g) in params.iter().zip(grads) {
                if !g.defined() {
                    continue;
                }
                let m = self.exp_avg.entry(name.clone()).or_insert_with(|| p.zeros_like());
                let v = self.exp_avg_sq.entry(name.clone()).or_insert_with(|| p.zeros_like());
                let h = Hyper {
                    w1: 1.0 - self.beta1,
                    beta2: self.beta2,
                    eps: self.eps,
                    bc2_sqrt,
                    neg_step: -step_size,
                    scale,
                };
                let copy = copies.iter().find(|(n, _)| n == name).map(|(_, c)| c);
                if !fused_cpu_step(p, g, m, v, copy, &h) {
                    let g = g.to_kind(p.kind());
                    let g = if scale == 1.0 { g } else { g.g_mul_scalar(scale) };
                    // exp_avg.lerp_(grad, 1 - beta1), as torch does.
                    let _ = m.lerp_(&g, h.w1);
                    let _ = v.g_mul_scalar_(self.beta2).addcmul_(&g, &g.g_mul_scalar(1.0 - self.beta2));
                    let denom = (v.sqrt() / bc2_sqrt) + self.eps;
                    let mut p = p.shallow_clone();
                    let _ = p.addcdiv_(&m.g_mul_scalar(-step_size), &denom);
                    if let Some(c) = copy {
                        let mut c = c.shallow_clone();
                        c.copy_(&p);
                    }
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
        let e = |x: &dyn std::fmt::Display| Error::State(format!("{}: {x}", path.display()));
        let tmp = crate::fs::temporary_path(path);
        Tensor::write_safetensors(&refs, &tmp).map_err(|x| e(&x))?;
        std::fs::rename(&tmp, path).map_err(|x| e(&x))
    }

    /// Restores [`Adam::state`] onto `device`.
    pub fn load_state(&mut self, named: Vec<(String, Tensor)>, device: tch::Device) -> Result<()> {
        let (mut m, mut v, mut step) = (BTreeMap::new(), BTreeMap::new(), None);
        for (k, t) in named {
            if k == "step" {
                step = Some(i64::try_from(&t.to_kind(Kind::Int64)).map_err(|e| Error::State(e.to_string()))?);
            } else if let Some(name) = k.strip_prefix("exp_avg_sq.") {
                v.insert(name.to_string(), t.to_device(device));
            } else if let Some(name) = k.strip_prefix("exp_avg.") {
                m.insert(name.to_string(), t.to_device(device));
            } else {
                return Err(Error::State(format!("unexpected optimizer tensor {k}")));
            }
        }
        self.step = step.ok_or_else(|| Error::State("optimizer state without a step count".into()))?;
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
    /// The gradient's factor (1 leaves it exact).
    scale: f64,
}

/// Elements below which splitting an update over threads costs more than it saves.
const PARALLEL_MIN: usize = 1 << 16;

/// A gradient element the fused step reads: float32, or bfloat16's bits.
trait GradElem: Copy + Send + Sync {
    fn value(self) -> f32;
}

impl GradElem for f32 {
    fn value(self) -> f32 {
        self
    }
}

impl GradElem for u16 {
    fn value(self) -> f32 {
        f32::from_bits(u32::from(self) << 16)
    }
}

/// Adam on float32 CPU tensors in one pass over memory: torch's
/// single-tensor Adam makes seven passes and five temporaries per
/// parameter, which made it ~14 % of a PPO step on the thesis network (its
/// 25,088 x 128 feature layer alone holds 3.2M weights). Same arithmetic,
/// element by element, in the order torch's ops apply it. The gradient may
/// be bfloat16, and the pass also writes the parameter's bfloat16 `copy`
/// when it has one. Returns `false` (touching nothing) unless every tensor
/// is a contiguous CPU tensor of one size (float32, the gradient and copy
/// as said), for the tensor-op path to handle.
fn fused_cpu_step(p: &Tensor, g: &Tensor, m: &Tensor, v: &Tensor, copy: Option<&Tensor>, h: &Hyper) -> bool {
    let n = p.numel();
    let ok = |t: &Tensor, kinds: &[Kind]| {
        t.device() == tch::Device::Cpu && kinds.contains(&t.kind()) && t.is_contiguous() && t.numel() == n
    };
    let f32s = [Kind::Float];
    if !(ok(p, &f32s) && ok(g, &[Kind::Float, Kind::BFloat16]) && ok(m, &f32s) && ok(v, &f32s)) || n == 0 {
        return false;
    }
    if copy.is_some_and(|c| !ok(c, &[Kind::BFloat16])) {
        return false;
    }
    let mut ptrs = vec![p.data_ptr(), g.data_ptr(), m.data_ptr(), v.data_ptr()];
    ptrs.extend(copy.map(Tensor::data_ptr));
    if (0..ptrs.len()).any(|i| (i + 1..ptrs.len()).any(|j| ptrs[i] == ptrs[j])) {
        return false;
    }
    // SAFETY: every tensor is a contiguous CPU tensor of `n` elements of the
    // kind its slice reads (checked above) with distinct storages (a
    // gradient, moments created by `zeros_like` and a bf16 copy never share
    // the parameter's), and no other code touches them while `no_grad`
    // holds this step.
    let (p, m, v, low) = unsafe {
        (
            std::slice::from_raw_parts_mut(ptrs[0].cast::<f32>(), n),
            std::slice::from_raw_parts_mut(ptrs[2].cast::<f32>(), n),
            std::slice::from_raw_parts_mut(ptrs[3].cast::<f32>(), n),
            match ptrs.get(4) {
                Some(c) => std::slice::from_raw_parts_mut(c.cast::<u16>(), n),
                None => &mut [][..],
            },
        )
    };
    if g.kind() == Kind::BFloat16 {
        // SAFETY: as above; bfloat16 elements are 2 bytes.
        let g = unsafe { std::slice::from_raw_parts(ptrs[1].cast::<u16>().cast_const(), n) };
        adam_threads(p, g, m, v, low, h);
    } else {
        // SAFETY: as above.
        let g = unsafe { std::slice::from_raw_parts(ptrs[1].cast::<f32>().cast_const(), n) };
        adam_threads(p, g, m, v, low, h);
    }
    true
}

/// [`adam_slices`] split over libtorch's thread count.
fn adam_threads<G: GradElem>(p: &mut [f32], g: &[G], m: &mut [f32], v: &mut [f32], low: &mut [u16], h: &Hyper) {
    let n = p.len();
    let threads = (tch::get_num_threads().max(1) as usize).min(n.div_ceil(PARALLEL_MIN)).max(1);
    if threads == 1 {
        adam_slices(p, g, m, v, low, h);
        return;
    }
    let chunk = n.div_ceil(threads);
    let lows: Vec<&mut [u16]> =
        if low.is_empty() { (0..threads).map(|_| &mut [][..]).collect() } else { low.chunks_mut(chunk).collect() };
    std::thread::scope(|s| {
        for ((((p, g), m), v), low) in
            p.chunks_mut(chunk).zip(g.chunks(chunk)).zip(m.chunks_mut(chunk)).zip(v.chunks_mut(chunk)).zip(lows)
        {
            s.spawn(move || adam_slices(p, g, m, v, low, h));
        }
    });
}

/// The update of slices of one parameter; `low` (empty, or the parameter's
/// length) receives the updated values in bfloat16.
fn adam_slices<G: GradElem>(p: &mut [f32], g: &[G], m: &mut [f32], v: &mut [f32], low: &mut [u16], h: &Hyper) {
    let (w1, b2, c2) = (h.w1 as f32, h.beta2 as f32, (1.0 - h.beta2) as f32);
    let (bc2_sqrt, eps, neg_step, scale) = (h.bc2_sqrt as f32, h.eps as f32, h.neg_step as f32, h.scale as f32);
    let one = |p: &mut f32, g: G, m: &mut f32, v: &mut f32| {
        let g = g.value() * scale;
        // lerp_(g, w1) with w1 < 0.5: m + w1 * (g - m).
        *m += w1 * (g - *m);
        // mul_(beta2).addcmul_(g, g * (1 - beta2)).
        *v = *v * b2 + g * (g * c2);
        // addcdiv_(m * -step, sqrt(v) / sqrt(bc2) + eps).
        *p += (*m * neg_step) / (v.sqrt() / bc2_sqrt + eps);
    };
    let params = p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut());
    if low.is_empty() {
        params.for_each(|(((p, &g), m), v)| one(p, g, m, v));
    } else {
        params.zip(low.iter_mut()).for_each(|((((p, &g), m), v), low)| {
            one(p, g, m, v);
            *low = crate::bf16_bits(*p);
        });
    }
}

/// The global L2 norm of `grads` (undefined ones skipped) and the factor
/// that brings it down to `max_norm`, as `torch.nn.utils.clip_grad_norm_`
/// computes them (1 when it is within): `(norm, scale)`. The scaling itself
/// is [`Adam::step_with`]'s.
pub fn grad_norm_scale(grads: &[Tensor], max_norm: f64) -> (f64, f64) {
    tch::no_grad(|| {
        // A bfloat16 gradient's norm accumulates and comes back in float32.
        let norm =
            |g: &Tensor| if g.kind() == Kind::Float { g.norm() } else { g.norm_scalaropt_dtype(2.0, Kind::Float) };
        let norms: Vec<Tensor> = grads.iter().filter(|g| g.defined()).map(norm).collect();
        if norms.is_empty() {
            return (0.0, 1.0);
        }
        let total = f64::try_from(Tensor::stack(&norms, 0).norm()).unwrap_or(f64::NAN);
        (total, (max_norm / (total + 1e-6)).min(1.0))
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
                // A clip factor, applied inside the step on both paths.
                a.step_with(p, &[x.grad()], 0.37, &[]);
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
    fn bf16_gradients_and_copies() {
        // A bfloat16 gradient steps exactly as its float32 value does, and
        // the copy is the updated parameter rounded as torch rounds: on the
        // fused path (float32, split over threads) and the tensor-op path
        // (float64).
        for kind in [Kind::Float, Kind::Double] {
            let n = 3 * PARALLEL_MIN as i64 + 5;
            let init = Tensor::randn([n], (kind, tch::Device::Cpu));
            let g = Tensor::randn([n], (Kind::Float, tch::Device::Cpu)).to_kind(Kind::BFloat16);
            let (a, b) = (init.copy(), init.copy());
            let copy = init.to_kind(Kind::BFloat16);
            let copies = [("w".to_string(), copy.shallow_clone())];
            let (mut adam_a, mut adam_b) = (Adam::new(1e-2), Adam::new(1e-2));
            for _ in 0..2 {
                adam_a.step_with(&[("w".into(), a.shallow_clone())], &[g.shallow_clone()], 0.8, &copies);
                adam_b.step_with(&[("w".into(), b.shallow_clone())], &[g.to_kind(kind)], 0.8, &[]);
            }
            assert!(a.equal(&b), "{kind:?}: a bf16 gradient must step as its value");
            assert!(!a.equal(&init), "{kind:?}: the step moved it");
            assert!(copy.equal(&a.to_kind(Kind::BFloat16)), "{kind:?}: the copy is not the parameter rounded");
        }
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
        // Gradients 3 and 4: norm 5, scaled to 0.5.
        let grads = [Tensor::from_slice(&[3.0f32]), Tensor::from_slice(&[4.0f32])];
        let (norm, scale) = grad_norm_scale(&grads, 0.5);
        assert!((norm - 5.0).abs() < 1e-5);
        assert!((scale - 0.5 / (5.0 + 1e-6)).abs() < 1e-9, "{scale}");
        assert_eq!(grad_norm_scale(&grads, 10.0).1, 1.0, "within the limit nothing is scaled");
        // Adam with the factor equals Adam on the scaled gradient (torch
        // scales in place, then steps).
        let (x, y) = (Tensor::from_slice(&[1.0f32, -2.0]), Tensor::from_slice(&[1.0f32, -2.0]));
        let g = Tensor::from_slice(&[3.0f32, 4.0]);
        let (mut a, mut b) = (Adam::new(0.1), Adam::new(0.1));
        a.step_with(&[("x".into(), x.shallow_clone())], &[g.shallow_clone()], scale, &[]);
        b.step_with(&[("x".into(), y.shallow_clone())], &[g.g_mul_scalar(scale)], 1.0, &[]);
        assert!(x.equal(&y), "{x:?} against {y:?}");
        assert!(!x.equal(&Tensor::from_slice(&[1.0f32, -2.0])), "the step moved them");
    }
}
