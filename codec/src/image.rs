//! RGB frame codecs: `raw` (H x W x 3 bytes) and `lz4` (an LZ4 block of the
//! raw bytes, no size prefix: the size follows from the declared shape).
//!
//! LZ4 is the fast general-purpose choice: RGB frames of Doom barely compress
//! with anything cheap (the thesis' "RGB (RLE)" was 150 % of raw), so the codec
//! must at least not cost time; `segdoom codec bench` reports both.

use crate::{CodecError, Result, checked_frame_bytes};

/// The image codecs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ImageCodec {
    /// Interleaved bytes, row-major, channels last.
    Raw,
    /// LZ4 block of the raw bytes.
    Lz4,
}

impl ImageCodec {
    /// All image codecs.
    pub const ALL: [ImageCodec; 2] = [Self::Raw, Self::Lz4];

    /// Short name, as used in configs and tables.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Raw => "raw",
            Self::Lz4 => "lz4",
        }
    }

    /// Parses [`ImageCodec::name`].
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.name() == name)
    }

    /// Appends the encoding of `pixels` (`height * width * channels` bytes).
    pub fn encode(self, pixels: &[u8], height: u32, width: u32, channels: u32, out: &mut Vec<u8>) -> Result<()> {
        let n = checked_frame_bytes(height, width, channels)?;
        if pixels.len() != n {
            return Err(CodecError::Shape(format!(
                "image has {} bytes, {height}x{width}x{channels} needs {n}",
                pixels.len()
            )));
        }
        match self {
            Self::Raw => out.extend_from_slice(pixels),
            Self::Lz4 => {
                let start = out.len();
                out.resize(start + lz4_flex::block::get_maximum_output_size(n), 0);
                let written = lz4_flex::block::compress_into(pixels, &mut out[start..])
                    .map_err(|e| CodecError::Lz4(e.to_string()))?;
                out.truncate(start + written);
            }
        }
        Ok(())
    }

    /// Decodes into `out`, which must hold exactly `height * width * channels` bytes.
    pub fn decode(self, data: &[u8], height: u32, width: u32, channels: u32, out: &mut [u8]) -> Result<()> {
        let n = checked_frame_bytes(height, width, channels)?;
        if out.len() != n {
            return Err(CodecError::Shape(format!(
                "output buffer has {} bytes, {height}x{width}x{channels} needs {n}",
                out.len()
            )));
        }
        match self {
            Self::Raw => {
                if data.len() != n {
                    return Err(CodecError::BadLength {
                        codec: "raw",
                        len: data.len(),
                        height,
                        width,
                        channels,
                        why: "raw images hold one byte per channel",
                    });
                }
                out.copy_from_slice(data);
            }
            Self::Lz4 => {
                let written =
                    lz4_flex::block::decompress_into(data, out).map_err(|e| CodecError::Lz4(e.to_string()))?;
                if written != n {
                    return Err(CodecError::BadLength {
                        codec: "lz4",
                        len: data.len(),
                        height,
                        width,
                        channels,
                        why: "decompresses to fewer bytes than the frame",
                    });
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lz4_round_trip_and_corruption() {
        let img: Vec<u8> = (0..48 * 64 * 3).map(|i| (i / 7 % 251) as u8).collect();
        let mut enc = Vec::new();
        ImageCodec::Lz4.encode(&img, 48, 64, 3, &mut enc).expect("encode");
        let mut out = vec![0; img.len()];
        ImageCodec::Lz4.decode(&enc, 48, 64, 3, &mut out).expect("decode");
        assert_eq!(out, img);
        for cut in [0, 1, enc.len() / 2, enc.len() - 1] {
            assert!(ImageCodec::Lz4.decode(&enc[..cut], 48, 64, 3, &mut out).is_err(), "cut {cut}");
        }
    }
}
