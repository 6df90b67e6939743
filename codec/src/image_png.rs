//! The `png` image codec: a standard PNG file, so a viewer (Foxglove's
//! `CompressedImage`, a browser) shows the frame as it is, with no decoding
//! of ours.
//!
//! Doom's software renderer draws every frame from one 256-colour palette
//! (Map 1 frames at 256x144 hold 75 colours at the median and 149 at most,
//! counted over 300 frames of random play), so a frame is written as an
//! 8-bit indexed PNG of its own colours: a third of the RGB bytes before
//! deflate even starts. On those frames it is ~2x faster to make than
//! `lz4-planar` and ~3x smaller (`segdoom bench codec` gives the figures),
//! and lossless. A frame with more than 256 colours (another renderer, or
//! not Doom) goes into an RGB PNG, also lossless, only larger and slower.

use std::io::Cursor;

use crate::{CodecError, Result};

/// Colour-to-index lookups cached per frame: a direct-mapped table far
/// larger than the 256 colours an indexed frame can have, so collisions are
/// rare and a miss costs one search of the palette.
const SLOTS: usize = 4096;

/// Marks a slot's key as used (colours are 24 bits).
const USED: u32 = 1 << 24;

/// `pixels` (H x W x 3) as palette indices into `indices` and their colours
/// into `palette` (RGB triples, at most 256); `None` if the frame has more
/// than 256 colours.
fn index_colours(pixels: &[u8], indices: &mut [u8], palette: &mut Vec<u8>) -> Option<()> {
    let mut keys = [0u32; SLOTS];
    let mut values = [0u8; SLOTS];
    let mut colours: Vec<u32> = Vec::with_capacity(256);
    palette.clear();
    for (px, out) in pixels.chunks_exact(3).zip(indices.iter_mut()) {
        let c = u32::from(px[0]) << 16 | u32::from(px[1]) << 8 | u32::from(px[2]) | USED;
        // Fibonacci hashing: the top 12 bits of the product.
        let slot = (c.wrapping_mul(0x9E37_79B1) >> 20) as usize % SLOTS;
        if keys[slot] == c {
            *out = values[slot];
            continue;
        }
        let i = match colours.iter().position(|&k| k == c) {
            Some(i) => i,
            None if colours.len() == 256 => return None,
            None => {
                colours.push(c);
                palette.extend_from_slice(px);
                colours.len() - 1
            }
        };
        // `colours` never holds more than 256 entries, so `i` fits a byte.
        let i = i as u8;
        (keys[slot], values[slot]) = (c, i);
        *out = i;
    }
    Some(())
}

fn png_err(e: impl std::fmt::Display) -> CodecError {
    CodecError::Png(e.to_string())
}

/// The PNG colour type of `channels` interleaved 8-bit channels.
fn colour_type(channels: u32) -> Result<png::ColorType> {
    Ok(match channels {
        1 => png::ColorType::Grayscale,
        2 => png::ColorType::GrayscaleAlpha,
        3 => png::ColorType::Rgb,
        4 => png::ColorType::Rgba,
        c => return Err(CodecError::Shape(format!("png images have 1 to 4 channels, not {c}"))),
    })
}

/// Appends the PNG of `pixels` (H x W x C, already checked against the shape).
pub(crate) fn encode(pixels: &[u8], height: u32, width: u32, channels: u32, out: &mut Vec<u8>) -> Result<()> {
    let colour = colour_type(channels)?;
    let mut indices = Vec::new();
    let mut palette = Vec::new();
    let indexed = channels == 3 && {
        indices.resize(pixels.len() / 3, 0);
        index_colours(pixels, &mut indices, &mut palette).is_some()
    };
    let mut enc = png::Encoder::new(&mut *out, width, height);
    enc.set_depth(png::BitDepth::Eight);
    if indexed {
        enc.set_color(png::ColorType::Indexed);
        enc.set_palette(palette);
        // fdeflate's fast mode with the row above as predictor: on Doom
        // frames as small as the adaptive filter's within 10 % and ~20 %
        // faster to make (measured on Map 1 frames).
        enc.set_deflate_compression(png::DeflateCompression::FdeflateUltraFast);
        enc.set_filter(png::Filter::Up);
    } else {
        enc.set_color(colour);
        enc.set_compression(png::Compression::Fast);
    }
    let mut w = enc.write_header().map_err(png_err)?;
    w.write_image_data(if indexed { &indices } else { pixels }).map_err(png_err)?;
    w.finish().map_err(png_err)
}

/// Decodes a PNG that must be exactly `height x width` with `channels`
/// 8-bit channels (after expanding a palette) into `out` (already checked
/// to be the frame's size). The decoder may allocate no more than a few
/// times the frame for its rows and inflate state.
pub(crate) fn decode(data: &[u8], height: u32, width: u32, channels: u32, out: &mut [u8]) -> Result<()> {
    let want = colour_type(channels)?;
    let limits = png::Limits { bytes: (4 * out.len()).max(1 << 20) };
    let mut input = Cursor::new(data);
    let mut dec = png::Decoder::new_with_limits(&mut input, limits);
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec.read_info().map_err(png_err)?;
    let (w, h) = (reader.info().width, reader.info().height);
    if (w, h) != (width, height) {
        return Err(CodecError::Shape(format!("png is {h}x{w}, the frame declares {height}x{width}")));
    }
    let (got, depth) = reader.output_color_type();
    if got != want || depth != png::BitDepth::Eight {
        return Err(CodecError::Png(format!(
            "png decodes to {got:?} at {depth:?}, the frame declares {channels} 8-bit channels"
        )));
    }
    if reader.output_buffer_size() != Some(out.len()) {
        return Err(CodecError::Png("png decodes to a size other than the frame's".into()));
    }
    reader.next_frame(out).map_err(png_err)?;
    // Through IEND: a file cut short is an error even after its pixels.
    reader.finish().map_err(png_err)?;
    drop(reader);
    let extra = data.len().saturating_sub(usize::try_from(input.position()).unwrap_or(usize::MAX));
    if extra > 0 {
        return Err(CodecError::TrailingBytes { codec: "png", extra });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A Doom-like frame: textured bands of few colours.
    fn few_colours(h: usize, w: usize, colours: usize) -> Vec<u8> {
        (0..h * w)
            .flat_map(|i| {
                let k = ((i / w) * 7 + (i % w) / 3) % colours;
                [(k * 53 % 256) as u8, (k * 97 % 256) as u8, (k * 11 / 3 % 256) as u8]
            })
            .collect()
    }

    fn colour_type_of(png: &[u8]) -> png::ColorType {
        png::Decoder::new(Cursor::new(png)).read_info().unwrap().info().color_type
    }

    #[test]
    fn frames_of_up_to_256_colours_are_indexed_and_lossless() {
        for colours in [1, 2, 75, 256] {
            let img = few_colours(24, 40, colours);
            let mut enc = Vec::new();
            encode(&img, 24, 40, 3, &mut enc).unwrap();
            assert_eq!(colour_type_of(&enc), png::ColorType::Indexed, "{colours} colours");
            let mut out = vec![0; img.len()];
            decode(&enc, 24, 40, 3, &mut out).unwrap();
            assert_eq!(out, img, "{colours} colours");
        }
    }

    #[test]
    fn more_colours_go_rgb_and_other_channel_counts_their_own_type() {
        let (h, w) = (20u32, 30u32);
        let noisy: Vec<u8> = (0..h * w * 3).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
        let mut enc = Vec::new();
        encode(&noisy, h, w, 3, &mut enc).unwrap();
        assert_eq!(colour_type_of(&enc), png::ColorType::Rgb);
        let mut out = vec![0; noisy.len()];
        decode(&enc, h, w, 3, &mut out).unwrap();
        assert_eq!(out, noisy);
        for (channels, ty) in
            [(1, png::ColorType::Grayscale), (2, png::ColorType::GrayscaleAlpha), (4, png::ColorType::Rgba)]
        {
            let img: Vec<u8> = noisy.iter().copied().cycle().take((h * w * channels) as usize).collect();
            let mut enc = Vec::new();
            encode(&img, h, w, channels, &mut enc).unwrap();
            assert_eq!(colour_type_of(&enc), ty);
            let mut out = vec![0; img.len()];
            decode(&enc, h, w, channels, &mut out).unwrap();
            assert_eq!(out, img);
        }
        assert!(matches!(encode(&[0; 5 * 6], 1, 6, 5, &mut Vec::new()), Err(CodecError::Shape(_))));
    }

    #[test]
    fn a_png_of_another_shape_or_type_is_refused() {
        let img = few_colours(8, 10, 5);
        let mut enc = Vec::new();
        encode(&img, 8, 10, 3, &mut enc).unwrap();
        let mut out = vec![0; img.len()];
        assert!(matches!(decode(&enc, 10, 8, 3, &mut out), Err(CodecError::Shape(_))), "swapped shape");
        let mut gray = vec![0; 80];
        assert!(matches!(decode(&enc, 8, 10, 1, &mut gray), Err(CodecError::Png(_))), "RGB read as gray");
        assert!(decode(&enc[..enc.len() - 20], 8, 10, 3, &mut out).is_err(), "cut short");
        assert!(decode(b"not a png", 8, 10, 3, &mut out).is_err());
        for cut in [1, 4, 12] {
            assert!(decode(&enc[..enc.len() - cut], 8, 10, 3, &mut out).is_err(), "IEND cut by {cut}");
        }
        let mut longer = enc.clone();
        longer.extend_from_slice(b"tail");
        assert_eq!(decode(&longer, 8, 10, 3, &mut out), Err(CodecError::TrailingBytes { codec: "png", extra: 4 }));
        decode(&enc, 8, 10, 3, &mut out).unwrap();
        assert_eq!(out, img);
    }
}
