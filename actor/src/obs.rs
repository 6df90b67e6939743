//! The four observation representations (DESIGN.md section 5,
//! "Representations"), assembled from one env's frames.
//!
//! RGB = 3 x H x W, SS = 1 x H x W, RGB+SS = [R, G, B, SS], SS(k) = the last k
//! masks one env step apart, oldest first, filled with copies of the first
//! mask at reset. The actor feeds the assembled bytes to its own policy; on
//! the wire a step carries only the newest frames ([`Representation::wire_frames`]:
//! lz4-planar RGB and/or a segv1 mask) and the learner rebuilds SS(k) stacks.

use std::collections::VecDeque;

use segdoom_codec::{ImageCodec, MaskCodec, MaskShape, encode_image, encode_mask};
use segdoom_policy::Representation;
use segdoom_proto::v1::EncodedFrame;

use crate::{Error, Result};

/// The last `k` masks of one env.
#[derive(Debug, Clone)]
pub struct FrameStack {
    k: usize,
    masks: VecDeque<Vec<u8>>,
}

impl FrameStack {
    /// An empty stack of depth `k` (at least 1).
    pub fn new(k: usize) -> Self {
        Self { k: k.max(1), masks: VecDeque::with_capacity(k.max(1)) }
    }

    /// Depth.
    pub fn depth(&self) -> usize {
        self.k
    }

    /// A new episode: `k` copies of its first mask.
    pub fn reset(&mut self, first: &[u8]) {
        self.masks.clear();
        self.masks.extend(std::iter::repeat_n(first.to_vec(), self.k));
    }

    /// The next step's mask; the oldest drops out. Resets if empty.
    pub fn push(&mut self, mask: &[u8]) {
        if self.masks.is_empty() {
            return self.reset(mask);
        }
        let mut oldest = self.masks.pop_front().unwrap_or_default();
        oldest.clear();
        oldest.extend_from_slice(mask);
        self.masks.push_back(oldest);
    }

    /// Oldest first.
    pub fn iter(&self) -> impl Iterator<Item = &[u8]> {
        self.masks.iter().map(Vec::as_slice)
    }
}

/// Input channels of `representation` with stack depth `k`.
pub fn channels(representation: Representation, k: usize) -> usize {
    match representation {
        Representation::Rgb => 3,
        Representation::Ss => 1,
        Representation::RgbSs => 4,
        Representation::SsStack => k,
        Representation::Vector => 0,
    }
}

/// Writes the policy input `[C, H, W]` (uint8: RGB bytes, class ids) for the
/// current step into `out`. `rgb` is ViZDoom's H x W x 3; `stack` holds the
/// masks, its newest being this step's.
pub fn assemble(representation: Representation, rgb: &[u8], stack: &FrameStack, out: &mut [u8]) -> Result<()> {
    let plane = stack.iter().next().map_or(rgb.len() / 3, <[u8]>::len);
    let want = channels(representation, stack.depth()) * plane;
    if out.len() != want || (representation_has_rgb(representation) && rgb.len() != 3 * plane) {
        return Err(Error::Config(format!(
            "observation buffer of {} bytes for {representation:?}, need {want} (RGB {} of {})",
            out.len(),
            rgb.len(),
            3 * plane
        )));
    }
    let needs_masks = !matches!(representation, Representation::Rgb | Representation::Vector);
    if needs_masks && stack.iter().next().is_none() {
        return Err(Error::Config(format!("{representation:?} needs a mask: push one into the stack first")));
    }
    let mut offset = 0;
    if representation_has_rgb(representation) {
        // HWC -> CHW.
        for (p, px) in rgb.chunks_exact(3).enumerate() {
            for (c, &v) in px.iter().enumerate() {
                out[c * plane + p] = v;
            }
        }
        offset = 3 * plane;
    }
    let masks: Vec<&[u8]> = match representation {
        Representation::Ss | Representation::RgbSs => stack.iter().last().into_iter().collect(),
        Representation::SsStack => stack.iter().collect(),
        Representation::Rgb | Representation::Vector => Vec::new(),
    };
    for m in masks {
        if m.len() != plane {
            return Err(Error::Config(format!("a mask of {} pixels, the frame has {plane}", m.len())));
        }
        out[offset..offset + plane].copy_from_slice(m);
        offset += plane;
    }
    Ok(())
}

fn representation_has_rgb(r: Representation) -> bool {
    matches!(r, Representation::Rgb | Representation::RgbSs)
}

/// The frames a step carries on the wire: RGB as lz4-planar (the learner
/// reads channel planes, which also decompress faster than interleaved
/// pixels), the newest mask as segv1 (SS(k) stacks are rebuilt by the
/// learner, never sent k times).
pub fn wire_frames(
    representation: Representation,
    rgb: &[u8],
    mask: &[u8],
    shape: MaskShape,
    num_classes: u32,
) -> Result<Vec<EncodedFrame>> {
    let mut frames = Vec::with_capacity(2);
    if representation_has_rgb(representation) {
        frames.push(encode_image(ImageCodec::Lz4Planar, rgb, shape.height, shape.width, 3)?);
    }
    if representation != Representation::Rgb && representation != Representation::Vector {
        frames.push(encode_mask(MaskCodec::DEFAULT, mask, shape, num_classes)?);
    }
    Ok(frames)
}

/// The frames a capture carries for episode logs: RGB as `png` (8-bit
/// indexed: Doom frames have at most 256 colours; on Map 1 made 1.56x
/// faster than lz4-planar at 0.43x its bytes, and the recorder hands it to
/// viewers as it is) and the ground-truth mask as segv1.
pub fn capture_frames(rgb: &[u8], mask: &[u8], shape: MaskShape, num_classes: u32) -> Result<Vec<EncodedFrame>> {
    Ok(vec![
        encode_image(ImageCodec::Png, rgb, shape.height, shape.width, 3)?,
        encode_mask(MaskCodec::DEFAULT, mask, shape, num_classes)?,
    ])
}

#[cfg(test)]
mod tests {
    use super::*;
    use segdoom_policy::NetworkSpec;
    use segdoom_policy::obs::decode_observation;

    #[test]
    fn stack_is_oldest_first_and_filled_at_reset() {
        let mut s = FrameStack::new(4);
        s.push(&[1, 1]);
        assert_eq!(s.iter().collect::<Vec<_>>(), [[1, 1]; 4], "filled with the first frame");
        s.push(&[2, 2]);
        s.push(&[3, 3]);
        assert_eq!(s.iter().collect::<Vec<_>>(), [[1, 1], [1, 1], [2, 2], [3, 3]]);
        s.reset(&[9, 9]);
        assert_eq!(s.iter().collect::<Vec<_>>(), [[9, 9]; 4]);
    }

    /// What the actor assembles equals what the learner decodes from the
    /// wire frames (for SS(k): the stack of the last k wire masks).
    #[test]
    fn assembly_matches_the_policy_decoder() {
        let (h, w) = (36u32, 40u32);
        let plane = (h * w) as usize;
        let shape = MaskShape::new(h, w);
        let rgb_of = |t: usize| (0..plane * 3).map(|i| ((i * 7 + t * 13) % 251) as u8).collect::<Vec<_>>();
        let mask_of = |t: usize| (0..plane).map(|i| ((i / 37 + t) % 13) as u8).collect::<Vec<_>>();
        for (repr, k) in [
            (Representation::Rgb, 1),
            (Representation::Ss, 1),
            (Representation::RgbSs, 1),
            (Representation::SsStack, 4),
        ] {
            let spec = NetworkSpec::thesis(repr, k as u32).with_frame(h, w);
            let mut stack = FrameStack::new(k);
            let mut sent: Vec<Vec<EncodedFrame>> = Vec::new();
            for t in 0..6 {
                let (rgb, mask) = (rgb_of(t), mask_of(t));
                stack.push(&mask);
                let mut ours = vec![0u8; channels(repr, k) * plane];
                assemble(repr, &rgb, &stack, &mut ours).expect("assemble");
                sent.push(wire_frames(repr, &rgb, &mask, shape, 13).expect("wire"));
                // The learner side: the newest frames, or the last k masks
                // (repeating the first at the start of the episode).
                let frames: Vec<EncodedFrame> = if repr == Representation::SsStack {
                    (0..k).map(|j| sent[(t + j + 1).saturating_sub(k)][0].clone()).collect()
                } else {
                    sent[t].clone()
                };
                let mut theirs = vec![0u8; ours.len()];
                decode_observation(&spec, &frames, &mut theirs, &mut Vec::new()).expect("decode");
                assert_eq!(ours, theirs, "{repr:?} step {t}");
            }
        }
    }

    #[test]
    fn wrong_buffer_sizes_are_errors() {
        let mut stack = FrameStack::new(1);
        stack.push(&[0; 4]);
        assert!(assemble(Representation::RgbSs, &[0; 12], &stack, &mut [0; 15]).is_err());
        assert!(assemble(Representation::RgbSs, &[0; 9], &stack, &mut [0; 16]).is_err());
        assert!(assemble(Representation::RgbSs, &[0; 12], &stack, &mut [0; 16]).is_ok());
        let empty = FrameStack::new(1);
        assert!(assemble(Representation::Ss, &[], &empty, &mut [0; 4]).is_err(), "no stale mask bytes");
    }

    /// Captures carry RGB as png and the truth mask as segv1; both give the
    /// frame back exactly.
    #[test]
    fn capture_frames_are_a_png_and_a_segv1_mask() {
        let shape = MaskShape::new(6, 8);
        let rgb: Vec<u8> = (0..6 * 8 * 3).map(|i| (i / 7 * 31 % 256) as u8).collect();
        let mask: Vec<u8> = (0..6 * 8).map(|i| (i / 12) as u8).collect();
        let frames = capture_frames(&rgb, &mask, shape, 13).unwrap();
        let kinds: Vec<_> = frames.iter().map(|f| segdoom_codec::FrameKind::of(f).unwrap()).collect();
        assert_eq!(
            kinds,
            [segdoom_codec::FrameKind::Image(ImageCodec::Png), segdoom_codec::FrameKind::Mask(MaskCodec::DEFAULT)]
        );
        let (mut got_rgb, mut got_mask) = (vec![0; rgb.len()], vec![0; mask.len()]);
        segdoom_codec::decode_frame(&frames[0], &mut got_rgb).unwrap();
        segdoom_codec::decode_frame(&frames[1], &mut got_mask).unwrap();
        assert_eq!((got_rgb, got_mask), (rgb.clone(), mask.clone()));
        assert!(capture_frames(&rgb[1..], &mask, shape, 13).is_err(), "a frame of the wrong size");
    }
}
