//! The compressed RGB decoders (interleaved `lz4`, `lz4-planar` and `png`,
//! what captures carry; each read as pixels and as planes) on arbitrary
//! bytes: errors, never panics, never writes past the declared frame, and
//! both reads of one input agree.
#![no_main]

use libfuzzer_sys::fuzz_target;
use segdoom_codec::ImageCodec;

fuzz_target!(|input: &[u8]| {
    if input.len() < 2 {
        return;
    }
    let (h, w) = (u32::from(input[0] % 64) + 1, u32::from(input[1] % 64) + 1);
    let plane = (h * w) as usize;
    let (mut pixels, mut planes, mut scratch) = (vec![0u8; plane * 3], vec![0u8; plane * 3], Vec::new());
    for codec in [ImageCodec::Lz4, ImageCodec::Lz4Planar, ImageCodec::Png] {
        let as_pixels = codec.decode(&input[2..], h, w, 3, &mut pixels).is_ok();
        let as_planes = codec.decode_planes(&input[2..], h, w, 3, &mut planes, &mut scratch).is_ok();
        assert_eq!(as_pixels, as_planes, "{codec:?}");
        if as_pixels {
            for i in 0..plane {
                for c in 0..3 {
                    assert_eq!(planes[c * plane + i], pixels[i * 3 + c]);
                }
            }
        }
    }
});
