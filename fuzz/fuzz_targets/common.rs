//! Shared body of the per-decoder targets.

use segdoom_codec::{MaskCodec, MaskShape};

/// Decodes `input[3..]` as `codec`, with the shape and class count taken from
/// the first three bytes. Anything accepted must hold only valid class ids and
/// survive a re-encode and decode unchanged.
pub fn mask_decoder(codec: MaskCodec, input: &[u8]) {
    if input.len() < 3 {
        return;
    }
    let shape = MaskShape::new(u32::from(input[0] % 64) + 1, u32::from(input[1]) + 1);
    let classes = u32::from(input[2] % 16) + 1;
    let mut out = vec![0u8; (shape.height * shape.width) as usize];
    if codec.decode(&input[3..], shape, classes, &mut out).is_ok() {
        assert!(out.iter().all(|&v| u32::from(v) < classes));
        let mut again = Vec::new();
        codec.encode(&out, shape, classes, &mut again).expect("re-encode");
        let mut back = vec![0u8; out.len()];
        codec.decode(&again, shape, classes, &mut back).expect("re-decode");
        assert_eq!(back, out);
    }
}
