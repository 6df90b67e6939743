//! The thesis' positional density heatmap (section "Heatmap Analysis"): every
//! recorded position adds a disk of radius 10 map units whose intensity is
//! `max(0, 10 - d)` at distance `d`, on every visit (the original code added
//! a flat +1 on repeat visits, a bug DESIGN.md section 5 names). Drawn over
//! the map's outline from the WAD, with item positions marked in their mask
//! colours.

use crate::palette;
use crate::wad::{MapGeometry, item_class};

/// How a heatmap is drawn.
#[derive(Debug, Clone)]
pub struct HeatmapOptions {
    /// Output width in pixels (the height follows the map's aspect).
    pub width: u32,
    /// Disk radius in map units (thesis: 10).
    pub radius: f64,
    /// Margin around the map, in map units.
    pub margin: f64,
}

impl Default for HeatmapOptions {
    fn default() -> Self {
        Self { width: 800, radius: 10.0, margin: 32.0 }
    }
}

/// A rendered heatmap: RGB pixels and the density grid behind them.
#[derive(Debug, Clone)]
pub struct Heatmap {
    /// Pixels across.
    pub width: u32,
    /// Pixels down.
    pub height: u32,
    /// RGB bytes, row-major, north up.
    pub rgb: Vec<u8>,
    /// Density per pixel (sum of disk intensities).
    pub density: Vec<f64>,
}

/// Colours a value in [0, 1] from black through red and yellow to white.
fn heat_colour(t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let c = |a: f64| (a.clamp(0.0, 1.0) * 255.0).round() as u8;
    [c(3.0 * t), c(3.0 * t - 1.0), c(3.0 * t - 2.0)]
}

/// Draws `positions` (map units) over `map`.
pub fn render(map: &MapGeometry, positions: &[(f64, f64)], opt: &HeatmapOptions) -> Option<Heatmap> {
    let (mut x0, mut y0, mut x1, mut y1) = map.bounds().or_else(|| {
        let (&(x, y), rest) = positions.split_first()?;
        Some(rest.iter().fold((x, y, x, y), |(a, b, c, d), &(px, py)| (a.min(px), b.min(py), c.max(px), d.max(py))))
    })?;
    x0 -= opt.margin;
    y0 -= opt.margin;
    x1 += opt.margin;
    y1 += opt.margin;
    let width = opt.width.max(16);
    let scale = f64::from(width) / (x1 - x0).max(1.0); // pixels per map unit
    let height = (((y1 - y0) * scale).ceil() as u32).max(16);
    let (w, h) = (width as usize, height as usize);
    let to_px = |x: f64, y: f64| ((x - x0) * scale, (y1 - y) * scale);
    let mut density = vec![0.0f64; w * h];
    let r_px = opt.radius * scale;
    for &(x, y) in positions {
        let (cx, cy) = to_px(x, y);
        let (lo_x, hi_x) = ((cx - r_px).floor().max(0.0) as usize, ((cx + r_px).ceil() as usize).min(w - 1));
        let (lo_y, hi_y) = ((cy - r_px).floor().max(0.0) as usize, ((cy + r_px).ceil() as usize).min(h - 1));
        for py in lo_y..=hi_y {
            for px in lo_x..=hi_x {
                // Distance in map units from the pixel centre.
                let d = ((px as f64 + 0.5 - cx).hypot(py as f64 + 0.5 - cy)) / scale;
                let v = opt.radius - d;
                if v > 0.0 {
                    density[py * w + px] += v;
                }
            }
        }
    }
    // Log scale: a spawn point visited a thousand times must not hide a
    // corridor walked once.
    let max = density.iter().copied().fold(0.0, f64::max);
    let norm = (1.0 + max).ln().max(1e-9);
    let mut rgb: Vec<u8> =
        density.iter().flat_map(|&v| if v > 0.0 { heat_colour((1.0 + v).ln() / norm) } else { [16, 16, 24] }).collect();
    let mut put = |x: i64, y: i64, c: [u8; 3]| {
        if (0..w as i64).contains(&x) && (0..h as i64).contains(&y) {
            let i = (y as usize * w + x as usize) * 3;
            rgb[i..i + 3].copy_from_slice(&c);
        }
    };
    for &((ax, ay), (bx, by)) in &map.lines {
        let (pa, pb) = (to_px(ax, ay), to_px(bx, by));
        let steps = (pb.0 - pa.0).abs().max((pb.1 - pa.1).abs()).ceil().max(1.0) as usize;
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            put((pa.0 + t * (pb.0 - pa.0)) as i64, (pa.1 + t * (pb.1 - pa.1)) as i64, [90, 160, 255]);
        }
    }
    for &(x, y, kind) in &map.things {
        if let Some(class) = item_class(kind) {
            let (px, py) = to_px(x, y);
            for dy in -3..=3 {
                for dx in -3..=3 {
                    let edge = dx == -3 || dx == 3 || dy == -3 || dy == 3;
                    put(px as i64 + dx, py as i64 + dy, if edge { [255, 255, 255] } else { palette::colour(class) });
                }
            }
        }
    }
    Some(Heatmap { width, height, rgb, density })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_visit_adds_the_thesis_disk_every_time() {
        let map = MapGeometry { lines: vec![((0.0, 0.0), (100.0, 100.0))], things: vec![] };
        let opt = HeatmapOptions { width: 100, radius: 10.0, margin: 0.0 };
        let once = render(&map, &[(50.0, 50.0)], &opt).unwrap();
        let twice = render(&map, &[(50.0, 50.0), (50.0, 50.0)], &opt).unwrap();
        let centre = 50 * 100 + 50;
        // 1 px = 1 map unit: the pixel centre is 0.5*sqrt(2) from the point.
        assert!((once.density[centre] - (10.0 - 0.5f64.hypot(0.5))).abs() < 1e-9);
        assert!((twice.density[centre] - 2.0 * once.density[centre]).abs() < 1e-9, "no flat +1 on repeats");
        assert_eq!(once.density[50 * 100 + 62], 0.0, "nothing beyond the radius");
        assert_eq!(once.rgb.len(), 100 * 100 * 3);
    }
}
