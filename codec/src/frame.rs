//! `EncodedFrame` (the wire message) to and from pixels.

use segdoom_proto::v1::{Codec, EncodedFrame};

use crate::{CodecError, ImageCodec, MaskCodec, MaskShape, Result, checked_frame_bytes};

/// What an `EncodedFrame` holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameKind {
    /// A class-id mask (1 channel).
    Mask(MaskCodec),
    /// An image (RGB: 3 channels).
    Image(ImageCodec),
}

impl FrameKind {
    /// The wire enum of this codec.
    pub fn wire(self) -> Codec {
        match self {
            Self::Mask(MaskCodec::Raw) | Self::Image(ImageCodec::Raw) => Codec::Raw,
            Self::Mask(MaskCodec::Rle) => Codec::Rle,
            Self::Mask(MaskCodec::Rle4) => Codec::Rle4,
            Self::Mask(MaskCodec::Segv1) => Codec::Segv1,
            Self::Image(ImageCodec::Lz4) => Codec::Lz4,
            Self::Image(ImageCodec::Lz4Planar) => Codec::Lz4Planar,
            Self::Image(ImageCodec::Png) => Codec::Png,
        }
    }

    /// Reads the kind of `frame` from its codec and channel count.
    pub fn of(frame: &EncodedFrame) -> Result<Self> {
        let codec =
            Codec::try_from(frame.codec).map_err(|_| CodecError::UnsupportedCodec(format!("id {}", frame.codec)))?;
        let mask = frame.channels == 1 && frame.num_classes > 0;
        Ok(match (codec, mask) {
            (Codec::Raw, true) => Self::Mask(MaskCodec::Raw),
            (Codec::Rle, true) => Self::Mask(MaskCodec::Rle),
            (Codec::Rle4, true) => Self::Mask(MaskCodec::Rle4),
            (Codec::Segv1, true) => Self::Mask(MaskCodec::Segv1),
            (Codec::Raw, false) => Self::Image(ImageCodec::Raw),
            (Codec::Lz4, false) => Self::Image(ImageCodec::Lz4),
            (Codec::Lz4Planar, false) => Self::Image(ImageCodec::Lz4Planar),
            (Codec::Png, false) => Self::Image(ImageCodec::Png),
            (c, m) => {
                return Err(CodecError::UnsupportedCodec(format!(
                    "{} for a {} frame",
                    c.as_str_name(),
                    if m { "mask" } else { "image" }
                )));
            }
        })
    }
}

/// Encodes a mask into a wire frame.
pub fn encode_mask(codec: MaskCodec, mask: &[u8], shape: MaskShape, num_classes: u32) -> Result<EncodedFrame> {
    let mut data = Vec::new();
    codec.encode(mask, shape, num_classes, &mut data)?;
    Ok(EncodedFrame {
        codec: FrameKind::Mask(codec).wire() as i32,
        height: shape.height,
        width: shape.width,
        channels: 1,
        num_classes,
        data: data.into(),
    })
}

/// Encodes an H x W x C image into a wire frame.
pub fn encode_image(codec: ImageCodec, pixels: &[u8], height: u32, width: u32, channels: u32) -> Result<EncodedFrame> {
    let mut data = Vec::new();
    codec.encode(pixels, height, width, channels, &mut data)?;
    Ok(EncodedFrame {
        codec: FrameKind::Image(codec).wire() as i32,
        height,
        width,
        channels,
        num_classes: 0,
        data: data.into(),
    })
}

/// Decodes any wire frame into `out` (exactly `height * width * channels`
/// bytes), checking the header first so a hostile size never reaches an
/// allocation.
pub fn decode_frame(frame: &EncodedFrame, out: &mut [u8]) -> Result<FrameKind> {
    decode_frame_with(frame, out, |c, out| c.decode(&frame.data, frame.height, frame.width, frame.channels, out))
}

/// [`decode_frame`] into channel planes (C x H x W: a mask's one plane is
/// its pixels), through `scratch` where the codec stores pixels interleaved
/// ([`ImageCodec::decode_planes`]).
pub fn decode_frame_planes(frame: &EncodedFrame, out: &mut [u8], scratch: &mut Vec<u8>) -> Result<FrameKind> {
    decode_frame_with(frame, out, |c, out| {
        c.decode_planes(&frame.data, frame.height, frame.width, frame.channels, out, scratch)
    })
}

/// The header checks and mask decoding both layouts share; `image` decodes
/// an image frame's data into `out` in its layout.
fn decode_frame_with(
    frame: &EncodedFrame,
    out: &mut [u8],
    image: impl FnOnce(ImageCodec, &mut [u8]) -> Result<()>,
) -> Result<FrameKind> {
    let kind = FrameKind::of(frame)?;
    checked_frame_bytes(frame.height, frame.width, frame.channels)?;
    match kind {
        FrameKind::Mask(c) => {
            c.decode(&frame.data, MaskShape::new(frame.height, frame.width), frame.num_classes, out)?
        }
        FrameKind::Image(c) => image(c, out)?,
    }
    Ok(kind)
}

/// Value [`append_spans`] gives a span of pixels equal to the pixel above
/// (class 0 in the first row).
pub const COPY_ABOVE: i16 = -1;

/// Appends the spans of a mask frame to `values` and `lengths` (a copy of
/// the pixel above as [`COPY_ABOVE`]), after the same checks as
/// [`decode_frame`], so a device can rebuild the pixels with
/// `repeat_interleave` from a few hundred bytes instead of receiving them
/// all. `Ok(false)`, with nothing appended, for codecs that have no span
/// form (the caller decodes those on the host). On error, nothing is
/// appended either.
pub fn append_spans(frame: &EncodedFrame, values: &mut Vec<i16>, lengths: &mut Vec<i64>) -> Result<bool> {
    let kind = FrameKind::of(frame)?;
    let pixels = checked_frame_bytes(frame.height, frame.width, frame.channels)?;
    if kind != FrameKind::Mask(MaskCodec::Segv1) {
        return Ok(false);
    }
    let (v0, l0) = (values.len(), lengths.len());
    let walked = crate::segv1::for_each_span(&frame.data, frame.width as usize, frame.num_classes, pixels, |span| {
        let (v, len) = match span {
            crate::segv1::Span::Copy(len) => (COPY_ABOVE, len),
            crate::segv1::Span::Run(v, len) => (i16::from(v), len),
        };
        values.push(v);
        lengths.push(len as i64);
    });
    if let Err(e) = walked {
        values.truncate(v0);
        lengths.truncate(l0);
        return Err(e);
    }
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_round_trip_and_header_checks() {
        let shape = MaskShape::new(4, 8);
        let mask: Vec<u8> = (0..32).map(|i| (i / 5 % 13) as u8).collect();
        for codec in MaskCodec::ALL {
            let f = encode_mask(codec, &mask, shape, 13).expect("encode");
            let mut out = vec![0; 32];
            assert_eq!(decode_frame(&f, &mut out).expect("decode"), FrameKind::Mask(codec));
            assert_eq!(out, mask);
            let mut wrong = f.clone();
            wrong.height = 5;
            assert!(decode_frame(&wrong, &mut out).is_err(), "{codec:?} shape mismatch");
            let mut absurd = f.clone();
            absurd.height = u32::MAX;
            absurd.width = u32::MAX;
            assert!(matches!(decode_frame(&absurd, &mut out), Err(CodecError::Shape(_))));
        }
        let mut lz4_mask = encode_mask(MaskCodec::Raw, &mask, shape, 13).expect("encode");
        lz4_mask.codec = Codec::Lz4 as i32;
        assert!(matches!(FrameKind::of(&lz4_mask), Err(CodecError::UnsupportedCodec(_))));
        lz4_mask.codec = 99;
        assert!(matches!(FrameKind::of(&lz4_mask), Err(CodecError::UnsupportedCodec(_))));
    }

    #[test]
    fn spans_rebuild_the_mask() {
        // Vertical stripes with a sloped edge: copies of the row above,
        // copies longer than a row, and literal runs.
        let (h, w) = (6usize, 10usize);
        let mask: Vec<u8> = (0..h * w).map(|p| u8::from(p % w >= 3 + p / w / 2) * 4 + u8::from(p / w == 5)).collect();
        let f = encode_mask(MaskCodec::Segv1, &mask, MaskShape::new(h as u32, w as u32), 13).expect("encode");
        let (mut values, mut lengths) = (vec![7], vec![1]);
        assert!(append_spans(&f, &mut values, &mut lengths).expect("spans"));
        assert_eq!((values[0], lengths[0]), (7, 1), "appends after what is there");
        assert!(values.contains(&COPY_ABOVE), "{values:?}");
        // Expand on the host the way the device does: a copy takes the pixel above.
        let mut out = Vec::new();
        for (&v, &l) in values[1..].iter().zip(&lengths[1..]) {
            for _ in 0..l {
                let p = out.len();
                out.push(if v == COPY_ABOVE { if p < w { 0 } else { out[p - w] } } else { v as u8 });
            }
        }
        assert_eq!(out, mask);
        // A damaged frame appends nothing; other codecs have no span form.
        let mut cut = f.clone();
        cut.data = cut.data.slice(..cut.data.len() - 1);
        let n = values.len();
        assert!(append_spans(&cut, &mut values, &mut lengths).is_err());
        assert_eq!((values.len(), lengths.len()), (n, n));
        let raw = encode_mask(MaskCodec::Raw, &mask, MaskShape::new(h as u32, w as u32), 13).expect("encode");
        assert!(!append_spans(&raw, &mut values, &mut lengths).expect("raw"));
        assert_eq!(values.len(), n);
    }
}
