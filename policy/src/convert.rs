//! Byte planes to network input: `out[i] = src[i] as f32 * scale`, as
//! float32 or as bfloat16 bits.
//!
//! The minibatch decode ([`crate::obs`]) spends about half its time here: a
//! 32-observation RGB+SS batch is 4.7 M elements, 9.4 MB of bfloat16, more than a
//! core's L2 holds. A 256-entry table per channel (what this replaced)
//! costs a load per element and does not vectorise; the product below is
//! the same float32 arithmetic, so every result is bit-identical to it,
//! and with AVX2 it runs 8 lanes at a time.
//!
//! Large outputs are written with non-temporal stores: the batch is far
//! larger than L2, so an ordinary store first reads each line it writes
//! (read for ownership), and streaming stores skip that read.
//!
//! Measured on the 2-core dev machine (Xeon with AVX-512; 32 real Map 1
//! RGB+SS observations, bfloat16):
//! - one thread, per batch, LZ4 excluded: 1.15 ms through tables, 0.95 ms
//!   vectorised, 0.75 ms vectorised with streaming stores;
//! - `segdoom bench learner`'s bf16 RGB+SS decoding share, alternating
//!   builds: 5.7-6.3 % with tables, 4.6-4.7 % streaming; with lz4_flex's
//!   faster checked decoder too (Cargo.toml) 4.1-4.3 % streaming and
//!   5.0-5.4 % vectorised without streaming. Float32: 3.4-4.0 % with
//!   tables, 2.1-2.5 % streaming;
//! - the PPO step that reads the batch next was not slower for it (33.7
//!   against 34.6 ms, means of 144 steps in alternating blocks).

use crate::bf16_bits;

/// Elements from which streaming stores pay: below it the output may well
/// be read again from cache (and the fence after the stores costs more than
/// a small plane's read for ownership).
pub(crate) const STREAM_MIN: usize = 1 << 14;

/// `out[i] = src[i] as f32 * scale` over the shorter of the two.
pub fn bytes_to_f32(src: &[u8], out: &mut [f32], scale: f32) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { x86::to_f32(src, out, scale) };
    }
    portable_f32(src, out, scale);
}

/// `out[i] = bf16_bits(src[i] as f32 * scale)` over the shorter of the two.
pub fn bytes_to_bf16(src: &[u8], out: &mut [u16], scale: f32) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { x86::to_bf16(src, out, scale) };
    }
    portable_bf16(src, out, scale);
}

// Inlined into each caller, so the compiler vectorises them for the
// caller's target features.
#[inline(always)]
fn portable_f32(src: &[u8], out: &mut [f32], scale: f32) {
    for (o, &b) in out.iter_mut().zip(src) {
        *o = f32::from(b) * scale;
    }
}

#[inline(always)]
fn portable_bf16(src: &[u8], out: &mut [u16], scale: f32) {
    for (o, &b) in out.iter_mut().zip(src) {
        *o = bf16_bits(f32::from(b) * scale);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::{
        __m128i, __m256, __m256i, _mm_loadl_epi64, _mm_sfence, _mm256_add_epi32, _mm256_and_si256, _mm256_castps_si256,
        _mm256_cvtepi32_ps, _mm256_cvtepu8_epi32, _mm256_mul_ps, _mm256_packus_epi32, _mm256_permute4x64_epi64,
        _mm256_set1_epi32, _mm256_set1_ps, _mm256_srli_epi32, _mm256_stream_ps, _mm256_stream_si256,
    };

    use super::{STREAM_MIN, portable_bf16, portable_f32};

    /// Bytes to align the output to, for streaming stores: a cache line, so
    /// every line the loop writes is written whole.
    const ALIGN: usize = 64;

    /// Elements before `ptr` reaches [`ALIGN`] (all of `len` when it never
    /// does: an element size that does not divide it).
    fn head<T>(ptr: *const T, len: usize) -> usize {
        ptr.align_offset(ALIGN).min(len)
    }

    /// 8 bytes at `src` as float32 times `scale`.
    ///
    /// # Safety
    /// AVX2, and 8 readable bytes at `src`.
    #[target_feature(enable = "avx2")]
    unsafe fn scaled(src: *const u8, scale: __m256) -> __m256 {
        // SAFETY: the caller guarantees 8 readable bytes (an unaligned load).
        let bytes = unsafe { _mm_loadl_epi64(src.cast::<__m128i>()) };
        _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(bytes)), scale)
    }

    /// Rounds 8 float32 lanes (none NaN: a finite scale times a byte is
    /// never NaN) to bfloat16 bits, nearest even,
    /// as `crate::bf16_bits` does, in the low 16 bits of each lane.
    #[target_feature(enable = "avx2")]
    fn round_bf16(x: __m256) -> __m256i {
        let bits = _mm256_castps_si256(x);
        let odd = _mm256_and_si256(_mm256_srli_epi32(bits, 16), _mm256_set1_epi32(1));
        _mm256_srli_epi32(_mm256_add_epi32(bits, _mm256_add_epi32(_mm256_set1_epi32(0x7fff), odd)), 16)
    }

    /// [`super::bytes_to_f32`] with AVX2.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn to_f32(src: &[u8], out: &mut [f32], scale: f32) {
        let n = src.len().min(out.len());
        if n < STREAM_MIN {
            return portable_f32(src, out, scale);
        }
        let start = head(out.as_ptr(), n);
        portable_f32(&src[..start], &mut out[..start], scale);
        let lanes = (n - start) / 8;
        let s = _mm256_set1_ps(scale);
        for k in 0..lanes {
            let i = start + 8 * k;
            // SAFETY: i + 8 <= n bounds both slices; out + i is 32-byte
            // aligned (start aligned it to 64; 8 floats are 32 bytes).
            unsafe { _mm256_stream_ps(out.as_mut_ptr().add(i), scaled(src.as_ptr().add(i), s)) };
        }
        // Streaming stores are weakly ordered: make them visible before
        // whoever reads the output next.
        _mm_sfence();
        let done = start + 8 * lanes;
        portable_f32(&src[done..n], &mut out[done..n], scale);
    }

    /// [`super::bytes_to_bf16`] with AVX2.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn to_bf16(src: &[u8], out: &mut [u16], scale: f32) {
        let n = src.len().min(out.len());
        // A scale that is not finite can make NaN products, which
        // `round_bf16` does not turn into `bf16_bits`' quiet NaN.
        if n < STREAM_MIN || !scale.is_finite() {
            return portable_bf16(src, out, scale);
        }
        let start = head(out.as_ptr(), n);
        portable_bf16(&src[..start], &mut out[..start], scale);
        let blocks = (n - start) / 16;
        let s = _mm256_set1_ps(scale);
        for k in 0..blocks {
            let i = start + 16 * k;
            // SAFETY: i + 16 <= n bounds both slices; out + i is 32-byte
            // aligned (start aligned it to 64; 16 bfloat16 are 32 bytes).
            unsafe {
                let lo = round_bf16(scaled(src.as_ptr().add(i), s));
                let hi = round_bf16(scaled(src.as_ptr().add(i + 8), s));
                // packus interleaves 128-bit halves (lo0 hi0 lo1 hi1); the
                // permute puts them back in order (lo0 lo1 hi0 hi1).
                let packed = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packus_epi32(lo, hi));
                _mm256_stream_si256(out.as_mut_ptr().add(i).cast::<__m256i>(), packed);
            }
        }
        _mm_sfence();
        let done = start + 16 * blocks;
        portable_bf16(&src[done..n], &mut out[done..n], scale);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GUARD: usize = 40;

    type Kernels = (&'static str, fn(&[u8], &mut [f32], f32), fn(&[u8], &mut [u16], f32));

    /// The portable kernels (what a CPU without AVX2 runs), the AVX2 ones
    /// where the CPU has it, and the dispatching functions.
    fn kernels() -> Vec<Kernels> {
        let mut k: Vec<Kernels> = vec![("portable", |s, o, x| portable_f32(s, o, x), |s, o, x| portable_bf16(s, o, x))];
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            k.push((
                "avx2",
                // SAFETY: the CPU has AVX2 (checked just above).
                |s, o, x| unsafe { x86::to_f32(s, o, x) },
                // SAFETY: as above.
                |s, o, x| unsafe { x86::to_bf16(s, o, x) },
            ));
        }
        k.push(("dispatch", bytes_to_f32, bytes_to_bf16));
        k
    }

    /// Every byte, at every alignment of the output to a cache line and
    /// lengths on both sides of the streaming threshold, against the scalar
    /// formula.
    #[test]
    fn every_byte_matches_the_scalar_product() {
        // 259/256 puts products exactly halfway between two bfloat16 values
        // (1 * 259/256 lies 1.5 bfloat16 steps above 1), where rounding to
        // even, not up or down, decides.
        let scales = [1.0 / 255.0, crate::obs::SS_SCALE as f32, 1.0, 0.3, 259.0 / 256.0];
        for (name, to_f32, to_bf16) in kernels() {
            for len in [0, 1, 15, 17, STREAM_MIN - 1, STREAM_MIN, STREAM_MIN + 37, 3 * STREAM_MIN + 5] {
                let src: Vec<u8> = (0..len).map(|i| (i * 7 + i / 256) as u8).collect();
                for offset in 0..32 {
                    for &s in &scales {
                        // Guards on both sides show nothing outside the output is written.
                        let mut f = vec![f32::NAN; len + offset + GUARD];
                        to_f32(&src, &mut f[offset..offset + len], s);
                        let mut h = vec![0xffff_u16; len + offset + GUARD];
                        to_bf16(&src, &mut h[offset..offset + len], s);
                        for (i, &b) in src.iter().enumerate() {
                            let want = f32::from(b) * s;
                            let got = (f[offset + i].to_bits(), h[offset + i]);
                            assert_eq!(
                                got,
                                (want.to_bits(), bf16_bits(want)),
                                "{name} len {len} offset {offset} at {i}"
                            );
                        }
                        let outside = |i: usize| i < offset || i >= offset + len;
                        assert!((0..f.len()).filter(|&i| outside(i)).all(|i| f[i].is_nan() && h[i] == 0xffff));
                    }
                }
            }
        }
    }

    /// Scales that are not finite give `bf16_bits`' results too: NaN
    /// products become its quiet NaN (AVX2 arithmetic alone would give
    /// x86's negative default NaN, or zero for some NaN scales).
    #[test]
    fn scales_that_are_not_finite_match_too() {
        let src: Vec<u8> = (0..2 * STREAM_MIN).map(|i| i as u8).collect();
        for (name, _, to_bf16) in kernels() {
            for s in [f32::NAN, f32::from_bits(0x7fff_ffff), f32::from_bits(0xffff_ffff), f32::INFINITY, -f32::INFINITY]
            {
                let mut h = vec![0; src.len()];
                to_bf16(&src, &mut h, s);
                let want: Vec<u16> = src.iter().map(|&b| bf16_bits(f32::from(b) * s)).collect();
                assert_eq!(h, want, "{name} scale {:#x}", s.to_bits());
            }
        }
    }
}
