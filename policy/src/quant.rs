//! The feature layer with its weights stored in 8 bits, for acting on the
//! CPU.
//!
//! Why: at acting's batch of 1-2 samples the thesis network's feature layer
//! (25,088 x 128, 12.5 MiB of float32 weights) does 2 multiply-adds per
//! weight it reads, so it runs at memory speed: 0.35 ms warm and ~0.9 ms
//! after the engines' frames have gone through the caches, against ~0.9 ms
//! for all three convolutions (`tests::profile_inference`, issue 20).
//! libtorch has no fast kernel for this on AVX2: `_weight_int8pack_mm`
//! falls back to scalar code there, 14x slower than float32.
//!
//! So this is weight-only quantisation, written out: each output row `n` of
//! the weight is stored as int8 with its own scale `s_n = max|w_n| / 127`,
//! and `y = s_n * (x . q_n) + b_n` is computed in float32 (the activations
//! stay float32, only the weights are rounded). That is a quarter of the
//! bytes to read, and each row's error is at most half a step, `s_n / 2`.
//! Whether the actions keep their distribution is checked, not assumed:
//! KL and argmax agreement against float32 ([`crate::agreement`]).

use tch::{Kind, Tensor};

use crate::{Error, Result};

/// A linear layer `y = x W^T + b` with `W` (`[n, k]`) stored as int8 rows.
pub(crate) struct Int8Linear {
    /// `[n, k]`, row-major.
    q: Vec<i8>,
    scale: Vec<f32>,
    bias: Vec<f32>,
    k: usize,
    n: usize,
}

impl Int8Linear {
    /// Quantises float32 `w` (`[n, k]`) and `b` (`[n]`).
    pub(crate) fn new(w: &Tensor, b: &Tensor) -> Result<Self> {
        let &[n, k] = w.size().as_slice() else {
            return Err(Error::Weights(format!("an int8 layer needs a 2-D weight, not {:?}", w.size())));
        };
        let (n, k) = (usize::try_from(n).unwrap_or(0), usize::try_from(k).unwrap_or(0));
        if n == 0 || k == 0 {
            return Err(Error::Weights(format!("an int8 layer needs inputs and outputs, not {n} x {k}")));
        }
        let w: Vec<f32> = Vec::try_from(w.to_kind(Kind::Float).contiguous().view(-1))?;
        let bias: Vec<f32> = Vec::try_from(b.to_kind(Kind::Float).contiguous().view(-1))?;
        if bias.len() != n || w.len() != n * k {
            return Err(Error::Weights(format!("bias of {} for {n} outputs", bias.len())));
        }
        let mut q = Vec::with_capacity(n * k);
        let mut scale = Vec::with_capacity(n);
        for row in w.chunks_exact(k.max(1)) {
            let max = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            // An all-zero row keeps scale 0 and quantises to zeros.
            let s = if max > 0.0 && max.is_finite() { max / 127.0 } else { 0.0 };
            // 127 / max, not 1 / s: a tiny max would overflow 1 / s.
            let inv = if s > 0.0 { 127.0 / max } else { 0.0 };
            // In range by construction: |v| * inv <= 127.
            q.extend(row.iter().map(|v| (v * inv).round().clamp(-127.0, 127.0) as i8));
            scale.push(s);
        }
        Ok(Self { q, scale, bias, k, n })
    }

    /// Bytes of weights read per forward pass (against `4 n k` in float32).
    #[cfg(test)]
    pub(crate) fn weight_bytes(&self) -> usize {
        self.q.len()
    }

    /// `x` (`[m, k]` float32 on the CPU) through the layer: `[m, n]`.
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let size = x.size();
        let m = size.first().copied().unwrap_or(0);
        if size.len() != 2 || size[1] != self.k as i64 {
            return Err(Error::Weights(format!("int8 layer of {} inputs got {size:?}", self.k)));
        }
        let x: Vec<f32> = Vec::try_from(x.to_kind(Kind::Float).contiguous().view(-1))?;
        let mut y = vec![0f32; usize::try_from(m).unwrap_or(0) * self.n];
        self.apply(&x, &mut y);
        Ok(Tensor::from_slice(&y).view([m, self.n as i64]))
    }

    /// `y = x W^T + b` on slices: `x` `[m, k]`, `y` `[m, n]`.
    fn apply(&self, x: &[f32], y: &mut [f32]) {
        let k = self.k;
        // The SIMD loads below rely on these lengths.
        assert!(
            x.len().is_multiple_of(k) && y.len() == x.len() / k * self.n,
            "int8 layer: {} inputs, {} outputs",
            x.len(),
            y.len()
        );
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // Two samples at a time: each int8 row is widened once for both.
            for (xs, ys) in x.chunks(2 * k).zip(y.chunks_mut(2 * self.n)) {
                for (i, row) in self.q.chunks_exact(k).enumerate() {
                    // SAFETY: the CPU has AVX2 and FMA (checked above), and
                    // every slice is `k` long (chunks of `k`, `2k`).
                    let dots = unsafe {
                        if xs.len() == 2 * k { avx2::dot2(row, &xs[..k], &xs[k..]) } else { (avx2::dot1(row, xs), 0.0) }
                    };
                    ys[i] = self.scale[i] * dots.0 + self.bias[i];
                    if xs.len() == 2 * k {
                        ys[self.n + i] = self.scale[i] * dots.1 + self.bias[i];
                    }
                }
            }
            return;
        }
        self.apply_portable(x, y);
    }

    /// [`Self::apply`] without SIMD (CPUs without AVX2 and FMA).
    fn apply_portable(&self, x: &[f32], y: &mut [f32]) {
        let k = self.k;
        for (xs, ys) in x.chunks_exact(k).zip(y.chunks_exact_mut(self.n)) {
            for (i, row) in self.q.chunks_exact(k).enumerate() {
                let dot: f32 = row.iter().zip(xs).map(|(&q, &x)| f32::from(q) * x).sum();
                ys[i] = self.scale[i] * dot + self.bias[i];
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// The dot products of int8 `q` with `a` and with `b` (all of one
    /// length), eight lanes and four chains per sample so that the
    /// multiply-adds do not wait on each other.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; `a` and `b` must be as long as `q`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dot2(q: &[i8], a: &[f32], b: &[f32]) -> (f32, f32) {
        assert!(a.len() == q.len() && b.len() == q.len());
        let n = q.len();
        let (qp, ap, bp) = (q.as_ptr(), a.as_ptr(), b.as_ptr());
        let mut acc_a = [_mm256_setzero_ps(); 4];
        let mut acc_b = [_mm256_setzero_ps(); 4];
        let mut i = 0;
        // SAFETY (all loads): i + 32 <= n, and the loads are unaligned.
        unsafe {
            while i + 32 <= n {
                for v in 0..4 {
                    let off = i + 8 * v;
                    let w8 = _mm_loadl_epi64(qp.add(off).cast());
                    let w = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(w8));
                    acc_a[v] = _mm256_fmadd_ps(w, _mm256_loadu_ps(ap.add(off)), acc_a[v]);
                    acc_b[v] = _mm256_fmadd_ps(w, _mm256_loadu_ps(bp.add(off)), acc_b[v]);
                }
                i += 32;
            }
        }
        let (mut da, mut db) = (sum(acc_a), sum(acc_b));
        for j in i..n {
            let w = f32::from(q[j]);
            da += w * a[j];
            db += w * b[j];
        }
        (da, db)
    }

    /// [`dot2`] for one sample.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; `a` must be as long as `q`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dot1(q: &[i8], a: &[f32]) -> f32 {
        assert!(a.len() == q.len());
        let n = q.len();
        let (qp, ap) = (q.as_ptr(), a.as_ptr());
        let mut acc = [_mm256_setzero_ps(); 4];
        let mut i = 0;
        // SAFETY (all loads): i + 32 <= n, and the loads are unaligned.
        unsafe {
            while i + 32 <= n {
                for (v, acc) in acc.iter_mut().enumerate() {
                    let off = i + 8 * v;
                    let w = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_loadl_epi64(qp.add(off).cast())));
                    *acc = _mm256_fmadd_ps(w, _mm256_loadu_ps(ap.add(off)), *acc);
                }
                i += 32;
            }
        }
        let mut d = sum(acc);
        for j in i..n {
            d += f32::from(q[j]) * a[j];
        }
        d
    }

    /// The sum of the 32 lanes of four accumulators.
    #[target_feature(enable = "avx2,fma")]
    fn sum(acc: [__m256; 4]) -> f32 {
        let s = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
        let s = _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps(s, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps(s, s, 1)))
    }
}

#[cfg(test)]
mod tests {
    use tch::Device;

    use super::*;

    #[test]
    fn int8_rows_are_within_half_a_step_of_float32() {
        tch::manual_seed(3);
        let opts = (Kind::Float, Device::Cpu);
        // k = 1000: a tail after the 32-wide blocks; m = 3: a lone last sample.
        let (mut w, b) = (Tensor::randn([5, 1000], opts), Tensor::randn([5], opts));
        let w = w.index_put_(&[Some(Tensor::from(2i64))], &Tensor::zeros([1000], opts), false);
        let layer = Int8Linear::new(&w, &b).unwrap();
        assert_eq!(layer.weight_bytes(), 5000);
        let x = Tensor::randn([3, 1000], opts);
        let got = layer.forward(&x).unwrap();
        let want = x.linear(&w, Some(&b));
        // Each weight is off by at most s/2, so each output by at most
        // s/2 * sum |x|.
        let scale = Tensor::from_slice(&layer.scale);
        let bound = x.abs().sum_dim_intlist([1i64].as_slice(), true, Kind::Float) * scale.unsqueeze(0) * 0.5;
        let err = (&got - &want).abs();
        assert!(bool::try_from(err.le_tensor(&(bound + 1e-4)).all()).unwrap(), "{err} {want}");
        // ... and is much closer than that on average (errors cancel).
        let rel = f64::try_from((&got - &want).norm() / want.norm()).unwrap();
        let deq = Tensor::from_slice(&layer.q).to_kind(Kind::Float).view([5, 1000]) * scale.unsqueeze(1);
        let via_torch = x.linear(&deq, Some(&b));
        let kernel = f64::try_from((&got - &via_torch).abs().max()).unwrap();
        let wrel = f64::try_from((&deq - &w).norm() / w.norm()).unwrap();
        assert!(kernel < 1e-3, "the kernel computes x . dequantised rows: off by {kernel}");
        // The portable path computes the same.
        let xs: Vec<f32> = Vec::try_from(x.view(-1)).unwrap();
        let mut portable = vec![0f32; 15];
        layer.apply_portable(&xs, &mut portable);
        let got_v: Vec<f32> = Vec::try_from(got.view(-1)).unwrap();
        assert!(portable.iter().zip(&got_v).all(|(a, b)| (a - b).abs() < 1e-3), "{portable:?} {got_v:?}");
        assert!(rel > 0.0 && rel < 4.0 * wrel, "relative error {rel}, of the weights {wrel}");
        // The all-zero row gives its bias.
        assert!(f64::try_from((got.select(1, 2) - b.get(2)).abs().max()).unwrap() == 0.0);
        assert!(layer.forward(&Tensor::zeros([2, 999], opts)).is_err(), "wrong width");
        assert_eq!(layer.forward(&Tensor::zeros([0, 1000], opts)).unwrap().size(), [0, 5], "no samples");
        assert!(Int8Linear::new(&Tensor::zeros([4, 0], opts), &Tensor::zeros([4], opts)).is_err(), "no inputs");
        assert!(Int8Linear::new(&Tensor::zeros([4], opts), &Tensor::zeros([4], opts)).is_err(), "1-D");
    }

    /// Milliseconds of the thesis feature layer, int8 against float32, warm
    /// and after evicting the caches: `cargo test --release -p
    /// segdoom-policy --lib int8_profile -- --ignored --nocapture`.
    #[test]
    #[ignore = "a timing profile, not a check"]
    fn int8_profile() {
        tch::set_num_threads(1);
        let opts = (Kind::Float, Device::Cpu);
        let (w, b) = (Tensor::randn([128, 25_088], opts) * 0.01, Tensor::randn([128], opts));
        let layer = Int8Linear::new(&w, &b).unwrap();
        let mut evict = Tensor::zeros([16 << 20], opts);
        let mut time = |cold: bool, f: &dyn Fn()| {
            let mut v: Vec<f64> = (0..31)
                .map(|_| {
                    if cold {
                        let _ = evict.fill_(1.0);
                    }
                    let t = std::time::Instant::now();
                    f();
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            v.sort_by(f64::total_cmp);
            v[15]
        };
        for m in [1, 2, 4, 32] {
            let x = Tensor::rand([m, 25_088], opts);
            let f = || drop(x.linear(&w, Some(&b)));
            let q = || drop(layer.forward(&x).unwrap());
            let (fw, fc, qw, qc) = (time(false, &f), time(true, &f), time(false, &q), time(true, &q));
            println!("batch {m}: float32 {fw:.3} ms warm, {fc:.3} cold; int8 {qw:.3} warm, {qc:.3} cold");
        }
    }
}
