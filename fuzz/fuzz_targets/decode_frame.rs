//! A whole `EncodedFrame` off the wire: protobuf decoding, then the header
//! checks (absurd sizes must be refused before any allocation), then the codec,
//! read as pixels and as planes (the two must accept the same frames).
#![no_main]

use libfuzzer_sys::fuzz_target;
use prost::Message;
use segdoom_codec::{checked_frame_bytes, decode_frame, decode_frame_planes};
use segdoom_proto::v1::EncodedFrame;

fuzz_target!(|input: &[u8]| {
    let Ok(frame) = EncodedFrame::decode(input) else { return };
    // The caller sizes the buffer from the header, as the learner does; keep
    // the fuzzer's memory small.
    let Ok(n) = checked_frame_bytes(frame.height, frame.width, frame.channels) else { return };
    if n > 1 << 20 {
        return;
    }
    let (mut out, mut planes, mut scratch) = (vec![0u8; n], vec![0u8; n], Vec::new());
    let as_pixels = decode_frame(&frame, &mut out).is_ok();
    assert_eq!(as_pixels, decode_frame_planes(&frame, &mut planes, &mut scratch).is_ok());
});
