//! The mIoU table: `segmenter/<map>.json` per map (per-class IoU as pairs or
//! as an object), the online mIoU of the RGB+SS agent's RT evaluation, and
//! the thesis' rows; a JSON that is not there or not a segmenter eval is a
//! missing cell.

use super::*;

/// The lowercase CSV column of the 13 classes.
const CLASS_COLUMNS: [&str; 13] = [
    "floor_ceiling",
    "wall",
    "itemfog",
    "teleportfog",
    "bulletpuff",
    "blood",
    "clip",
    "shellbox",
    "shotgun",
    "medikit",
    "deaddoomplayer",
    "doomplayer",
    "self",
];

#[test]
fn a_segmenter_eval_fills_its_map_with_the_online_miou_beside_it() {
    let f = Fixture::new();
    let json = serde_json::json!({
        "frames": 120,
        "miou": 0.61234,
        "iou": [["Floor/Ceiling", 0.98766], ["Wall", 0.9], ["Clip", null], ["Self", 0.5], ["NotAClass", 0.1]],
    });
    f.put("segmenter/map2.json", json.to_string());
    f.put("eval/rgb-ss/map2-rt.json", r#"{"online_miou": 0.5, "episodes": 3}"#);
    let r = f.report();
    let row = r.row("miou", &[("map", "map2"), ("source", "ours")]);
    assert_eq!((&*row["thesis_row"], &*row["frames"], &*row["miou"]), ("2", "120", "0.6123"));
    assert_eq!((&*row["floor_ceiling"], &*row["wall"], &*row["self"]), ("0.9877", "0.9000", "0.5000"));
    // Null or absent: never present.
    assert_eq!((&*row["clip"], &*row["blood"]), ("NaN", "NaN"));
    assert_eq!((&*row["online_miou"], &*row["status"]), ("0.5000", "ok"));
    let md = r.md_row("miou", &["2 (Map 2)", "ours"]);
    assert_eq!(md[2..6], ["120", "0.612", "0.988", "0.900"]);
    assert_eq!((&*md[10], &*md[16], &*md[17]), ("NaN", "0.500", "0.500"));
    assert!(r.written.missing.iter().all(|m| m.cell != "ours on Map 2"));
}

#[test]
fn per_class_iou_may_be_an_object_by_name() {
    let f = Fixture::new();
    let json =
        serde_json::json!({"frames": 7, "miou": 0.25, "iou": {"Wall": 0.125, "DoomPlayer": 0.75, "Shotgun": null}});
    f.put("segmenter/map1-alt-all.json", json.to_string());
    let r = f.report();
    let row = r.row("miou", &[("map", "map1-alt-all"), ("source", "ours")]);
    assert_eq!((&*row["thesis_row"], &*row["frames"], &*row["miou"]), ("1wf", "7", "0.2500"));
    assert_eq!((&*row["wall"], &*row["doomplayer"], &*row["shotgun"]), ("0.1250", "0.7500", "NaN"));
    // No RT evaluation JSON: the online cell is empty.
    assert_eq!(row["online_miou"], "");
}

#[test]
fn the_thesis_rows_are_there_whatever_the_inputs() {
    let f = Fixture::new();
    let r = f.report();
    let rows = r.csv("miou");
    assert_eq!(rows.len(), 10);
    let maps: Vec<_> = rows.iter().map(|r| (&*r["map"], &*r["source"])).collect();
    assert_eq!(
        maps[..4],
        [("map1", "ours"), ("map1", "thesis"), ("map1-alt-wall", "ours"), ("map1-alt-wall", "thesis")]
    );
    let t = r.row("miou", &[("map", "map3"), ("source", "thesis")]);
    assert_eq!((&*t["thesis_row"], &*t["miou"], &*t["wall"], &*t["shellbox"]), ("3", "0.683", "0.908", "NaN"));
    assert_eq!((&*t["frames"], &*t["online_miou"], &*t["status"]), ("", "", "thesis"));
    let md = r.md_row("miou", &["1 (Map 1)", "thesis"]);
    assert_eq!(md[2..5], ["~95-100k", "0.846", "0.994"]);
    let header = r.text("tables/miou.csv").lines().next().unwrap().to_string();
    let mut want = vec!["map", "thesis_row", "source", "frames", "miou"];
    want.extend(CLASS_COLUMNS);
    want.extend(["online_miou", "status"]);
    assert_eq!(header, want.join(","));
}

#[test]
fn a_map_without_its_segmenter_eval_is_missing_but_keeps_its_online_miou() {
    let f = Fixture::new();
    f.put("eval/rgb-ss/map3-rt.json", r#"{"online_miou": 0.42}"#);
    let r = f.report();
    assert_eq!(r.why("miou", "ours on Map 3"), "segmenter/map3.json: not found");
    r.assert_noted("miou", "ours on Map 3");
    assert_eq!(r.why("miou", "ours on Map 1 (alt. wall)"), "segmenter/map1-alt-wall.json: not found");
    let row = r.row("miou", &[("map", "map3"), ("source", "ours")]);
    assert_eq!((&*row["status"], &*row["miou"], &*row["wall"]), ("missing: not found", "", ""));
    assert_eq!(row["online_miou"], "0.4200");
    let md = r.md_row("miou", &["3 (Map 3)", "ours"]);
    assert_eq!((&*md[3], &*md[4], &*md[17]), ("missing", "", "0.420"));
    assert_eq!(r.written.missing.iter().filter(|m| m.table == "miou").count(), 5);
}

#[test]
fn a_malformed_segmenter_eval_is_missing_with_what_is_wrong() {
    let f = Fixture::new();
    f.put("segmenter/map1.json", "{\"frames\": 3, \"iou\": [");
    f.put("segmenter/map1-alt-wall.json", r#"{"frames": 3, "miou": 0.5}"#);
    f.put("segmenter/map2.json", "[1, 2, 3]");
    f.put("segmenter/map3.json", [0xff, 0xfe, 0xfd]);
    // A malformed online JSON (optional) leaves its cell empty.
    f.put("eval/rgb-ss/map1-rt.json", "online_miou = 0.3");
    f.put("eval/rgb-ss/map2-rt.json", r#"{"online_miou": "high"}"#);
    let r = f.report();
    let why = r.why("miou", "ours on Map 1");
    assert!(why.starts_with("segmenter/map1.json: not JSON: "), "{why}");
    assert_eq!(r.why("miou", "ours on Map 1 (alt. wall)"), "segmenter/map1-alt-wall.json: no \"iou\" per class in it");
    assert_eq!(r.why("miou", "ours on Map 2"), "segmenter/map2.json: no \"iou\" per class in it");
    assert!(r.why("miou", "ours on Map 3").starts_with("segmenter/map3.json: cannot read it: "));
    for cell in ["ours on Map 1", "ours on Map 1 (alt. wall)", "ours on Map 2", "ours on Map 3"] {
        r.assert_noted("miou", cell);
    }
    let row = r.row("miou", &[("map", "map1-alt-wall"), ("source", "ours")]);
    assert_eq!(row["status"], "missing: no \"iou\" per class in it");
    assert_eq!((&*row["frames"], &*row["miou"]), ("", ""));
    for map in ["map1", "map2"] {
        assert_eq!(r.row("miou", &[("map", map), ("source", "ours")])["online_miou"], "");
    }
}
