//! The mIoU table: our segmentation model's IoU per class and mIoU on every
//! map (`segdoom segmenter eval --json`), beside the thesis' (tab:iou-cmp).

use std::collections::BTreeMap;
use std::path::Path;

use segdoom_common::classes::CLASS_NAMES;

use crate::inputs::Inputs;
use crate::table::{Missing, Table, num};
use crate::thesis::{THESIS_IOU, map_label};

/// The table's about text.
pub(crate) const ABOUT: &str = "Segmentation IoU per class and mIoU (thesis tab:iou-cmp) of our model, trained on \
Map 1 recordings, scored (`segdoom segmenter eval`) on recordings of the RGB+SS agent's play on each map, as the \
thesis measured on 20 episodes of its RGB+SS agent. Our mIoU is the mean over the classes present (NaN: never \
present). The thesis' per-class values do not average to its mIoU (Map 1: 0.672 against 0.846), a quirk of its \
code (DESIGN.md section 5). `online` is the mean online mIoU the RT evaluation of the RGB+SS agent reported \
(`segdoom eval --segmenter`), when there is one.";

/// Our IoU row of one map from `segmenter eval --json`: (frames, mIoU, per class).
/// Frames scored, mIoU, and IoU per class in CLASS_NAMES order.
type IouScores = (u64, Option<f64>, Vec<Option<f64>>);

fn iou_of(path: &Path) -> Result<IouScores, String> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err("not found".into()),
        Err(e) => return Err(format!("cannot read it: {e}")),
    };
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("not JSON: {e}"))?;
    let frames = v["frames"].as_u64().unwrap_or(0);
    let miou = v["miou"].as_f64();
    // `iou` is [[name, value|null], ...] (serde's tuples) or {name: value}.
    let by_name: BTreeMap<String, Option<f64>> = match &v["iou"] {
        serde_json::Value::Array(a) => a
            .iter()
            .filter_map(|p| Some((p.get(0)?.as_str()?.to_string(), p.get(1).and_then(serde_json::Value::as_f64))))
            .collect(),
        serde_json::Value::Object(o) => o.iter().map(|(k, v)| (k.clone(), v.as_f64())).collect(),
        _ => return Err("no \"iou\" per class in it".into()),
    };
    Ok((frames, miou, CLASS_NAMES.iter().map(|c| by_name.get(*c).copied().flatten()).collect()))
}

fn online_miou(inputs: &Inputs, map: &str) -> Option<f64> {
    let path = inputs.root.join("eval").join("rgb-ss").join(format!("{map}-rt.json"));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()?;
    v["online_miou"].as_f64()
}

/// Builds the mIoU table; every map without its scores goes to `missing`.
pub(crate) fn table(inputs: &Inputs, missing: &mut Missing) -> (Table, Table) {
    let mut header: Vec<&str> = vec!["map", "source", "frames", "mIoU"];
    header.extend(CLASS_NAMES);
    header.push("online mIoU");
    let mut md = Table::new(&header);
    let mut csv_header: Vec<String> =
        vec!["map".into(), "thesis_row".into(), "source".into(), "frames".into(), "miou".into()];
    csv_header.extend(CLASS_NAMES.iter().map(|c| c.to_lowercase().replace('/', "_")));
    csv_header.push("online_miou".into());
    csv_header.push("status".into());
    let mut csv = Table { header: csv_header, rows: Vec::new() };
    for (map, row_name, thesis_miou, thesis_iou) in THESIS_IOU {
        let path = inputs.root.join("segmenter").join(format!("{map}.json"));
        let online = online_miou(inputs, map);
        let label = format!("{row_name} ({})", map_label(map));
        match iou_of(&path) {
            Ok((frames, miou, iou)) => {
                let mut r = vec![label.clone(), "ours".into(), frames.to_string(), num(miou, 3)];
                r.extend(iou.iter().map(|v| v.map_or_else(|| "NaN".into(), |v| format!("{v:.3}"))));
                r.push(num(online, 3));
                md.push(r);
                let mut c = vec![map.into(), row_name.into(), "ours".into(), frames.to_string(), num(miou, 4)];
                c.extend(iou.iter().map(|v| v.map_or_else(|| "NaN".into(), |v| format!("{v:.4}"))));
                c.push(num(online, 4));
                c.push("ok".into());
                csv.push(c);
            }
            Err(why) => {
                missing.add("miou", format!("ours on {}", map_label(map)), format!("{}: {why}", inputs.rel(&path)));
                let mut r = vec![label.clone(), "ours".into(), String::new(), "missing".into()];
                r.extend(CLASS_NAMES.iter().map(|_| String::new()));
                r.push(num(online, 3));
                md.push(r);
                let mut c = vec![map.into(), row_name.into(), "ours".into(), String::new(), String::new()];
                c.extend(CLASS_NAMES.iter().map(|_| String::new()));
                c.push(num(online, 4));
                c.push(format!("missing: {why}"));
                csv.push(c);
            }
        }
        let cell = |v: f64| if v.is_nan() { "NaN".to_string() } else { format!("{v:.3}") };
        let mut r = vec![label, "thesis".into(), "~95-100k".into(), format!("{thesis_miou:.3}")];
        r.extend(thesis_iou.iter().map(|&v| cell(v)));
        r.push(String::new());
        md.push(r);
        let mut c = vec![map.into(), row_name.into(), "thesis".into(), String::new(), format!("{thesis_miou:.3}")];
        c.extend(thesis_iou.iter().map(|&v| cell(v)));
        c.push(String::new());
        c.push("thesis".into());
        csv.push(c);
    }
    (md, csv)
}
