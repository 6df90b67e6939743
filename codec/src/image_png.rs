//! The `png` image codec: a standard PNG file, so a viewer (Foxglove's
//! `CompressedImage`, a browser) shows the frame as it is, with no decoding
//! of ours.
//!
//! Doom's software renderer draws every frame from one 256-colour palette
//! (Map 1 frames at 256x144 hold 75 colours at the median and 149 at most,
//! counted over 300 frames of random play), so a frame is written as an
//! 8-bit indexed PNG of its own colours: a third of the RGB bytes before
//! deflate even starts. On 300 Map 1 frames it is 9.7 % of the raw bytes
//! against `lz4-planar`'s 22.4 %, made 1.56x faster and read about as fast
//! interleaved (`segdoom bench codec` gives the figures), and lossless. A frame with more than 256 colours (another renderer, or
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
    // Text and colour profiles are nothing a frame needs: skipped, not kept.
    dec.set_ignore_text_chunk(true);
    dec.set_ignore_iccp_chunk(true);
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

/// Whether `data` is a whole 8-bit RGB or indexed PNG of `width x height`,
/// without inflating it: the signature, an IHDR of that size, every chunk's
/// length and checksum, a palette before the pixels of an indexed one, no
/// transparency (which [`decode`] refuses for RGB), and an IEND with nothing
/// after it. About a
/// microsecond for a Map 1 frame, where decoding takes ~80: what lets the
/// recorder pass a capture's PNG to viewers as it is and still refuse a
/// damaged or cut one. (A file an encoder deflated wrongly and checksummed
/// anyway would pass; decoding it is then the reader's check.)
pub(crate) fn whole_rgb_png(data: &[u8], width: u32, height: u32) -> bool {
    const SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
    let be = |b: &[u8]| b.try_into().ok().map(u32::from_be_bytes);
    let Some(mut rest) = data.strip_prefix(SIGNATURE) else { return false };
    let (mut first, mut indexed, mut palette) = (true, false, false);
    while rest.len() >= 12 {
        let Some(len) = be(&rest[..4]).and_then(|l| usize::try_from(l).ok()) else { return false };
        if rest.len() - 12 < len {
            return false;
        }
        let (kind, body) = (&rest[4..8], &rest[8..8 + len]);
        if be(&rest[8 + len..12 + len]) != Some(crc32fast::hash(&rest[4..8 + len])) {
            return false;
        }
        if first {
            // IHDR: width, height, bit depth 8, colour type 2 (RGB) or 3
            // (indexed), deflate, filter 0, interlace 0 or 1.
            if kind != b"IHDR" || len != 13 || be(&body[..4]) != Some(width) || be(&body[4..8]) != Some(height) {
                return false;
            }
            if body[8] != 8 || !matches!(body[9], 2 | 3) || body[10] != 0 || body[11] != 0 || body[12] > 1 {
                return false;
            }
            (first, indexed) = (false, body[9] == 3);
        }
        match kind {
            b"PLTE" => palette = true,
            b"IDAT" if indexed && !palette => return false,
            b"tRNS" => return false,
            _ => {}
        }
        rest = &rest[12 + len..];
        if kind == b"IEND" {
            return rest.is_empty();
        }
    }
    false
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

    /// `n` distinct colours, each on its own pixel, then repeated.
    fn distinct_colours(n: usize, pixels: usize) -> Vec<u8> {
        (0..pixels).flat_map(|i| [(i % n) as u8, ((i % n) >> 8) as u8, 7]).collect()
    }

    #[test]
    fn exactly_256_colours_are_indexed_and_257_are_not() {
        for (n, ty) in [(256, png::ColorType::Indexed), (257, png::ColorType::Rgb)] {
            let img = distinct_colours(n, 20 * 30);
            let mut enc = Vec::new();
            encode(&img, 20, 30, 3, &mut enc).unwrap();
            assert_eq!(colour_type_of(&enc), ty, "{n} colours");
            let mut out = vec![0; img.len()];
            decode(&enc, 20, 30, 3, &mut out).unwrap();
            assert_eq!(out, img, "{n} colours");
        }
    }

    fn png_with(
        width: u32,
        height: u32,
        set: impl FnOnce(&mut png::Encoder<'_, &mut Vec<u8>>),
        data: &[u8],
    ) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, width, height);
            set(&mut enc);
            let mut w = enc.write_header().unwrap();
            w.write_image_data(data).unwrap();
        }
        out
    }

    /// Files no encoder of ours makes but a hostile peer could: each is
    /// refused for an RGB frame, or (interlaced) read correctly.
    #[test]
    fn hostile_pngs_are_refused_or_read_right() {
        let (w, h) = (4u32, 3u32);
        let mut out = vec![0; 36];
        let rgb16 = png_with(
            w,
            h,
            |e| {
                e.set_color(png::ColorType::Rgb);
                e.set_depth(png::BitDepth::Sixteen);
            },
            &[9; 72],
        );
        assert!(matches!(decode(&rgb16, h, w, 3, &mut out), Err(CodecError::Png(_))), "16-bit");
        let palette_alpha = png_with(
            w,
            h,
            |e| {
                e.set_color(png::ColorType::Indexed);
                e.set_depth(png::BitDepth::Eight);
                e.set_palette(vec![1, 2, 3, 4, 5, 6]);
                e.set_trns(vec![0, 255]);
            },
            &[0, 1, 0, 1, 1, 0, 1, 0, 0, 0, 1, 1],
        );
        assert!(
            matches!(decode(&palette_alpha, h, w, 3, &mut out), Err(CodecError::Png(_))),
            "palette with alpha is RGBA"
        );
        let rgba = png_with(
            w,
            h,
            |e| {
                e.set_color(png::ColorType::Rgba);
                e.set_depth(png::BitDepth::Eight);
            },
            &[5; 48],
        );
        assert!(decode(&rgba, h, w, 3, &mut out).is_err(), "RGBA for an RGB frame");
        let gray4 = png_with(
            w,
            h,
            |e| {
                e.set_color(png::ColorType::Grayscale);
                e.set_depth(png::BitDepth::Four);
            },
            &[0x12, 0x34, 0x56, 0x78, 0x9a, 0xbc],
        );
        assert!(decode(&gray4, h, w, 3, &mut out).is_err(), "gray for an RGB frame");
        let mut gray = vec![0; 12];
        decode(&gray4, h, w, 1, &mut gray).unwrap();
        assert_eq!(gray.len(), 12, "4-bit gray expands to one byte per pixel");
        for f in [&rgb16, &palette_alpha, &rgba, &gray4] {
            assert!(!whole_rgb_png(f, w, h), "not an 8-bit RGB or indexed PNG");
        }
    }

    #[test]
    fn whole_rgb_png_checks_structure_and_checksums_only() {
        let img = few_colours(12, 16, 9);
        let mut enc = Vec::new();
        encode(&img, 12, 16, 3, &mut enc).unwrap();
        assert!(whole_rgb_png(&enc, 16, 12));
        assert!(!whole_rgb_png(&enc, 12, 16), "sizes swapped");
        for cut in [1, 12, enc.len() / 2, enc.len() - 8, enc.len() - 33] {
            assert!(!whole_rgb_png(&enc[..enc.len() - cut], 16, 12), "cut by {cut}");
        }
        let mut tail = enc.clone();
        tail.push(0);
        assert!(!whole_rgb_png(&tail, 16, 12), "a byte after IEND");
        // The palette chunk taken out whole (its checksum goes with it).
        let at = enc.windows(4).position(|w| w == b"PLTE").unwrap() - 4;
        let len = u32::from_be_bytes(enc[at..at + 4].try_into().unwrap()) as usize;
        let no_palette = [&enc[..at], &enc[at + 12 + len..]].concat();
        assert!(!whole_rgb_png(&no_palette, 16, 12), "indexed pixels without a palette");
        assert!(decode(&no_palette, 12, 16, 3, &mut vec![0; img.len()]).is_err());
        for at in [8, 20, 40, enc.len() - 20] {
            let mut flipped = enc.clone();
            flipped[at] ^= 0x10;
            assert!(!whole_rgb_png(&flipped, 16, 12), "a bit flipped at {at}");
        }
        let noisy: Vec<u8> = (0..12 * 16 * 3).map(|i: u32| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
        let mut rgb = Vec::new();
        encode(&noisy, 12, 16, 3, &mut rgb).unwrap();
        assert!(whole_rgb_png(&rgb, 16, 12), "an RGB PNG is fine too");
        assert!(!whole_rgb_png(b"", 16, 12) && !whole_rgb_png(&enc[..8], 16, 12));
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
