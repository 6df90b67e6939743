//! RGB and the SS mask side by side, as an animated GIF.
//!
//! One fixed palette for every frame: the 13 class colours (the mask half
//! maps straight to them) and a 6x6x6 colour cube for the RGB half, so
//! encoding needs no per-frame quantiser and a video of a long episode costs
//! little more than writing it.

use std::io::Write;

use crate::palette::CLASS_COLOURS;

/// The GIF palette: class colours first, then the colour cube.
fn palette() -> Vec<u8> {
    let mut p: Vec<u8> = CLASS_COLOURS.iter().flatten().copied().collect();
    for r in 0..6u8 {
        for g in 0..6u8 {
            for b in 0..6u8 {
                p.extend([r * 51, g * 51, b * 51]);
            }
        }
    }
    p
}

fn cube_index(rgb: &[u8]) -> u8 {
    let q = |v: u8| (u16::from(v) * 5 + 127) / 255;
    (CLASS_COLOURS.len() as u16 + q(rgb[0]) * 36 + q(rgb[1]) * 6 + q(rgb[2])) as u8
}

/// Writes frames of `width` x `height` into a GIF, RGB on the left and the
/// coloured mask on the right.
pub struct SideBySide<W: Write> {
    encoder: gif::Encoder<W>,
    width: u16,
    height: u16,
    delay: u16,
    indices: Vec<u8>,
    /// Frames written.
    pub frames: u64,
}

impl<W: Write> SideBySide<W> {
    /// Starts a looping GIF showing `fps` frames per second.
    pub fn new(out: W, width: u32, height: u32, fps: f64) -> Result<Self, String> {
        let (w, h) = (
            u16::try_from(width * 2).map_err(|_| "frames too wide for a GIF")?,
            u16::try_from(height).map_err(|_| "frames too tall")?,
        );
        let mut encoder = gif::Encoder::new(out, w, h, &palette()).map_err(|e| e.to_string())?;
        encoder.set_repeat(gif::Repeat::Infinite).map_err(|e| e.to_string())?;
        let delay = (100.0 / fps.max(0.1)).round().clamp(2.0, 65_535.0) as u16;
        Ok(Self { encoder, width: w, height: h, delay, indices: vec![0; usize::from(w) * usize::from(h)], frames: 0 })
    }

    /// Adds one frame: `rgb` (H x W x 3) and `mask` (H x W class ids).
    pub fn push(&mut self, rgb: &[u8], mask: &[u8]) -> Result<(), String> {
        let (w2, h) = (usize::from(self.width), usize::from(self.height));
        let w = w2 / 2;
        if rgb.len() != w * h * 3 || mask.len() != w * h {
            return Err(format!(
                "frame of {} RGB bytes and {} mask bytes, expected {}x{}",
                rgb.len(),
                mask.len(),
                w,
                h
            ));
        }
        for y in 0..h {
            let row = &mut self.indices[y * w2..(y + 1) * w2];
            for x in 0..w {
                let i = y * w + x;
                row[x] = cube_index(&rgb[i * 3..i * 3 + 3]);
                row[w + x] = mask[i].min(CLASS_COLOURS.len() as u8 - 1);
            }
        }
        let mut frame = gif::Frame::from_indexed_pixels(self.width, self.height, self.indices.clone(), None);
        frame.delay = self.delay;
        self.encoder.write_frame(&frame).map_err(|e| e.to_string())?;
        self.frames += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_decode_with_the_mask_colours() {
        let mut out = Vec::new();
        {
            let mut v = SideBySide::new(&mut out, 4, 2, 8.75).unwrap();
            for _ in 0..3 {
                v.push(&[255u8; 4 * 2 * 3], &[11u8; 8]).unwrap();
            }
            assert_eq!(v.frames, 3);
        }
        let mut opts = gif::DecodeOptions::new();
        opts.set_color_output(gif::ColorOutput::RGBA);
        let mut d = opts.read_info(out.as_slice()).unwrap();
        let mut n = 0;
        while let Some(f) = d.read_next_frame().unwrap() {
            assert_eq!((f.width, f.height), (8, 2));
            assert_eq!(&f.buffer[..4], &[255, 255, 255, 255], "white RGB on the left");
            assert_eq!(&f.buffer[4 * 4..4 * 4 + 3], &CLASS_COLOURS[11], "DoomPlayer red on the right");
            n += 1;
        }
        assert_eq!(n, 3);
    }
}
