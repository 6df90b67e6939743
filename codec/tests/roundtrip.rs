//! Round-trip properties and bad-input behaviour of every mask codec, and
//! bad-input behaviour of the image codecs.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use proptest::prelude::*;
use segdoom_codec::{CodecError, ImageCodec, MaskCodec, MaskShape};

/// Masks shaped like segmentation frames: a few rectangles over a background,
/// plus random noise pixels.
fn blocky_mask() -> impl Strategy<Value = (MaskShape, u32, Vec<u8>)> {
    (1u32..40, 1u32..70, 1u32..=16).prop_flat_map(|(h, w, k)| {
        let rects = prop::collection::vec((0..h, 0..w, 1..=h, 1..=w, 0..k), 0..6);
        let noise = prop::collection::vec((0..h * w, 0..k), 0..10);
        (Just(MaskShape::new(h, w)), Just(k), rects, noise).prop_map(|(s, k, rects, noise)| {
            let (h, w) = (s.height as usize, s.width as usize);
            let mut m = vec![0u8; h * w];
            for (y, x, rh, rw, v) in rects {
                for yy in y as usize..(y + rh).min(s.height) as usize {
                    for xx in x as usize..(x + rw).min(s.width) as usize {
                        m[yy * w + xx] = v as u8;
                    }
                }
            }
            for (p, v) in noise {
                m[p as usize] = v as u8;
            }
            (s, k, m)
        })
    })
}

fn uniform_random_mask() -> impl Strategy<Value = (MaskShape, u32, Vec<u8>)> {
    (1u32..30, 1u32..50, 1u32..=16).prop_flat_map(|(h, w, k)| {
        (Just(MaskShape::new(h, w)), Just(k), prop::collection::vec(0..k as u8, (h * w) as usize))
    })
}

fn check_round_trip(shape: MaskShape, k: u32, mask: &[u8]) {
    for codec in MaskCodec::ALL {
        let mut enc = Vec::new();
        codec.encode(mask, shape, k, &mut enc).expect("encode");
        let mut out = vec![0xEE; mask.len()];
        codec.decode(&enc, shape, k, &mut out).expect("decode");
        assert_eq!(out, mask, "{codec:?} {shape:?}");
        // Every strict prefix is an error, never a panic and never a silent
        // partial frame.
        for cut in 0..enc.len() {
            assert!(codec.decode(&enc[..cut], shape, k, &mut out).is_err(), "{codec:?} prefix {cut}");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, .. ProptestConfig::default() })]

    #[test]
    fn blocky_masks_round_trip((shape, k, mask) in blocky_mask()) {
        check_round_trip(shape, k, &mask);
    }

    #[test]
    fn random_masks_round_trip((shape, k, mask) in uniform_random_mask()) {
        check_round_trip(shape, k, &mask);
    }

    /// Arbitrary bytes never panic any decoder, and anything accepted is a
    /// frame of valid class ids.
    #[test]
    fn garbage_never_panics(data in prop::collection::vec(any::<u8>(), 0..300), h in 1u32..20, w in 1u32..20, k in 1u32..=16) {
        let shape = MaskShape::new(h, w);
        let mut out = vec![0; (h * w) as usize];
        for codec in MaskCodec::ALL {
            if codec.decode(&data, shape, k, &mut out).is_ok() {
                prop_assert!(out.iter().all(|&v| u32::from(v) < k));
            }
        }
    }

    /// Flipping one byte of a valid encoding gives an error or a valid frame.
    #[test]
    fn bit_flips_never_panic((shape, k, mask) in blocky_mask(), at in any::<prop::sample::Index>(), flip in 1u8..=255) {
        for codec in MaskCodec::ALL {
            let mut enc = Vec::new();
            codec.encode(&mask, shape, k, &mut enc).expect("encode");
            let i = at.index(enc.len());
            enc[i] ^= flip;
            let mut out = vec![0; mask.len()];
            if codec.decode(&enc, shape, k, &mut out).is_ok() {
                prop_assert!(out.iter().all(|&v| u32::from(v) < k));
            }
        }
    }
}

/// An RGB image of flat rectangles over a horizontal gradient, which LZ4
/// encodes with both matches and literals (as it does Doom frames).
fn blocky_image() -> impl Strategy<Value = (u32, u32, Vec<u8>)> {
    (blocky_mask(), any::<u8>()).prop_map(|((shape, _, mask), seed)| {
        let img = mask
            .iter()
            .enumerate()
            .flat_map(|(i, &v)| {
                let ramp = (i % shape.width as usize * 3) as u8;
                [v.wrapping_mul(40) ^ seed, v.wrapping_mul(40).wrapping_add(ramp), ramp ^ seed]
            })
            .collect();
        (shape.height, shape.width, img)
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, .. ProptestConfig::default() })]

    /// Damaged RGB encodings (bytes changed, a range overwritten, cut
    /// short) give an error or an image, never a panic, and the decoder
    /// writes nothing outside its output: the LZ4 decoder (lz4_flex's
    /// pointer decoder, Cargo.toml) checks every length and offset it reads,
    /// and guard bytes around the output would show a copy that ran past it
    /// (its fast paths copy 16 and 18 bytes at a time). Undefined behaviour
    /// short of that is for the `decode_lz4` fuzz target under a sanitizer.
    #[test]
    fn damaged_images_never_panic(
        (h, w, img) in blocky_image(),
        at in any::<prop::sample::Index>(),
        with in prop::collection::vec(any::<u8>(), 1..24),
        cut in any::<prop::sample::Index>(),
    ) {
        const GUARD: usize = 64;
        for codec in ImageCodec::ALL {
            let mut enc = Vec::new();
            codec.encode(&img, h, w, 3, &mut enc).expect("encode");
            let start = at.index(enc.len());
            for (b, x) in enc[start..].iter_mut().zip(&with) {
                *b ^= x | 1;
            }
            enc.truncate(enc.len() - cut.index(enc.len()) / 8);
            let mut buf = vec![0xa5; img.len() + 2 * GUARD];
            let mut scratch = Vec::new();
            let _ = codec.decode(&enc, h, w, 3, &mut buf[GUARD..GUARD + img.len()]);
            let _ = codec.decode_planes(&enc, h, w, 3, &mut buf[GUARD..GUARD + img.len()], &mut scratch);
            let untouched = |g: &[u8]| g.iter().all(|&b| b == 0xa5);
            prop_assert!(untouched(&buf[..GUARD]) && untouched(&buf[GUARD + img.len()..]), "{codec:?} wrote past its output");
            // An output of the wrong size is refused before decoding.
            for len in [img.len() - 1, img.len() + 1] {
                prop_assert!(codec.decode(&enc, h, w, 3, &mut buf[..len]).is_err(), "{codec:?}");
                prop_assert!(codec.decode_planes(&enc, h, w, 3, &mut buf[..len], &mut scratch).is_err(), "{codec:?}");
            }
        }
    }
}

const THESIS: MaskShape = MaskShape::THESIS;

#[test]
fn adversarial_masks_round_trip() {
    let n = 144 * 256;
    // A single run.
    check_round_trip(THESIS, 13, &vec![12; n]);
    // Every pixel its own run, at the maximum class count of the 4-bit codecs.
    let alternating: Vec<u8> = (0..n).map(|i| (i % 16) as u8).collect();
    check_round_trip(THESIS, 16, &alternating);
    // Checkerboard: every pixel differs from the one above and the one left.
    let checker: Vec<u8> = (0..n).map(|i| ((i / 256 + i % 256) % 2) as u8).collect();
    check_round_trip(THESIS, 2, &checker);
    // Above 65,535 pixels the thesis layouts switch to 4-byte indices.
    let big = MaskShape::new(257, 256);
    check_round_trip(big, 13, &(0..257 * 256).map(|i| ((i / 1000) % 13) as u8).collect::<Vec<_>>());
    // Runs crossing row boundaries, and a one-row and one-column frame.
    check_round_trip(MaskShape::new(1, 1000), 13, &(0..1000).map(|i| (i / 333) as u8).collect::<Vec<_>>());
    check_round_trip(MaskShape::new(1000, 1), 13, &(0..1000).map(|i| (i / 333) as u8).collect::<Vec<_>>());
}

#[test]
fn more_than_16_classes_use_the_byte_codecs() {
    let shape = MaskShape::new(8, 32);
    let mask: Vec<u8> = (0..256).map(|i| i as u8).collect();
    for codec in [MaskCodec::Raw, MaskCodec::Rle] {
        let mut enc = Vec::new();
        codec.encode(&mask, shape, 256, &mut enc).expect("encode");
        let mut out = vec![0; 256];
        codec.decode(&enc, shape, 256, &mut out).expect("decode");
        assert_eq!(out, mask);
    }
    for codec in [MaskCodec::Rle4, MaskCodec::Segv1] {
        let err = codec.encode(&mask, shape, 256, &mut Vec::new()).expect_err("4-bit codec");
        assert!(matches!(err, CodecError::Classes { .. }), "{err}");
    }
}

#[test]
fn class_out_of_range_is_rejected_both_ways() {
    let shape = MaskShape::new(2, 4);
    let mask = [0, 1, 2, 3, 4, 5, 6, 7];
    for codec in MaskCodec::ALL {
        let err = codec.encode(&mask, shape, 7, &mut Vec::new()).expect_err("id 7 of 7 classes");
        assert!(matches!(err, CodecError::ClassOutOfRange { id: 7, .. }), "{codec:?}: {err}");
        // Encoded with 8 classes, decoded declaring 7.
        let mut enc = Vec::new();
        codec.encode(&mask, shape, 8, &mut enc).expect("encode");
        let err = codec.decode(&enc, shape, 7, &mut [0; 8]).expect_err("declared 7");
        assert!(matches!(err, CodecError::ClassOutOfRange { id: 7, .. }), "{codec:?}: {err}");
    }
}

#[test]
fn runs_that_do_not_sum_are_rejected() {
    let shape = MaskShape::new(2, 4);
    // rle, u8 indices: count 2, 2 runs covering 4 + 3 = 7 of 8 pixels.
    let short = [2u8, 0, 1, 0, 4, 4, 3];
    let err = MaskCodec::Rle.decode(&short, shape, 13, &mut [0; 8]).expect_err("short");
    assert!(matches!(err, CodecError::RunsDoNotSum { covered: 7, expected: 8, .. }), "{err}");
    // A start that disagrees with the lengths before it.
    let bad_start = [2u8, 0, 1, 0, 5, 4, 4];
    let err = MaskCodec::Rle.decode(&bad_start, shape, 13, &mut [0; 8]).expect_err("start");
    assert!(matches!(err, CodecError::BadStart { index: 1, .. }), "{err}");
    // segv1: a copy longer than the frame.
    let err = MaskCodec::Segv1.decode(&[9 << 1], shape, 13, &mut [0; 8]).expect_err("overlong copy");
    assert!(matches!(err, CodecError::RunsDoNotSum { .. }), "{err}");
    // segv1: trailing bytes after a complete frame.
    let err = MaskCodec::Segv1.decode(&[8 << 1, 0], shape, 13, &mut [0; 8]).expect_err("trailing");
    assert!(matches!(err, CodecError::TrailingBytes { extra: 1, .. }), "{err}");
}

#[test]
fn shape_mismatch_and_absurd_sizes_are_errors_without_allocation() {
    let shape = MaskShape::new(2, 4);
    let mut enc = Vec::new();
    MaskCodec::Segv1.encode(&[0; 8], shape, 13, &mut enc).expect("encode");
    for codec in MaskCodec::ALL {
        let err = codec.decode(&enc, shape, 13, &mut [0; 9]).expect_err("buffer size");
        assert!(matches!(err, CodecError::Shape(_)), "{err}");
        let absurd = MaskShape::new(1 << 20, 1 << 20);
        let err = codec.decode(&enc, absurd, 13, &mut [0; 8]).expect_err("absurd");
        assert!(err.to_string().contains("limit"), "{err}");
        let err = codec.decode(&enc, MaskShape::new(0, 4), 13, &mut []).expect_err("empty");
        assert!(matches!(err, CodecError::Shape(_)), "{err}");
    }
    // A product that wraps around u64 must not pass for a normal frame size:
    // 3019417088 * 24634567 * 248 = 2^64 + 144 * 256 * 3.
    let err = segdoom_codec::checked_frame_bytes(3_019_417_088, 24_634_567, 248).expect_err("wraps u64");
    assert!(err.to_string().contains("limit"), "{err}");
}

#[test]
fn segv1_reports_overlong_varints_and_misplaced_flags() {
    let shape = MaskShape::new(2, 4);
    let err = MaskCodec::Segv1.decode(&[0xff; 6], shape, 13, &mut [0; 8]).expect_err("overlong");
    assert!(err.to_string().contains("varint"), "{err}");
    let err = MaskCodec::Segv1.decode(&[0xff, 0xff], shape, 13, &mut [0; 8]).expect_err("cut varint");
    assert!(matches!(err, CodecError::Truncated { .. }), "{err}");
    // copy 8 of 8 with the "several runs follow" flag.
    let err = MaskCodec::Segv1.decode(&[8 << 1 | 1], shape, 13, &mut [0; 8]).expect_err("flag at end");
    assert!(err.to_string().contains("after the frame is full"), "{err}");
}
