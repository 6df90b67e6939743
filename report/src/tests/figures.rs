//! Figures: with no_figures nothing is drawn and no Python runs (no spec or
//! script is written, no figure cell is missing); the box plots' data, which
//! needs no Python, is one box per agent and input with a CSV of that map.
//! Drawing itself (python/plots/report.py) is not tested here.

use super::*;
use crate::inputs::Inputs;
use crate::table::Missing;

#[test]
fn with_no_figures_nothing_is_drawn_and_no_python_runs() {
    let f = Fixture::new();
    f.eval_csv("eval/ss/map1-gt.csv", &[(10.0, 100, 0.5)]);
    write_recording(&f.input().join("recordings/ss/map1-rt"), &[(0, true, &[3.0, 2.0])]);
    f.put("recordings/ss/map3-gt/eval-0000.mcap", "junk");
    let r = f.report_with(true);
    assert_eq!(r.written.figures, Vec::<PathBuf>::new());
    // The figures directory is made but nothing goes in it: no heatmap
    // panels, no spec and no script for Python.
    let dir = r.out.join("figures");
    assert!(dir.is_dir());
    assert_eq!(
        std::fs::read_dir(&dir).unwrap().count(),
        0,
        "{:?}",
        std::fs::read_dir(&dir).unwrap().collect::<Vec<_>>()
    );
    // A figure that is not drawn is not a missing cell, even without CSVs or
    // with a broken recording.
    assert!(r.written.missing.iter().all(|m| m.table != "figures"), "{:#?}", r.written.missing);
    let readme = r.text("README.md");
    assert!(readme.contains("\n## Figures\n\nNot drawn (--no-figures).\n"), "{readme}");
    assert!(!readme.contains("figures/"), "{readme}");
    // The recordings are still read, for the weapons table.
    let row = r.row("weapons", &[("agent", "ss"), ("map", "map1"), ("input", "rt")]);
    assert_eq!((&*row["shotgun_pct"], &*row["source"]), ("50.00", "recording"));
    assert!(r.why("weapons", "PPO SS on Map 3, gt").contains("not an MCAP file"));
}

#[test]
fn one_box_plot_per_frag_map_with_a_box_per_csv() {
    let f = Fixture::new();
    f.eval_csv("eval/bots/map1.csv", &[(9.0, 100, 0.0), (11.0, 100, 0.0)]);
    f.eval_csv("eval/rgb/map1-gt.csv", &[(15.0, 100, 0.5)]);
    f.eval_csv("eval/ss/map1-gt.csv", &[(14.0, 100, 0.5), (16.0, 100, 0.5)]);
    f.eval_csv("eval/ss/map1-rt.csv", &[(13.0, 100, 0.5)]);
    f.eval_csv("eval/rgb-ss/map3-rt.csv", &[(8.0, 100, 0.5)]);
    f.eval_csv("eval/other/map3-gt.csv", &[(2.0, 100, 0.5)]);
    f.eval_csv("eval/ss/map1-alt-wall-gt.csv", &[(1.0, 100, 0.5)]);
    f.put("eval/ss4/map3-gt.csv", "frags\n");
    let frags = crate::frags::table(&Inputs::read(&f.input()), &mut Missing::default());
    let outline: Vec<_> = frags.boxes.iter().map(|b| (&*b.map, &*b.title, &*b.out)).collect();
    assert_eq!(
        outline,
        [
            ("map1", "Map 1: frags per episode", "box-map1.png"),
            ("map2", "Map 2: frags per episode", "box-map2.png"),
            ("map3", "Map 3: frags per episode", "box-map3.png"),
        ]
    );
    let series = |i: usize| -> Vec<_> {
        frags.boxes[i].series.iter().map(|s| (s.label.clone(), s.kind, s.values.clone(), s.thesis_mean)).collect()
    };
    assert_eq!(
        series(0),
        [
            ("ZCajun bots".to_string(), "bots", vec![9.0, 11.0], Some(9.75)),
            ("PPO RGB".to_string(), "gt", vec![15.0], Some(15.25)),
            ("PPO SS GTSS".to_string(), "gt", vec![14.0, 16.0], Some(15.20)),
            ("PPO SS RTSS".to_string(), "rt", vec![13.0], Some(14.99)),
        ]
    );
    assert!(series(1).is_empty());
    // A malformed CSV has no box; an unknown agent has no thesis mean.
    assert_eq!(
        series(2),
        [
            ("PPO RGB+SS RTSS".to_string(), "rt", vec![8.0], Some(9.95)),
            ("other GTSS".to_string(), "gt", vec![2.0], None)
        ]
    );
    // What report.py reads.
    let spec = serde_json::to_value(&frags.boxes[2]).unwrap();
    assert_eq!(
        spec,
        serde_json::json!({
            "map": "map3", "title": "Map 3: frags per episode", "out": "box-map3.png",
            "series": [
                {"label": "PPO RGB+SS RTSS", "kind": "rt", "values": [8.0], "thesis_mean": 9.95},
                {"label": "other GTSS", "kind": "gt", "values": [2.0], "thesis_mean": null},
            ],
        })
    );
}
