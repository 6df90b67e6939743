//! The fixed colours of the 13 classes (DESIGN.md section 5), shared by the
//! viewer channels, videos and heatmaps so a class looks the same everywhere.

/// RGB per class id 0..12.
pub const CLASS_COLOURS: [[u8; 3]; 13] = [
    [40, 40, 40],    // 0 Floor/Ceiling (and unknown objects)
    [120, 120, 120], // 1 Wall
    [255, 255, 120], // 2 ItemFog
    [120, 255, 255], // 3 TeleportFog
    [255, 200, 0],   // 4 BulletPuff
    [160, 0, 0],     // 5 Blood
    [0, 160, 255],   // 6 Clip
    [0, 90, 200],    // 7 ShellBox
    [255, 120, 0],   // 8 Shotgun
    [0, 220, 90],    // 9 Medikit
    [130, 60, 160],  // 10 DeadDoomPlayer
    [255, 40, 40],   // 11 DoomPlayer
    [255, 255, 255], // 12 Self
];

/// The colour of a class id (ids past 12 are magenta, never silently black).
pub fn colour(class: u8) -> [u8; 3] {
    CLASS_COLOURS.get(class as usize).copied().unwrap_or([255, 0, 255])
}

/// A mask as RGB bytes.
pub fn colourise(mask: &[u8]) -> Vec<u8> {
    mask.iter().flat_map(|&c| colour(c)).collect()
}

/// A mask as an 8-bit palette PNG (small: the mask's own bytes, deflated).
pub fn mask_png(mask: &[u8], width: u32, height: u32) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(png::ColorType::Indexed);
        enc.set_depth(png::BitDepth::Eight);
        let mut palette: Vec<u8> = CLASS_COLOURS.iter().flatten().copied().collect();
        palette.resize(256 * 3, 0);
        for i in 13..256 {
            palette[i * 3..i * 3 + 3].copy_from_slice(&[255, 0, 255]);
        }
        enc.set_palette(palette);
        enc.set_compression(png::Compression::Fast);
        let mut w = enc.write_header()?;
        w.write_image_data(mask)?;
    }
    Ok(out)
}

/// RGB bytes as a PNG.
pub fn rgb_png(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header()?;
        w.write_image_data(rgb)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mask_png_decodes_to_the_palette_colours() {
        let mask = [0u8, 1, 11, 12, 200, 5];
        let bytes = mask_png(&mask, 3, 2).unwrap();
        let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
        dec.set_transformations(png::Transformations::EXPAND);
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (3, 2));
        assert_eq!(&buf[..info.buffer_size()], colourise(&mask).as_slice());
    }
}
