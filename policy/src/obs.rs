//! Observations from codec frames to the network's input.
//!
//! An observation is the list of frames of one representation, in order:
//! RGB `[rgb]`, SS `[mask]`, RGB+SS `[rgb, mask]`, SS(k) `[mask_oldest, ...,
//! mask_newest]`. They decode into `[C, H, W]` bytes; [`preprocess`] turns a
//! batch into floats the way the thesis fed them: RGB / 255, and class ids as
//! `id * 20 / 255` (the thesis scaled ids by 20 to spread them over 0..255).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, PoisonError};

use segdoom_codec::{COPY_ABOVE, FrameKind, append_spans, decode_frame, decode_frame_planes};
use segdoom_proto::v1::EncodedFrame;
use tch::{Device, Kind, Tensor};

use crate::{Error, NetworkSpec, Representation, Result};

/// Scale of a class id in the input (thesis: id * 20, then / 255).
pub const SS_SCALE: f64 = 20.0 / 255.0;

/// Most classes a mask may declare: with `id * 20` the thesis' uint8 input
/// holds ids 0..=12 only (13 * 20 = 260 would wrap).
pub const MAX_CLASSES: u32 = 13;

/// Which input channels are SS masks (the rest are RGB).
pub fn ss_channels(spec: &NetworkSpec) -> Vec<bool> {
    match spec.representation {
        Representation::Rgb => vec![false; 3],
        Representation::Ss => vec![true],
        Representation::RgbSs => vec![false, false, false, true],
        Representation::SsStack => vec![true; spec.stack as usize],
        Representation::Vector => vec![],
    }
}

/// Checks the frames of one observation fit `spec`: their number, size,
/// kinds in channel order, and class counts.
fn check_frames(spec: &NetworkSpec, frames: &[EncodedFrame]) -> Result<()> {
    let layout = ss_channels(spec);
    let want_frames = match spec.representation {
        Representation::Rgb | Representation::Ss => 1,
        Representation::RgbSs => 2,
        Representation::SsStack => spec.stack as usize,
        Representation::Vector => return Err(Error::Obs("vector policies take no frames".into())),
    };
    if frames.len() != want_frames {
        return Err(Error::Obs(format!("{} frames, {:?} needs {want_frames}", frames.len(), spec.representation)));
    }
    let mut channel = 0;
    for f in frames {
        if (f.height, f.width) != (spec.height, spec.width) {
            return Err(Error::Obs(format!(
                "a {}x{} frame for a {}x{} network",
                f.height, f.width, spec.height, spec.width
            )));
        }
        let is_mask = matches!(FrameKind::of(f).map_err(|e| Error::Obs(e.to_string()))?, FrameKind::Mask(_));
        if channel >= layout.len() || layout[channel] != is_mask {
            return Err(Error::Obs(format!(
                "frame {channel}: {} where the representation wants the other kind",
                if is_mask { "mask" } else { "image" }
            )));
        }
        if is_mask && f.num_classes > MAX_CLASSES {
            return Err(Error::Obs(format!(
                "a mask of {} classes: the network input encodes at most {MAX_CLASSES} (id * 20 / 255)",
                f.num_classes
            )));
        }
        if !is_mask && f.channels != 3 {
            return Err(Error::Obs(format!("RGB frames have 3 channels, got {}", f.channels)));
        }
        channel += if is_mask { 1 } else { 3 };
    }
    Ok(())
}

/// Decodes one observation into `out` (`C * H * W` bytes, channels first).
/// `scratch` is reused between calls for the frames' planes.
pub fn decode_observation(
    spec: &NetworkSpec,
    frames: &[EncodedFrame],
    out: &mut [u8],
    scratch: &mut Vec<u8>,
) -> Result<()> {
    let copy = |_: usize, src: &[u8], out: &mut [u8]| out.copy_from_slice(src);
    decode_observation_with(spec, frames, out, (scratch, &mut Vec::new()), &copy)
}

/// [`decode_observation`] with each channel's plane of bytes written into
/// `out` by `convert(channel, bytes, out)`, so the input scaling costs no
/// pass of its own. Each frame decodes to its planes in `planes`
/// (interleaved RGB codecs through `interleaved`; `lz4-planar`, what actors
/// send, decodes to planes directly, in ~0.6x the time of interleaved LZ4
/// and without a transpose).
fn decode_observation_with<T>(
    spec: &NetworkSpec,
    frames: &[EncodedFrame],
    out: &mut [T],
    (planes, interleaved): (&mut Vec<u8>, &mut Vec<u8>),
    convert: &impl Fn(usize, &[u8], &mut [T]),
) -> Result<()> {
    let plane = (spec.height * spec.width) as usize;
    if out.len() != plane * ss_channels(spec).len() {
        return Err(Error::Obs(format!(
            "output holds {} elements, the observation needs {}",
            out.len(),
            plane * ss_channels(spec).len()
        )));
    }
    check_frames(spec, frames)?;
    let mut channel = 0;
    for f in frames {
        let channels = f.channels as usize;
        planes.resize(plane * channels, 0);
        decode_frame_planes(f, planes, interleaved).map_err(|e| Error::Obs(e.to_string()))?;
        // check_frames matched the frames' channels to `out`.
        let dst = out[channel * plane..(channel + channels) * plane].chunks_exact_mut(plane.max(1));
        for (c, (o, src)) in dst.zip(planes.chunks_exact(plane.max(1))).enumerate() {
            convert(channel + c, src, o);
        }
        channel += channels;
    }
    Ok(())
}

/// Where masks are turned into pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MaskDecode {
    /// On the host, straight into the batch buffer (the CPU default: the
    /// pixels are already where the network reads them).
    Host,
    /// On the batch's device: the host only parses each frame into spans (a
    /// few hundred bytes) and the device expands them with
    /// `repeat_interleave` (the GPU default: ~1 % of the bytes cross the
    /// bus). Codecs without a span form fall back to the host.
    Device,
}

impl MaskDecode {
    /// The default for a device: [`MaskDecode::Device`] on a GPU.
    pub fn for_device(device: Device) -> Self {
        if device.is_cuda() { Self::Device } else { Self::Host }
    }
}

/// Decodes a batch of observations into the network's float input on
/// `device`, as [`decode_batch_as`] does with float32 and the mask decoding
/// [`MaskDecode::for_device`] picks.
pub fn decode_batch<F: AsRef<[EncodedFrame]> + Sync>(
    spec: &NetworkSpec,
    batch: &[F],
    device: Device,
) -> Result<Tensor> {
    decode_batch_as(spec, batch, device, MaskDecode::for_device(device), Kind::Float)
}

/// [`decode_batch`] with the mask decoding chosen by the caller (float32).
pub fn decode_batch_at<F: AsRef<[EncodedFrame]> + Sync>(
    spec: &NetworkSpec,
    batch: &[F],
    device: Device,
    at: MaskDecode,
) -> Result<Tensor> {
    decode_batch_as(spec, batch, device, at, Kind::Float)
}

/// Decodes a batch into the network's input of `kind` (`Float`, or
/// `BFloat16` for a bf16 extractor, which then skips its own cast; the
/// values are float32's, rounded to nearest even as torch rounds).
///
/// On the CPU with [`MaskDecode::Host`] every observation decodes straight
/// into the batch tensor, channels first and scaled, in one pass over the
/// pixels split over as many threads as libtorch uses: going through a uint8 tensor,
/// torch's permute and `cat`, and a float conversion made RGB+SS decoding
/// ~8 % of a PPO update. Elsewhere the bytes (or, for masks on the device,
/// their spans) cross to `device` as uint8 and convert there, which moves
/// a quarter of the bytes to a GPU.
pub fn decode_batch_as<F: AsRef<[EncodedFrame]> + Sync>(
    spec: &NetworkSpec,
    batch: &[F],
    device: Device,
    at: MaskDecode,
    kind: Kind,
) -> Result<Tensor> {
    if !matches!(kind, Kind::Float | Kind::BFloat16) {
        return Err(Error::Obs(format!("observations decode to Float or BFloat16, not {kind:?}")));
    }
    if spec.representation == Representation::Vector {
        return Err(Error::Obs("vector policies take no frames".into()));
    }
    if device == Device::Cpu && at == MaskDecode::Host {
        return decode_on_host(spec, batch, kind);
    }
    let plane = (spec.height * spec.width) as usize;
    let layout = ss_channels(spec);
    let masks_per_obs = layout.iter().filter(|&&m| m).count();
    let has_rgb = masks_per_obs < layout.len();
    let n = batch.len();
    let mut rgb = vec![0u8; if has_rgb { n * plane * 3 } else { 0 }];
    let mut mask_frames = Vec::with_capacity(n * masks_per_obs);
    let mut interleaved = Vec::new();
    for (i, frames) in batch.iter().enumerate() {
        let frames = frames.as_ref();
        check_frames(spec, frames)?;
        for f in frames {
            if f.channels == 1 {
                mask_frames.push(f);
            } else {
                // Channels first, as the network reads them (lz4-planar: no transpose at all).
                let out = &mut rgb[i * plane * 3..][..plane * 3];
                decode_frame_planes(f, out, &mut interleaved).map_err(|e| Error::Obs(e.to_string()))?;
            }
        }
    }
    let (n, h, w) = (n as i64, i64::from(spec.height), i64::from(spec.width));
    let on_device = match at {
        MaskDecode::Device => masks_from_spans(&mask_frames, h, w, device)?,
        MaskDecode::Host => None,
    };
    let masks = match on_device {
        Some(m) => m.view([n, masks_per_obs as i64, h, w]),
        None => {
            let mut masks = vec![0u8; mask_frames.len() * plane];
            for (f, out) in mask_frames.iter().zip(masks.chunks_exact_mut(plane.max(1))) {
                decode_frame(f, out).map_err(|e| Error::Obs(e.to_string()))?;
            }
            Tensor::from_slice(&masks).view([n, masks_per_obs as i64, h, w]).to_device(device)
        }
    };
    let x = if has_rgb {
        let rgb = Tensor::from_slice(&rgb).view([n, 3, h, w]).to_device(device);
        if masks_per_obs > 0 { Tensor::cat(&[rgb, masks], 1) } else { rgb }
    } else {
        masks
    };
    Ok(preprocess(spec, &x).to_kind(kind))
}

/// Elements below which decoding on one thread beats splitting it.
const PARALLEL_MIN: usize = 1 << 17;

/// The CPU path of [`decode_batch_as`]: a fresh `[N, C, H, W]` tensor of
/// `kind` filled observation by observation.
fn decode_on_host<F: AsRef<[EncodedFrame]> + Sync>(spec: &NetworkSpec, batch: &[F], kind: Kind) -> Result<Tensor> {
    let scales = channel_scales(spec);
    let per_obs = (spec.height * spec.width) as usize * scales.len();
    let size = [batch.len() as i64, scales.len() as i64, i64::from(spec.height), i64::from(spec.width)];
    let x = Tensor::empty(size, (kind, Device::Cpu));
    if batch.is_empty() || per_obs == 0 {
        return Ok(x);
    }
    let total = batch.len() * per_obs;
    // SAFETY: `x` is a fresh contiguous CPU tensor of `total` elements of
    // `kind` (4-byte floats or 2-byte bfloat16), owned here until returned;
    // nothing else can reach its storage while the slice lives.
    match kind {
        Kind::BFloat16 => {
            let out = unsafe { std::slice::from_raw_parts_mut(x.data_ptr().cast::<u16>(), total) };
            let convert = |c: usize, src: &[u8], out: &mut [u16]| crate::convert::bytes_to_bf16(src, out, scales[c]);
            fill_observations(spec, batch, out, &convert)?;
        }
        _ => {
            let out = unsafe { std::slice::from_raw_parts_mut(x.data_ptr().cast::<f32>(), total) };
            let convert = |c: usize, src: &[u8], out: &mut [f32]| crate::convert::bytes_to_f32(src, out, scales[c]);
            fill_observations(spec, batch, out, &convert)?;
        }
    }
    Ok(x)
}

/// Decodes `batch` into consecutive observations of `out`, in up to
/// libtorch's thread count of parts, on libtorch's own OpenMP team where
/// there is one (`crate::omp`; its threads are spinning anyway between
/// torch ops), else on scoped threads. Every part is decoded before the
/// first part's error is returned.
fn fill_observations<F: AsRef<[EncodedFrame]> + Sync, T: Copy + Send + Sync>(
    spec: &NetworkSpec,
    batch: &[F],
    out: &mut [T],
    convert: &(impl Fn(usize, &[u8], &mut [T]) + Sync),
) -> Result<()> {
    let per_obs = out.len() / batch.len().max(1);
    let fill = |batch: &[F], out: &mut [T]| -> Result<()> {
        let (mut planes, mut interleaved) = (Vec::new(), Vec::new());
        for (frames, o) in batch.iter().zip(out.chunks_exact_mut(per_obs)) {
            decode_observation_with(spec, frames.as_ref(), o, (&mut planes, &mut interleaved), convert)?;
        }
        Ok(())
    };
    let threads = (tch::get_num_threads().max(1) as usize).min(out.len().div_ceil(PARALLEL_MIN)).min(batch.len());
    if threads <= 1 {
        return fill(batch, out);
    }
    let per_thread = batch.len().div_ceil(threads);
    let parts: Vec<Mutex<(&[F], &mut [T])>> =
        batch.chunks(per_thread).zip(out.chunks_mut(per_thread * per_obs)).map(Mutex::new).collect();
    let results: Vec<Mutex<Result<()>>> = parts.iter().map(|_| Mutex::new(Ok(()))).collect();
    let next = AtomicUsize::new(0);
    // Each thread takes parts until none is left (a team may be smaller).
    let work = || {
        loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            let (Some(part), Some(result)) = (parts.get(i), results.get(i)) else { break };
            let mut part = part.lock().unwrap_or_else(PoisonError::into_inner);
            let (b, o) = &mut *part;
            *result.lock().unwrap_or_else(PoisonError::into_inner) = fill(b, o);
        }
    };
    let panicked = || Error::Obs("a decoding thread panicked".into());
    if !crate::omp::run_on_team(threads, &work).map_err(|()| panicked())? {
        std::thread::scope(|s| {
            let helpers: Vec<_> = (1..threads).map(|_| s.spawn(work)).collect();
            work();
            helpers.into_iter().try_for_each(|h| h.join().map_err(|_| panicked()))
        })?;
    }
    results.into_iter().try_for_each(|r| r.into_inner().unwrap_or_else(PoisonError::into_inner))
}

/// Rebuilds `[N, H, W]` uint8 masks on `device` from their spans
/// ([`segdoom_codec::append_spans`]); `None` when a frame's codec has no span
/// form. The spans expand with `repeat_interleave` into class ids with
/// [`COPY_ABOVE`] marking copies; a copied pixel takes the value of the
/// nearest literal pixel above it in its column (or 0 when there is none,
/// the prediction of the first row), which a running maximum of the literal
/// rows' indices finds for every pixel at once.
fn masks_from_spans(frames: &[&EncodedFrame], h: i64, w: i64, device: Device) -> Result<Option<Tensor>> {
    let (mut values, mut lengths) = (Vec::new(), Vec::new());
    for f in frames {
        if !append_spans(f, &mut values, &mut lengths).map_err(|e| Error::Obs(e.to_string()))? {
            return Ok(None);
        }
    }
    let n = frames.len() as i64;
    let total = n * h * w;
    let values = Tensor::from_slice(&values).to_device(device);
    let lengths = Tensor::from_slice(&lengths).to_device(device);
    let x = values.f_repeat_interleave_self_tensor(&lengths, 0, total)?.view([n, h, w]);
    let literal = x.ne(i64::from(COPY_ABOVE));
    // Row r of a literal pixel is r + 1; 0 stands for the zero row above the frame.
    let rows = Tensor::arange_start(1, h + 1, (Kind::Int64, device)).view([1, h, 1]);
    let source = (rows * literal.to_kind(Kind::Int64)).cummax(1).0;
    let ids = x.clamp_min(0).to_kind(Kind::Uint8);
    let padded = Tensor::cat(&[Tensor::zeros([n, 1, w], (Kind::Uint8, device)), ids], 1);
    Ok(Some(padded.gather(1, &source, false)))
}

/// The factor of each input channel: 1/255 for RGB, [`SS_SCALE`] for masks.
fn channel_scales(spec: &NetworkSpec) -> Vec<f32> {
    ss_channels(spec).iter().map(|&ss| if ss { SS_SCALE as f32 } else { 1.0 / 255.0 }).collect()
}

/// Converts a `[N, C, H, W]` uint8 batch to the network's float input.
pub fn preprocess(spec: &NetworkSpec, obs: &Tensor) -> Tensor {
    let scale = channel_scales(spec);
    let scale = Tensor::from_slice(&scale).to_device(obs.device()).view([1, scale.len() as i64, 1, 1]);
    if obs.kind() == Kind::Float {
        // to_kind would return `obs` itself: never scale the caller's tensor.
        return obs * scale;
    }
    // Scaled in place: an out-of-place product allocates a second batch-sized
    // float tensor, whose fresh pages cost ~10x the multiply (measured with
    // torch on this machine: 11.7 ms against 0.9 ms for a 32-frame RGB+SS
    // batch at 144x256).
    let mut x = obs.to_kind(Kind::Float);
    let _ = x.g_mul_(&scale);
    x
}

/// Decodes a batch of observations into the network's float input on `device`.
pub fn batch_from_frames(spec: &NetworkSpec, batch: &[&[EncodedFrame]], device: Device) -> Result<Tensor> {
    decode_batch(spec, batch, device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use segdoom_codec::{ImageCodec, MaskCodec, MaskShape, encode_image, encode_mask};

    #[test]
    fn rgb_ss_observation_from_codec_frames() {
        let spec = NetworkSpec::thesis(Representation::RgbSs, 1).with_frame(2, 3);
        let rgb: Vec<u8> = (0..18).map(|i| i as u8 * 10).collect();
        let mask = [0u8, 1, 2, 12, 12, 0];
        let frames = [
            encode_image(ImageCodec::Lz4, &rgb, 2, 3, 3).expect("rgb"),
            encode_mask(MaskCodec::Segv1, &mask, MaskShape::new(2, 3), 13).expect("mask"),
        ];
        let x = batch_from_frames(&spec, &[&frames], Device::Cpu).expect("decode");
        assert_eq!(x.size(), [1, 4, 2, 3]);
        // Channel 0 is R of every pixel: rgb[0], rgb[3], ...
        let r: Vec<f32> = Vec::try_from(x.get(0).get(0).flatten(0, -1)).expect("vec");
        assert!((r[1] - 30.0 / 255.0).abs() < 1e-6, "{r:?}");
        let ss: Vec<f32> = Vec::try_from(x.get(0).get(3).flatten(0, -1)).expect("vec");
        assert!((ss[3] - 12.0 * 20.0 / 255.0).abs() < 1e-6, "{ss:?}");
        // The wrong order of frames is an error, not garbage.
        let swapped = [frames[1].clone(), frames[0].clone()];
        assert!(batch_from_frames(&spec, &[&swapped], Device::Cpu).is_err());
    }

    #[test]
    fn batch_decoding_equals_one_at_a_time() {
        let (h, w) = (5u32, 7u32);
        for (repr, k) in [
            (Representation::Rgb, 1),
            (Representation::Ss, 1),
            (Representation::RgbSs, 1),
            (Representation::SsStack, 3),
        ] {
            let spec = NetworkSpec::thesis(repr, k).with_frame(h, w);
            let obs: Vec<Vec<EncodedFrame>> = (0..3u8)
                .map(|i| {
                    let rgb: Vec<u8> = (0..h * w * 3).map(|p| (p as u8).wrapping_mul(7).wrapping_add(i)).collect();
                    let mask = |j: u8| -> EncodedFrame {
                        let m: Vec<u8> = (0..h * w).map(|p| ((p as u8) + i + j) % 13).collect();
                        encode_mask(MaskCodec::Segv1, &m, MaskShape::new(h, w), 13).unwrap()
                    };
                    match repr {
                        Representation::Rgb => vec![encode_image(ImageCodec::Lz4, &rgb, h, w, 3).unwrap()],
                        Representation::RgbSs => vec![encode_image(ImageCodec::Lz4, &rgb, h, w, 3).unwrap(), mask(0)],
                        _ => (0..k as u8).map(mask).collect(),
                    }
                })
                .collect();
            let batch = decode_batch(&spec, &obs, Device::Cpu).unwrap();
            let c = ss_channels(&spec).len();
            let mut bytes = vec![0u8; 3 * c * (h * w) as usize];
            for (o, out) in obs.iter().zip(bytes.chunks_exact_mut(c * (h * w) as usize)) {
                decode_observation(&spec, o, out, &mut Vec::new()).unwrap();
            }
            let one = preprocess(&spec, &Tensor::from_slice(&bytes).view([3, c as i64, h as i64, w as i64]));
            assert!(batch.allclose(&one, 0.0, 0.0, false), "{repr:?}");
            // The device path (spans expanded by tensor ops; on the CPU here,
            // the same ops a GPU runs) gives the same input.
            let spans = decode_batch_at(&spec, &obs, Device::Cpu, MaskDecode::Device).unwrap();
            assert!(spans.allclose(&one, 0.0, 0.0, false), "{repr:?} from spans");
        }
    }

    #[test]
    fn host_decoding_fills_float_and_bf16_batches_across_threads() {
        // Big enough to be split over threads, planes large enough for
        // streaming stores and of a size that leaves most planes unaligned;
        // the RGB bytes take every value.
        let (h, w) = (97u32, 190u32);
        assert!((h * w) as usize > crate::convert::STREAM_MIN && (h * w) % 16 != 0);
        let spec = NetworkSpec::thesis(Representation::RgbSs, 1).with_frame(h, w);
        let obs: Vec<Vec<EncodedFrame>> = (0..24u32)
            .map(|i| {
                let rgb: Vec<u8> = (0..h * w * 3).map(|p| (p * 31 + i * 7) as u8).collect();
                let m: Vec<u8> = (0..h * w).map(|p| ((p / 5 + i) % 13) as u8).collect();
                // Every RGB codec: planes (what actors send) and interleaved.
                let codec = ImageCodec::ALL[i as usize % ImageCodec::ALL.len()];
                vec![
                    encode_image(codec, &rgb, h, w, 3).unwrap(),
                    encode_mask(MaskCodec::Segv1, &m, MaskShape::new(h, w), 13).unwrap(),
                ]
            })
            .collect();
        assert!(obs.len() * 4 * (h * w) as usize > 2 * PARALLEL_MIN);
        // The reference goes through uint8 tensors, torch's cat and
        // preprocess (the path a GPU takes).
        let reference = decode_batch_at(&spec, &obs, Device::Cpu, MaskDecode::Device).unwrap();
        let floats = decode_batch(&spec, &obs, Device::Cpu).unwrap();
        assert_eq!(floats.kind(), Kind::Float);
        assert!(floats.equal(&reference), "the one-pass float decode differs");
        // Both read RGB as planes: check those against the pixels read
        // interleaved and permuted by torch.
        for (i, o) in obs.iter().enumerate() {
            let mut px = vec![0u8; (h * w * 3) as usize];
            decode_frame(&o[0], &mut px).unwrap();
            let planes = Tensor::from_slice(&px).view([i64::from(h), i64::from(w), 3]).permute([2, 0, 1]);
            let got = (floats.get(i as i64).narrow(0, 0, 3) * 255.0).round().to_kind(Kind::Uint8);
            assert!(got.equal(&planes), "observation {i}: RGB planes");
        }
        let low = decode_batch_as(&spec, &obs, Device::Cpu, MaskDecode::Host, Kind::BFloat16).unwrap();
        assert_eq!(low.kind(), Kind::BFloat16);
        assert!(low.equal(&reference.to_kind(Kind::BFloat16)), "bf16 must round as torch does");
        assert!(!low.to_kind(Kind::Float).equal(&floats), "bf16 rounds some inputs");
        // A damaged frame in the last thread's share is an error.
        let mut bad = obs.clone();
        let last = &mut bad[23][1];
        last.data = last.data.slice(..last.data.len() - 1);
        assert!(decode_batch(&spec, &bad, Device::Cpu).is_err());
        let mut bad = obs.clone();
        let at = (20..24).find(|&i| ImageCodec::ALL[i % ImageCodec::ALL.len()] == ImageCodec::Lz4Planar).unwrap();
        let planar = &mut bad[at][0];
        assert_eq!(FrameKind::of(planar).unwrap(), FrameKind::Image(ImageCodec::Lz4Planar));
        planar.data = planar.data.slice(..planar.data.len() - 1);
        assert!(decode_batch(&spec, &bad, Device::Cpu).is_err());
        assert!(decode_batch_as(&spec, &obs, Device::Cpu, MaskDecode::Host, Kind::Int64).is_err());
    }

    #[test]
    fn device_decoding_matches_the_host_on_doom_like_masks() {
        // Masks shaped like Doom frames (ViZDoom has no pitch, so columns
        // repeat down the frame): vertical bands whose edges move a little
        // every few rows, blobs, zero rows at the top; frames where every
        // copy is longer than a row; and noise where nothing is copied.
        let (h, w) = (24u32, 40u32);
        let mut seed = 0x2545_F491_4F6C_DD1Du64;
        let mut next = |m: u64| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % m) as u8
        };
        let mut masks = Vec::new();
        for kind in 0..12 {
            let mut m = vec![0u8; (h * w) as usize];
            let edges: Vec<u32> = (0..4).map(|_| u32::from(next(u64::from(w)))).collect();
            for r in 0..h {
                for c in 0..w {
                    let band = edges.iter().filter(|&&e| c >= e + r / 6).count() as u8;
                    m[(r * w + c) as usize] = match kind % 4 {
                        0 => band % 13,
                        1 if r < 3 => 0,
                        1 => (band + u8::from((r + c) % 11 == 0)) % 13,
                        2 => 7,
                        _ => next(13),
                    };
                }
            }
            masks.push(encode_mask(MaskCodec::Segv1, &m, MaskShape::new(h, w), 13).unwrap());
        }
        for k in [1u32, 4] {
            let repr = if k == 1 { Representation::Ss } else { Representation::SsStack };
            let spec = NetworkSpec::thesis(repr, k).with_frame(h, w);
            let obs: Vec<Vec<EncodedFrame>> = masks.chunks(k as usize).map(<[EncodedFrame]>::to_vec).collect();
            let host = decode_batch_at(&spec, &obs, Device::Cpu, MaskDecode::Host).unwrap();
            let spans = decode_batch_at(&spec, &obs, Device::Cpu, MaskDecode::Device).unwrap();
            assert_eq!(host.size(), [12 / i64::from(k), i64::from(k), 24, 40]);
            assert!(spans.equal(&host), "SS({k}) from spans differs from the host decode");
        }
        // A damaged frame is an error on the device path too; a raw mask
        // (no span form) falls back to the host.
        let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(h, w);
        let mut cut = masks[0].clone();
        cut.data = cut.data.slice(..cut.data.len() - 1);
        assert!(decode_batch_at(&spec, &[vec![cut]], Device::Cpu, MaskDecode::Device).is_err());
        let raw = encode_mask(MaskCodec::Raw, &vec![3; (h * w) as usize], MaskShape::new(h, w), 13).unwrap();
        let x = decode_batch_at(&spec, &[vec![raw]], Device::Cpu, MaskDecode::Device).unwrap();
        assert!((f64::try_from(x.mean(Kind::Float)).unwrap() - 3.0 * SS_SCALE).abs() < 1e-6);
    }
}
