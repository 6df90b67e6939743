//! RGB frame codecs: `raw` (H x W x 3 bytes), `lz4` (an LZ4 block of the
//! raw bytes, no size prefix: the size follows from the declared shape),
//! `lz4-planar` (an LZ4 block of the channel planes, C x H x W) and `png` (a
//! PNG file, 8-bit indexed when the frame has at most 256 colours, as Doom's
//! are: what captures carry, so viewers show them as they are).
//!
//! LZ4 is the fast general-purpose choice: RGB frames of Doom barely compress
//! with anything cheap (the thesis' "RGB (RLE)" was 150 % of raw), so the codec
//! must at least not cost time; `segdoom codec bench` reports all three.
//! Planes are what a network reads (channels first), and on Map 1 frames
//! they decompress in ~0.6x the time of interleaved bytes at the same size
//! (LZ4 finds longer matches within one channel), so rollouts ship them.

use crate::{CodecError, Result, checked_frame_bytes};

/// The image codecs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ImageCodec {
    /// Interleaved bytes, row-major, channels last.
    Raw,
    /// LZ4 block of the raw bytes.
    Lz4,
    /// LZ4 block of the channel planes: all of channel 0 (row-major), then
    /// channel 1, ...
    Lz4Planar,
    /// A PNG file: an 8-bit palette of the frame's own colours when it has
    /// at most 256 (every Doom frame), else 8-bit channels.
    Png,
}

impl ImageCodec {
    /// All image codecs.
    pub const ALL: [ImageCodec; 4] = [Self::Raw, Self::Lz4, Self::Lz4Planar, Self::Png];

    /// Short name, as used in configs and tables.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Raw => "raw",
            Self::Lz4 => "lz4",
            Self::Lz4Planar => "lz4-planar",
            Self::Png => "png",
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
            Self::Lz4 => lz4_append(pixels, out)?,
            Self::Lz4Planar => {
                let mut planes = vec![0; n];
                to_planes(pixels, channels as usize, &mut planes);
                lz4_append(&planes, out)?;
            }
            Self::Png => crate::image_png::encode(pixels, height, width, channels, out)?,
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
            Self::Lz4 => lz4_exact(self, data, (height, width, channels), out)?,
            Self::Lz4Planar => {
                let mut planes = vec![0; n];
                lz4_exact(self, data, (height, width, channels), &mut planes)?;
                from_planes(&planes, channels as usize, out);
            }
            Self::Png => crate::image_png::decode(data, height, width, channels, out)?,
        }
        Ok(())
    }

    /// Decodes into `out` as channel planes (C x H x W, exactly `height *
    /// width * channels` bytes): straight from `lz4-planar`, through
    /// `scratch` (resized to the frame) for the interleaved codecs.
    pub fn decode_planes(
        self,
        data: &[u8],
        height: u32,
        width: u32,
        channels: u32,
        out: &mut [u8],
        scratch: &mut Vec<u8>,
    ) -> Result<()> {
        let n = checked_frame_bytes(height, width, channels)?;
        if out.len() != n {
            return Err(CodecError::Shape(format!(
                "output buffer has {} bytes, {height}x{width}x{channels} needs {n}",
                out.len()
            )));
        }
        if self == Self::Lz4Planar {
            return lz4_exact(self, data, (height, width, channels), out);
        }
        scratch.resize(n, 0);
        self.decode(data, height, width, channels, scratch)?;
        to_planes(scratch, channels as usize, out);
        Ok(())
    }
}

/// Whether `data` is a whole 8-bit RGB or indexed PNG of `width x height`
/// by its structure and chunk checksums, without decoding it (~1 us against
/// ~80 for a decode): for passing a `png` frame to a viewer as it is.
pub fn png_is_whole(data: &[u8], width: u32, height: u32) -> bool {
    crate::image_png::whole_rgb_png(data, width, height)
}

/// Appends the LZ4 block of `bytes`.
fn lz4_append(bytes: &[u8], out: &mut Vec<u8>) -> Result<()> {
    let start = out.len();
    out.resize(start + lz4_flex::block::get_maximum_output_size(bytes.len()), 0);
    let written =
        lz4_flex::block::compress_into(bytes, &mut out[start..]).map_err(|e| CodecError::Lz4(e.to_string()))?;
    out.truncate(start + written);
    Ok(())
}

/// Decompresses an LZ4 block that must fill `out` exactly.
fn lz4_exact(codec: ImageCodec, data: &[u8], (height, width, channels): (u32, u32, u32), out: &mut [u8]) -> Result<()> {
    let written = lz4_flex::block::decompress_into(data, out).map_err(|e| CodecError::Lz4(e.to_string()))?;
    if written != out.len() {
        return Err(CodecError::BadLength {
            codec: codec.name(),
            len: data.len(),
            height,
            width,
            channels,
            why: "decompresses to fewer bytes than the frame",
        });
    }
    Ok(())
}

/// Interleaved pixels (H x W x C) to channel planes; `planes` is as long as `pixels`.
fn to_planes(pixels: &[u8], channels: usize, planes: &mut [u8]) {
    let plane = pixels.len() / channels.max(1);
    if channels == 3 {
        let (r, rest) = planes.split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        for (((px, r), g), b) in pixels.chunks_exact(3).zip(r).zip(g).zip(b) {
            (*r, *g, *b) = (px[0], px[1], px[2]);
        }
        return;
    }
    for (i, px) in pixels.chunks_exact(channels.max(1)).enumerate() {
        for (c, &v) in px.iter().enumerate() {
            planes[c * plane + i] = v;
        }
    }
}

/// Channel planes back to interleaved pixels; `pixels` is as long as `planes`.
fn from_planes(planes: &[u8], channels: usize, pixels: &mut [u8]) {
    let plane = planes.len() / channels.max(1);
    if channels == 3 {
        let (r, rest) = planes.split_at(plane);
        let (g, b) = rest.split_at(plane);
        for (((px, &r), &g), &b) in pixels.chunks_exact_mut(3).zip(r).zip(g).zip(b) {
            px.copy_from_slice(&[r, g, b]);
        }
        return;
    }
    for (i, px) in pixels.chunks_exact_mut(channels.max(1)).enumerate() {
        for (c, v) in px.iter_mut().enumerate() {
            *v = planes[c * plane + i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every codec gives the pixels back interleaved and as planes, and
    /// `lz4-planar` holds the planes (an LZ4 block of them, checked with
    /// lz4_flex's own decoder).
    #[test]
    fn planes_and_pixels_from_every_codec() {
        let (h, w) = (5u32, 7u32);
        let img: Vec<u8> = (0..h * w * 3).map(|i| (i * 37 % 251) as u8).collect();
        let planes: Vec<u8> = (0..3).flat_map(|c| img.iter().skip(c).step_by(3).copied()).collect();
        assert_eq!(planes[..5], [img[0], img[3], img[6], img[9], img[12]]);
        for codec in ImageCodec::ALL {
            let mut enc = Vec::new();
            codec.encode(&img, h, w, 3, &mut enc).unwrap();
            let mut out = vec![0; img.len()];
            codec.decode(&enc, h, w, 3, &mut out).unwrap();
            assert_eq!(out, img, "{codec:?}");
            let mut scratch = Vec::new();
            codec.decode_planes(&enc, h, w, 3, &mut out, &mut scratch).unwrap();
            assert_eq!(out, planes, "{codec:?} planes");
            if codec == ImageCodec::Lz4Planar {
                assert_eq!(lz4_flex::block::decompress(&enc, planes.len()).unwrap(), planes);
                assert!(scratch.is_empty(), "planes decode in place");
            }
            for cut in [0, enc.len() / 2, enc.len() - 1] {
                assert!(codec.decode(&enc[..cut], h, w, 3, &mut out).is_err(), "{codec:?} cut {cut}");
                assert!(codec.decode_planes(&enc[..cut], h, w, 3, &mut out, &mut scratch).is_err(), "{codec:?}");
            }
            assert!(codec.decode_planes(&enc, h, w, 3, &mut out[1..], &mut scratch).is_err(), "{codec:?} size");
        }
        // Other channel counts too (a 2-channel image).
        let two: Vec<u8> = (0..2 * 6).map(|i| i as u8).collect();
        let mut enc = Vec::new();
        ImageCodec::Lz4Planar.encode(&two, 2, 3, 2, &mut enc).unwrap();
        assert_eq!(lz4_flex::block::decompress(&enc, 12).unwrap(), [0, 2, 4, 6, 8, 10, 1, 3, 5, 7, 9, 11]);
        let mut out = vec![0; 12];
        ImageCodec::Lz4Planar.decode(&enc, 2, 3, 2, &mut out).unwrap();
        assert_eq!(out, two);
    }
}
