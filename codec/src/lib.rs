//! Observation codecs: how segdoom stores and ships frames.
//!
//! Semantic-segmentation masks are one class id per pixel (13 classes at
//! 144x256 in the thesis, but any shape and up to 256 classes). They compress
//! extremely well because frames are a few large regions. Four mask codecs:
//!
//! | codec | layout | thesis Map 1 size |
//! |---|---|---|
//! | [`MaskCodec::Raw`] | one byte per pixel | 33.3 % of RGB |
//! | [`MaskCodec::Rle`] | thesis RLE: values, starts, lengths arrays | 1.24 % |
//! | [`MaskCodec::Rle4`] | thesis RLE-EX: values packed 4 bits | 1.11 % |
//! | [`MaskCodec::Segv1`] | ours: runs that differ from the row above | see `segdoom codec bench` |
//!
//! RGB frames go [`ImageCodec::Raw`], [`ImageCodec::Lz4`],
//! [`ImageCodec::Lz4Planar`] (channel planes, what rollouts carry) or
//! [`ImageCodec::Png`] (what captures carry: viewers show it as it is).
//!
//! Every decoder validates its input against the declared shape and class
//! count and returns a [`CodecError`]; none panics on bad bytes, and none
//! allocates more than the frame: they write into a caller-provided buffer
//! of exactly the frame's size (reading `lz4-planar` interleaved, or the
//! interleaved codecs as planes, takes one more buffer of that size; `png`
//! lets its decoder allocate at most max(4 frames, 1 MiB), plus inflate and
//! row buffers of ~200 KiB), so a hostile header cannot make us allocate
//! more than that.
//!
//! # Layout
//! - [`rle`]: the thesis layouts (`rle`, `rle4`) and the run extraction that
//!   matches the thesis' numpy `rle()` exactly.
//! - [`segv1`]: the default mask codec.
//! - [`image`]: RGB codecs.
//! - [`frame`]: `EncodedFrame` (the wire message) to and from pixels.
//! - [`check`]: whole `RolloutChunk`s from the bus checked against the run.

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod check;
pub mod frame;
pub mod image;
mod image_png;
pub mod rle;
pub mod segv1;
mod varint;

pub use frame::{COPY_ABOVE, FrameKind, append_spans, decode_frame, decode_frame_planes, encode_image, encode_mask};
pub use image::ImageCodec;

/// Largest frame a decoder accepts, in bytes (64 MiB: a 4096x4096 RGB image is
/// 48 MiB). Anything larger is a corrupt or hostile header.
pub const MAX_FRAME_BYTES: usize = 64 << 20;

/// The thesis' class count (DESIGN.md section 5).
pub const THESIS_NUM_CLASSES: u32 = 13;

/// A codec failure. Decoders never panic: every malformed input is one of these.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    /// The input ended in the middle of a field.
    #[error("{codec}: data truncated at byte {offset} of {len}")]
    Truncated {
        /// Codec name.
        codec: &'static str,
        /// Where reading stopped.
        offset: usize,
        /// Bytes available.
        len: usize,
    },
    /// The runs do not cover the frame exactly.
    #[error("{codec}: runs cover {covered} pixels, the frame has {expected}")]
    RunsDoNotSum {
        /// Codec name.
        codec: &'static str,
        /// Pixels the runs claim (saturating).
        covered: u64,
        /// Pixels in the declared shape.
        expected: u64,
    },
    /// A run's start disagrees with the lengths before it.
    #[error("{codec}: run {index} starts at {start}, the runs before it end at {expected}")]
    BadStart {
        /// Codec name.
        codec: &'static str,
        /// Run index.
        index: usize,
        /// Declared start.
        start: u64,
        /// Where the previous runs end.
        expected: u64,
    },
    /// A zero-length run (never produced by an encoder).
    #[error("{codec}: run {index} has length 0")]
    EmptyRun {
        /// Codec name.
        codec: &'static str,
        /// Run index.
        index: usize,
    },
    /// A class id at or above the declared class count.
    #[error("{codec}: class id {id} out of range (frame declares {num_classes} classes)")]
    ClassOutOfRange {
        /// Codec name.
        codec: &'static str,
        /// The offending id.
        id: u32,
        /// Declared class count.
        num_classes: u32,
    },
    /// The data length cannot belong to the declared shape.
    #[error("{codec}: {len} bytes do not fit a {height}x{width}x{channels} frame: {why}")]
    BadLength {
        /// Codec name.
        codec: &'static str,
        /// Bytes given.
        len: usize,
        /// Declared height.
        height: u32,
        /// Declared width.
        width: u32,
        /// Declared channels.
        channels: u32,
        /// What is wrong.
        why: &'static str,
    },
    /// Bytes left after the frame was complete.
    #[error("{codec}: {extra} trailing bytes after a complete frame")]
    TrailingBytes {
        /// Codec name.
        codec: &'static str,
        /// Unused bytes.
        extra: usize,
    },
    /// The declared shape is empty, absurd or does not match the output buffer.
    #[error("bad shape: {0}")]
    Shape(String),
    /// The class count does not fit the codec.
    #[error("{codec}: {num_classes} classes unsupported ({why})")]
    Classes {
        /// Codec name.
        codec: &'static str,
        /// Declared class count.
        num_classes: u32,
        /// What is wrong.
        why: &'static str,
    },
    /// The frame names a codec this build does not know or that does not fit
    /// the frame kind.
    #[error("unsupported codec {0}")]
    UnsupportedCodec(String),
    /// LZ4 reported corrupt data.
    #[error("lz4: {0}")]
    Lz4(String),
    /// A PNG that is corrupt or not the declared frame.
    #[error("png: {0}")]
    Png(String),
}

/// Result alias for this crate.
pub type Result<T, E = CodecError> = std::result::Result<T, E>;

/// Height and width of a mask (one byte per pixel).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MaskShape {
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
}

impl MaskShape {
    /// The thesis resolution, 144x256.
    pub const THESIS: Self = Self { height: 144, width: 256 };

    /// Builds a shape.
    pub const fn new(height: u32, width: u32) -> Self {
        Self { height, width }
    }

    /// Pixels in the mask, after checking the shape is non-empty and below
    /// [`MAX_FRAME_BYTES`].
    pub fn pixels(self) -> Result<usize> {
        checked_frame_bytes(self.height, self.width, 1)
    }
}

/// `height * width * channels` if non-zero and at most [`MAX_FRAME_BYTES`].
pub fn checked_frame_bytes(height: u32, width: u32, channels: u32) -> Result<usize> {
    // u128: three u32 factors can overflow u64, and a wrapped product would
    // let an absurd header through.
    let n = u128::from(height) * u128::from(width) * u128::from(channels);
    if n == 0 {
        return Err(CodecError::Shape(format!("{height}x{width}x{channels} is empty")));
    }
    if n > MAX_FRAME_BYTES as u128 {
        return Err(CodecError::Shape(format!(
            "{height}x{width}x{channels} is {n} bytes, above the {MAX_FRAME_BYTES}-byte limit"
        )));
    }
    Ok(n as usize)
}

/// The mask codecs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MaskCodec {
    /// One byte per pixel.
    Raw,
    /// The thesis RLE (three arrays).
    Rle,
    /// The thesis RLE-EX (values packed 4 bits).
    Rle4,
    /// segdoom's default: runs that differ from the row above.
    Segv1,
}

impl MaskCodec {
    /// All mask codecs, in the order benchmarks print them.
    pub const ALL: [MaskCodec; 4] = [Self::Raw, Self::Rle, Self::Rle4, Self::Segv1];

    /// The default for SS observations.
    pub const DEFAULT: MaskCodec = Self::Segv1;

    /// Short name, as used in configs and tables.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Raw => "raw",
            Self::Rle => "rle",
            Self::Rle4 => "rle4",
            Self::Segv1 => "segv1",
        }
    }

    /// Parses [`MaskCodec::name`].
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.name() == name)
    }

    /// Appends the encoding of `mask` to `out`. Checks the shape and that every
    /// id is below `num_classes`.
    pub fn encode(self, mask: &[u8], shape: MaskShape, num_classes: u32, out: &mut Vec<u8>) -> Result<()> {
        let n = shape.pixels()?;
        if mask.len() != n {
            return Err(CodecError::Shape(format!(
                "mask has {} bytes, {}x{} needs {n}",
                mask.len(),
                shape.height,
                shape.width
            )));
        }
        check_classes(self.name(), num_classes)?;
        let name = self.name();
        match self {
            Self::Raw => {
                check_ids(name, mask, num_classes)?;
                out.extend_from_slice(mask);
            }
            Self::Rle => {
                check_ids(name, mask, num_classes)?;
                rle::encode(mask, out);
            }
            Self::Rle4 => {
                check_ids(name, mask, num_classes)?;
                rle::encode4(mask, num_classes, out)?;
            }
            // segv1 checks ids as it goes: every pixel is either a copy of an
            // already checked pixel above it or part of a literal run.
            Self::Segv1 => segv1::encode(mask, shape.width as usize, num_classes, out)?,
        }
        Ok(())
    }

    /// Decodes `data` into `out`, which must hold exactly `height * width` bytes.
    pub fn decode(self, data: &[u8], shape: MaskShape, num_classes: u32, out: &mut [u8]) -> Result<()> {
        let n = shape.pixels()?;
        if out.len() != n {
            return Err(CodecError::Shape(format!(
                "output buffer has {} bytes, {}x{} needs {n}",
                out.len(),
                shape.height,
                shape.width
            )));
        }
        check_classes(self.name(), num_classes)?;
        match self {
            Self::Raw => {
                if data.len() != n {
                    return Err(CodecError::BadLength {
                        codec: "raw",
                        len: data.len(),
                        height: shape.height,
                        width: shape.width,
                        channels: 1,
                        why: "raw masks hold one byte per pixel",
                    });
                }
                check_ids("raw", data, num_classes)?;
                out.copy_from_slice(data);
                Ok(())
            }
            Self::Rle => rle::decode(data, shape, num_classes, out),
            Self::Rle4 => rle::decode4(data, shape, num_classes, out),
            Self::Segv1 => segv1::decode(data, shape.width as usize, num_classes, out),
        }
    }
}

/// Fails on the first id at or above `num_classes`. The common case (all
/// valid) is one vectorised max over the frame.
fn check_ids(codec: &'static str, ids: &[u8], num_classes: u32) -> Result<()> {
    let max = ids.iter().fold(0u8, |a, &b| a.max(b));
    if u32::from(max) < num_classes {
        return Ok(());
    }
    let id = ids.iter().copied().find(|&v| u32::from(v) >= num_classes).unwrap_or(max);
    Err(CodecError::ClassOutOfRange { codec, id: id.into(), num_classes })
}

fn check_classes(codec: &'static str, num_classes: u32) -> Result<()> {
    if num_classes == 0 || num_classes > 256 {
        return Err(CodecError::Classes { codec, num_classes, why: "masks hold 1 to 256 classes" });
    }
    Ok(())
}
