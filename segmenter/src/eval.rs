//! Per-class IoU and mIoU of a model on a dataset (DESIGN.md section 5:
//! IoU = |P ∩ T| / |P ∪ T| per class id 0..12, a class absent from both
//! prediction and truth is NaN and left out of the mean), printed in the
//! layout of the thesis' IoU table.

use serde::Serialize;

use segdoom_common::classes::{CLASS_NAMES, Confusion, status_bar_row};

use crate::Result;
use crate::data::Dataset;
use crate::model::Segmenter;

/// The confusion of `model`'s masks against the ground truth over the
/// frames at `indices`, `batch` frames at a time, on the rows above the
/// status bar (both masks are class 0 below it, which would only inflate
/// Floor/Ceiling). `on_batch` hears the frames done so far.
pub fn confusion(
    model: &Segmenter,
    data: &Dataset,
    indices: &[usize],
    batch: usize,
    on_batch: &mut dyn FnMut(usize),
) -> Result<Confusion> {
    let mut c = Confusion::default();
    let rows = status_bar_row(data.height as usize) as i64;
    let mut done = 0;
    for chunk in indices.chunks(batch.max(1)) {
        let (rgb, truth) = data.batch(chunk)?;
        let predicted = model.predict(&rgb).narrow(1, 0, rows).contiguous();
        let truth = truth.narrow(1, 0, rows).contiguous();
        let p = Vec::<u8>::try_from(predicted.flatten(0, -1))?;
        let t = Vec::<u8>::try_from(truth.flatten(0, -1))?;
        c.add(&p, &t);
        done += chunk.len();
        on_batch(done);
    }
    Ok(c)
}

/// One row of the IoU table.
#[derive(Debug, Clone, Serialize)]
pub struct IouRow {
    /// What was measured (a dataset, a map).
    pub name: String,
    /// Frames scored.
    pub frames: usize,
    /// Mean over the classes that are present.
    pub miou: Option<f64>,
    /// Per class, by name; `None` (JSON null) for NaN.
    pub iou: Vec<(String, Option<f64>)>,
}

impl IouRow {
    /// The row of a confusion matrix.
    pub fn new(name: &str, frames: usize, c: &Confusion) -> Self {
        let finite = |v: f64| (!v.is_nan()).then_some(v);
        Self {
            name: name.to_string(),
            frames,
            miou: finite(c.miou()),
            iou: CLASS_NAMES.iter().zip(c.iou()).map(|(n, v)| (n.to_string(), finite(v))).collect(),
        }
    }

    /// The thesis' Map 1 row (DeepLabV3 ResNet-101, 20 epochs on ~247k
    /// frames, measured on 20 episodes of live play; thesis table "IoU and
    /// mIoU measurement of the SS model"), as printed there. Its per-class
    /// values average 0.672, not its 0.846: the original code's mIoU was
    /// not the mean of these (DESIGN.md: its logs scored class 0 only).
    pub fn thesis_map1() -> Self {
        let v = [0.994, 0.979, 0.657, 0.703, 0.326, 0.380, 0.294, 0.667, 0.552, 0.676, 0.803, 0.753, 0.957];
        Self {
            name: "thesis Map 1 (ResNet-101)".into(),
            frames: 0,
            miou: Some(0.846),
            iou: CLASS_NAMES.iter().zip(v).map(|(n, v)| (n.to_string(), Some(v))).collect(),
        }
    }
}

/// The table: one row per measurement, columns as the thesis has them
/// (mIoU, then each class abbreviated to six letters and a dot).
pub fn table(rows: &[IouRow]) -> String {
    let name_w = rows.iter().map(|r| r.name.len()).max().unwrap_or(4).max(4);
    let mut out = format!("{:<name_w$} {:>7} {:>6}", "data", "frames", "mIoU");
    for n in CLASS_NAMES {
        out.push_str(&format!(" {:>7}", abbreviate(n)));
    }
    out.push('\n');
    let cell = |v: Option<f64>| v.map_or_else(|| "NaN".to_string(), |v| format!("{v:.3}"));
    for r in rows {
        let frames = if r.frames == 0 { "-".to_string() } else { r.frames.to_string() };
        out.push_str(&format!("{:<name_w$} {frames:>7} {:>6}", r.name, cell(r.miou)));
        for (_, v) in &r.iou {
            out.push_str(&format!(" {:>7}", cell(*v)));
        }
        out.push('\n');
    }
    out
}

/// "Floor/Ceiling" -> "Floor.", "Wall" -> "Wall" (the thesis' headers).
fn abbreviate(name: &str) -> String {
    let letters: String = name.chars().take_while(|c| c.is_alphanumeric()).collect();
    if letters.len() == name.len() && name.len() <= 6 {
        letters
    } else {
        format!("{}.", &letters[..letters.len().min(5)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_layout_matches_the_thesis_headers() {
        let mut c = Confusion::default();
        c.add(&[0, 1, 1], &[0, 1, 0]);
        let t = table(&[IouRow::new("map1", 3, &c), IouRow::thesis_map1()]);
        let header = t.lines().next().unwrap();
        for h in ["mIoU", "Floor.", "Wall", "ItemF.", "Telep.", "Bulle.", "Blood", "Clip", "Shell.", "DeadD.", "Self"] {
            assert!(header.contains(h), "{h} in {header}");
        }
        let row = t.lines().nth(1).unwrap();
        assert!(row.contains("0.500") && row.contains("NaN"), "{row}");
        assert!(t.contains("0.846"));
        let json = serde_json::to_value(IouRow::new("m", 3, &c)).unwrap();
        assert!(json["iou"][2][1].is_null(), "NaN is null in JSON");
    }
}
