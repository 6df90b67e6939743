//! The `rle` mask decoder on arbitrary bytes and shapes: no panic, nothing out
//! of bounds, and what it accepts is a valid mask that round-trips.
#![no_main]

mod common;

libfuzzer_sys::fuzz_target!(|input: &[u8]| common::mask_decoder(segdoom_codec::MaskCodec::Rle, input));
