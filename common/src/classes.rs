//! The 13 semantic classes (DESIGN.md section 5, "Semantic classes"), the
//! status-bar rows no class is drawn in, and per-class IoU: one table for the
//! actor's ground truth, the segmentation service and its evaluation.

/// Class names by id.
pub const CLASS_NAMES: [&str; 13] = [
    "Floor/Ceiling",
    "Wall",
    "ItemFog",
    "TeleportFog",
    "BulletPuff",
    "Blood",
    "Clip",
    "ShellBox",
    "Shotgun",
    "Medikit",
    "DeadDoomPlayer",
    "DoomPlayer",
    "Self",
];

/// Number of classes.
pub const NUM_CLASSES: usize = CLASS_NAMES.len();

/// First HUD row for a frame of `height` rows: the thesis' 120 of 144, scaled.
/// Masks are class 0 from here down, and the segmentation model sees only the
/// rows above (the thesis cropped its input to rows 0-119).
pub fn status_bar_row(height: usize) -> usize {
    height * 120 / 144
}

/// A confusion matrix over the classes: `counts[truth][predicted]` pixels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Confusion {
    counts: Vec<[u64; NUM_CLASSES]>,
}

impl Default for Confusion {
    fn default() -> Self {
        Self { counts: vec![[0; NUM_CLASSES]; NUM_CLASSES] }
    }
}

impl Confusion {
    /// Counts every pixel of `predicted` against `truth` (same length); ids
    /// past the table count as class 0 so bad input cannot index out of range.
    pub fn add(&mut self, predicted: &[u8], truth: &[u8]) {
        for (&p, &t) in predicted.iter().zip(truth) {
            let (p, t) = (clamp(p), clamp(t));
            self.counts[t][p] += 1;
        }
    }

    /// Adds another matrix.
    pub fn merge(&mut self, other: &Confusion) {
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
    }

    /// Pixels counted.
    pub fn pixels(&self) -> u64 {
        self.counts.iter().flatten().sum()
    }

    /// Per-class IoU = TP / (TP + FP + FN); NaN for a class absent from both
    /// prediction and truth (the thesis' table leaves those out).
    pub fn iou(&self) -> [f64; NUM_CLASSES] {
        let mut out = [f64::NAN; NUM_CLASSES];
        for (c, o) in out.iter_mut().enumerate() {
            let tp = self.counts[c][c];
            let truth: u64 = self.counts[c].iter().sum();
            let predicted: u64 = self.counts.iter().map(|row| row[c]).sum();
            let union = truth + predicted - tp;
            if union > 0 {
                *o = tp as f64 / union as f64;
            }
        }
        out
    }

    /// Mean IoU over the classes that are not NaN (NaN when none are).
    pub fn miou(&self) -> f64 {
        mean_present(&self.iou())
    }
}

/// Mean of the values that are not NaN.
pub fn mean_present(values: &[f64]) -> f64 {
    let present: Vec<f64> = values.iter().copied().filter(|v| !v.is_nan()).collect();
    if present.is_empty() { f64::NAN } else { present.iter().sum::<f64>() / present.len() as f64 }
}

fn clamp(c: u8) -> usize {
    if (c as usize) < NUM_CLASSES { c as usize } else { 0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iou_by_hand_and_absent_classes_are_nan() {
        let mut c = Confusion::default();
        // truth:     0 0 1 1 1 6
        // predicted: 0 1 1 1 0 6
        c.add(&[0, 1, 1, 1, 0, 6], &[0, 0, 1, 1, 1, 6]);
        let iou = c.iou();
        // class 0: TP 1, truth 2, predicted 2 -> 1/3; class 1: TP 2, truth 3, predicted 3 -> 2/4.
        assert!((iou[0] - 1.0 / 3.0).abs() < 1e-12);
        assert!((iou[1] - 0.5).abs() < 1e-12);
        assert_eq!(iou[6], 1.0);
        assert!(iou[2].is_nan() && iou[12].is_nan(), "absent from both: NaN");
        assert!((c.miou() - (1.0 / 3.0 + 0.5 + 1.0) / 3.0).abs() < 1e-12, "NaN classes left out of the mean");
        // A class only predicted (never true) has IoU 0, not NaN.
        c.add(&[9], &[0]);
        assert_eq!(c.iou()[9], 0.0);
        assert_eq!(c.pixels(), 7);
        // Out-of-range ids count as class 0 instead of panicking.
        c.add(&[200], &[0]);
        assert_eq!(c.pixels(), 8);
    }

    #[test]
    fn status_bar_scales_with_the_frame() {
        assert_eq!(status_bar_row(144), 120);
        assert_eq!(status_bar_row(120), 100);
    }
}
