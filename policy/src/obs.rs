//! Observations from codec frames to the network's input.
//!
//! An observation is the list of frames of one representation, in order:
//! RGB `[rgb]`, SS `[mask]`, RGB+SS `[rgb, mask]`, SS(k) `[mask_oldest, ...,
//! mask_newest]`. They decode into `[C, H, W]` bytes; [`preprocess`] turns a
//! batch into floats the way the thesis fed them: RGB / 255, and class ids as
//! `id * 20 / 255` (the thesis scaled ids by 20 to spread them over 0..255).

use segdoom_codec::{FrameKind, decode_frame};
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
/// `scratch` is reused between calls for the RGB transpose.
pub fn decode_observation(
    spec: &NetworkSpec,
    frames: &[EncodedFrame],
    out: &mut [u8],
    scratch: &mut Vec<u8>,
) -> Result<()> {
    let plane = (spec.height * spec.width) as usize;
    if out.len() != plane * ss_channels(spec).len() {
        return Err(Error::Obs(format!(
            "output holds {} bytes, the observation needs {}",
            out.len(),
            plane * ss_channels(spec).len()
        )));
    }
    check_frames(spec, frames)?;
    let mut channel = 0;
    for f in frames {
        if f.channels == 1 {
            decode_frame(f, &mut out[channel * plane..(channel + 1) * plane]).map_err(|e| Error::Obs(e.to_string()))?;
            channel += 1;
        } else {
            scratch.resize(plane * 3, 0);
            decode_frame(f, scratch).map_err(|e| Error::Obs(e.to_string()))?;
            for (p, px) in scratch.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    out[(channel + c) * plane + p] = px[c];
                }
            }
            channel += 3;
        }
    }
    Ok(())
}

/// Decodes a batch of observations into the network's float input on
/// `device`: RGB frames into one H x W x 3 slab that torch turns
/// channels-first (vectorised, and on the GPU when `device` is one), masks
/// straight into their planes.
pub fn decode_batch<F: AsRef<[EncodedFrame]>>(spec: &NetworkSpec, batch: &[F], device: Device) -> Result<Tensor> {
    let plane = (spec.height * spec.width) as usize;
    let layout = ss_channels(spec);
    let masks_per_obs = layout.iter().filter(|&&m| m).count();
    let has_rgb = masks_per_obs < layout.len();
    let n = batch.len();
    let mut rgb = vec![0u8; if has_rgb { n * plane * 3 } else { 0 }];
    let mut masks = vec![0u8; n * plane * masks_per_obs];
    for (i, frames) in batch.iter().enumerate() {
        let frames = frames.as_ref();
        check_frames(spec, frames)?;
        let mut m = 0;
        for f in frames {
            let out = if f.channels == 1 {
                m += 1;
                &mut masks[((i * masks_per_obs) + m - 1) * plane..][..plane]
            } else {
                &mut rgb[i * plane * 3..][..plane * 3]
            };
            decode_frame(f, out).map_err(|e| Error::Obs(e.to_string()))?;
        }
    }
    let (n, h, w) = (n as i64, i64::from(spec.height), i64::from(spec.width));
    let masks = Tensor::from_slice(&masks).view([n, masks_per_obs as i64, h, w]).to_device(device);
    let x = if has_rgb {
        let rgb = Tensor::from_slice(&rgb).view([n, h, w, 3]).to_device(device).permute([0, 3, 1, 2]);
        if masks_per_obs > 0 { Tensor::cat(&[rgb, masks], 1) } else { rgb }
    } else {
        masks
    };
    Ok(preprocess(spec, &x))
}

/// Converts a `[N, C, H, W]` uint8 batch to the network's float input.
pub fn preprocess(spec: &NetworkSpec, obs: &Tensor) -> Tensor {
    let layout = ss_channels(spec);
    let scale: Vec<f32> = layout.iter().map(|&ss| if ss { SS_SCALE as f32 } else { 1.0 / 255.0 }).collect();
    let scale = Tensor::from_slice(&scale).to_device(obs.device()).view([1, layout.len() as i64, 1, 1]);
    obs.to_kind(Kind::Float) * scale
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
        }
    }
}
