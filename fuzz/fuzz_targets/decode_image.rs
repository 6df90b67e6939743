//! The RGB decoders on arbitrary bytes: errors, never panics.
#![no_main]

use libfuzzer_sys::fuzz_target;
use segdoom_codec::ImageCodec;

fuzz_target!(|input: &[u8]| {
    if input.len() < 3 {
        return;
    }
    let codec = ImageCodec::ALL[usize::from(input[0]) % ImageCodec::ALL.len()];
    let h = u32::from(input[1] % 64) + 1;
    let w = u32::from(input[2] % 64) + 1;
    let mut out = vec![0u8; (h * w * 3) as usize];
    let _ = codec.decode(&input[3..], h, w, 3, &mut out);
});
