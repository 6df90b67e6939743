//! README.md: the run's manifest, the index of the tables, the inputs read
//! and the list of every missing cell (or that nothing is missing).

use super::*;

/// The lines of README.md's section `## <title>...` up to the next one.
fn section(readme: &str, title: &str) -> Vec<String> {
    let start = readme.find(&format!("\n## {title}")).unwrap_or_else(|| panic!("no {title:?} in README.md:\n{readme}"));
    readme[start + 1..]
        .lines()
        .skip(1)
        .take_while(|l| !l.starts_with("## "))
        .filter(|l| !l.is_empty())
        .map(String::from)
        .collect()
}

/// A pipeline directory with every input the tables read (no figures).
fn complete(f: &Fixture) {
    let agents: [(&str, &[&str]); 4] =
        [("rgb", &["gt"]), ("ss", &["gt", "rt"]), ("ss4", &["gt", "rt"]), ("rgb-ss", &["gt", "rt"])];
    for map in ["map1", "map2", "map3"] {
        f.eval_csv(&format!("eval/bots/{map}.csv"), &[(8.0, 100, 0.0)]);
        for (agent, inputs) in agents {
            for input in inputs {
                f.eval_csv(&format!("eval/{agent}/{map}-{input}.csv"), &[(12.0, 100, 0.7), (14.0, 100, 0.8)]);
            }
        }
    }
    // The thesis' weapon cells on the alternative textures, from recordings
    // (an eval CSV there would add frag columns).
    for (agent, input) in [("rgb", "gt"), ("rgb-ss", "gt"), ("rgb-ss", "rt")] {
        for map in ["map1-alt-wall", "map1-alt-all"] {
            write_recording(
                &f.input().join(format!("recordings/{agent}/{map}-{input}")),
                &[(0, true, &[3.0, 3.0, 2.0])],
            );
        }
    }
    for map in ["map1", "map1-alt-wall", "map1-alt-all", "map2", "map3"] {
        f.put(&format!("segmenter/{map}.json"), r#"{"frames": 20, "miou": 0.7, "iou": {"Wall": 0.9}}"#);
    }
    let rows: Vec<_> = [("rgb", "raw", "segdoom"), ("rgb", "numpy rle", "thesis"), ("mask", "raw", "segdoom"), ("mask", "numpy rle", "thesis"), ("mask", "numpy rle-ex", "thesis")]
        .iter()
        .map(|(kind, codec, source)| serde_json::json!({"kind": kind, "codec": codec, "source": source, "bytes_per_frame": 1000.0, "percent_of_rgb": 10.0}))
        .collect();
    for map in ["map1", "map2", "map3"] {
        for input in ["gt", "rt"] {
            f.put(&format!("memory/{map}-{input}.json"), serde_json::json!({"frames": 4, "rows": rows}).to_string());
        }
    }
}

#[test]
fn the_index_lists_the_four_tables_in_order() {
    let f = Fixture::new();
    let r = f.report();
    let names: Vec<_> = r.written.tables.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(names, ["frags", "weapons", "miou", "memory"]);
    for t in &r.written.tables {
        assert_eq!(
            (t.md.clone(), t.csv.clone()),
            (r.out.join(format!("tables/{}.md", t.name)), r.out.join(format!("tables/{}.csv", t.name)))
        );
        assert!(t.md.is_file() && t.csv.is_file(), "{t:?}");
    }
    let readme = r.text("README.md");
    assert!(readme.starts_with("# segdoom: the thesis' tables and figures, reproduced\n"));
    assert_eq!(
        section(&readme, "Tables"),
        [
            "- Frags per episode (DESIGN.md section 5, thesis fig:eval-box): [tables/frags.md](tables/frags.md), [CSV](tables/frags.csv)",
            "- Weapon usage (thesis tab:wpn-usage): [tables/weapons.md](tables/weapons.md), [CSV](tables/weapons.csv)",
            "- Segmentation IoU (thesis tab:iou-cmp): [tables/miou.md](tables/miou.md), [CSV](tables/miou.csv)",
            "- Memory of 20 episodes (thesis tab:mem-cmp): [tables/memory.md](tables/memory.md), [CSV](tables/memory.csv)",
        ]
    );
    // Each table's Markdown starts with the title the index gives it.
    assert!(r.text("tables/weapons.md").starts_with("# Weapon usage (thesis tab:wpn-usage)\n\n"));
}

#[test]
fn the_missing_list_has_every_missing_cell_in_the_order_found() {
    let f = Fixture::new();
    f.eval_csv("eval/ss/map1-gt.csv", &[(10.0, 100, 0.5)]);
    f.put("segmenter/map2.json", "{");
    let r = f.report();
    // Empty but for one eval CSV: 23 frag cells, 19 weapon cells, 5 maps'
    // IoU, 6 memory cells.
    let count = |t: &str| r.written.missing.iter().filter(|m| m.table == t).count();
    assert_eq!((count("frags"), count("weapons"), count("miou"), count("memory")), (23, 19, 5, 6));
    assert_eq!(r.written.missing.len(), 53);
    let readme = r.text("README.md");
    assert!(readme.contains("\n## Missing (53 cells)\n\n"), "{readme}");
    let want: Vec<_> = r.written.missing.iter().map(|m| format!("- {}: {}: {}", m.table, m.cell, m.why)).collect();
    assert_eq!(section(&readme, "Missing"), want);
    // Tables in README.md's order, each cell once.
    let order: Vec<_> = r.written.missing.iter().map(|m| m.table).collect();
    let mut sorted = order.clone();
    sorted.sort_by_key(|t| ["frags", "weapons", "miou", "memory"].iter().position(|x| x == t));
    assert_eq!(order, sorted);
    let cells: std::collections::BTreeSet<_> = r.written.missing.iter().map(|m| (m.table, &m.cell)).collect();
    assert_eq!(cells.len(), 53);
    assert!(
        section(&readme, "Missing").contains(
            &"- miou: ours on Map 2: segmenter/map2.json: not JSON: EOF while parsing an object at line 1 column 1"
                .to_string()
        )
    );
    r.assert_noted("miou", "ours on Map 2");
    r.assert_noted("frags", "PPO SS gt on Map 2");
}

#[test]
fn nothing_is_missing_when_every_input_is_there() {
    let f = Fixture::new();
    complete(&f);
    let r = f.report();
    assert_eq!(r.written.missing, []);
    let readme = r.text("README.md");
    assert!(readme.ends_with("## Missing\n\nNothing: every cell has its input.\n"), "{readme}");
    for t in ["frags", "weapons", "miou", "memory"] {
        assert!(!r.text(&format!("tables/{t}.md")).contains("## Missing"), "{t}");
        assert!(
            r.csv(t).iter().all(|row| row["status"] == "ok"
                || row["status"] == "thesis"
                || row["status"].starts_with("not reproduced")),
            "{t}"
        );
    }
    assert_eq!(section(&readme, "Inputs"), ["- evaluation CSVs: 24", "- recordings read: 6 (0 unreadable)"]);
    assert_eq!(r.md_row("weapons", &["PPO RGB", "Map 1 (alt. wall)"])[2..], ["67", "33", "77", "23", "3", "recording"]);
}

#[test]
fn the_inputs_read_are_counted() {
    let f = Fixture::new();
    f.eval_csv("eval/ss/map1-gt.csv", &[(1.0, 10, 0.5)]);
    f.eval_csv("eval/bots/map2.csv", &[(1.0, 10, 0.5)]);
    f.put("eval/ss/map1-gt.json", "{}");
    write_recording(&f.input().join("recordings/ss/map1-gt"), &[(0, true, &[3.0])]);
    f.put("recordings/ss/map2-gt/eval-0000.mcap", "junk");
    f.put("recordings/ss/not-a-map-gt/eval-0000.mcap", "junk");
    let r = f.report();
    assert_eq!(
        section(&r.text("README.md"), "Inputs"),
        ["- evaluation CSVs: 2", "- recordings read: 2 (1 unreadable)"]
    );
}

#[test]
fn the_manifest_is_shown_when_it_is_a_json_object() {
    let f = Fixture::new();
    f.put("manifest.json", r#"{"budget": "smoke", "maps": ["map1", "map2"], "steps": 1000}"#);
    let r = f.report();
    let readme = r.text("README.md");
    assert_eq!(section(&readme, "Run"), ["- budget: smoke", "- maps: [\"map1\",\"map2\"]", "- steps: 1000"]);
    assert!(readme.find("## Run").unwrap() < readme.find("## Tables").unwrap());

    for bad in ["{budget: smoke", "[1, 2]", "\"smoke\""] {
        f.put("manifest.json", bad);
        let readme = f.report().text("README.md");
        assert!(!readme.contains("## Run"), "{bad}: {readme}");
        assert!(readme.contains("\n## Tables\n"));
    }
}

#[test]
fn an_input_that_is_not_a_directory_fails_the_report() {
    let f = Fixture::new();
    let file = f.put("not-a-dir", "x");
    let job = ReportJob { input: file.clone(), out: f.out(), no_figures: true, maps_dir: None };
    match report(&job) {
        Err(e @ crate::Error::NotADirectory { .. }) => {
            assert_eq!(
                e.to_string(),
                format!("--in {}: not a directory (scripts/reproduce --out DIR writes one)", file.display())
            );
        }
        other => panic!("{other:?}"),
    }
    assert!(!f.out().exists(), "nothing written");
}
