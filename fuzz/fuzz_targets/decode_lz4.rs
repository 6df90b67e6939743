//! The LZ4 RGB decoder on arbitrary bytes: errors, never panics, never writes
//! past the declared frame.
#![no_main]

use libfuzzer_sys::fuzz_target;
use segdoom_codec::ImageCodec;

fuzz_target!(|input: &[u8]| {
    if input.len() < 2 {
        return;
    }
    let (h, w) = (u32::from(input[0] % 64) + 1, u32::from(input[1] % 64) + 1);
    let mut out = vec![0u8; (h * w * 3) as usize];
    let _ = ImageCodec::Lz4.decode(&input[2..], h, w, 3, &mut out);
});
