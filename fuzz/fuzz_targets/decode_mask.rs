//! Every mask decoder on arbitrary bytes and shapes: no panic, no read or
//! write out of bounds, and anything accepted holds only valid class ids.
#![no_main]

use libfuzzer_sys::fuzz_target;
use segdoom_codec::{MaskCodec, MaskShape};

fuzz_target!(|input: &[u8]| {
    if input.len() < 4 {
        return;
    }
    // First bytes choose the codec and a small shape; the rest is the data.
    let codec = MaskCodec::ALL[usize::from(input[0]) % MaskCodec::ALL.len()];
    let h = u32::from(input[1] % 64) + 1;
    let w = u32::from(input[2]) + 1;
    let classes = u32::from(input[3] % 16) + 1;
    let data = &input[4..];
    let mut out = vec![0u8; (h * w) as usize];
    if codec.decode(data, MaskShape::new(h, w), classes, &mut out).is_ok() {
        assert!(out.iter().all(|&v| u32::from(v) < classes));
        // What decodes must re-encode and decode to the same mask.
        let mut again = Vec::new();
        codec.encode(&out, MaskShape::new(h, w), classes, &mut again).expect("re-encode");
        let mut back = vec![0u8; out.len()];
        codec.decode(&again, MaskShape::new(h, w), classes, &mut back).expect("re-decode");
        assert_eq!(back, out);
    }
});
