//! `scripts/reproduce --budget smoke`, the whole thesis pipeline in miniature
//! (train the four representations, evaluate them on every map GT and RT,
//! the bot baseline, a segmentation dataset, model and its IoU, memory at
//! frame skip 1, `segdoom report`), must finish within CI's 8 minutes and
//! leave every table and figure with the rows the thesis' tables have, so
//! the pipeline never rots. The numbers are tiny; their presence is the test.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

mod common;
use common::maps;

/// The smoke budget's promise (issue 18): 8 minutes on a 2-core machine.
/// SEGDOOM_REPRODUCE_SMOKE_LIMIT_S raises it on a slower one.
const LIMIT_S: f64 = 480.0;

/// The fields of one CSV line, with RFC 4180 quoting (the report quotes
/// fields holding commas, e.g. the thesis' "RPPO(1, SS)").
fn fields(line: &str) -> Vec<String> {
    let (mut out, mut field, mut quoted, mut chars) = (Vec::new(), String::new(), false, line.chars().peekable());
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                field.push('"');
                chars.next();
            }
            ('"', _) => quoted = !quoted,
            (',', false) => out.push(std::mem::take(&mut field)),
            _ => field.push(c),
        }
    }
    out.push(field);
    out
}

fn csv(path: &Path) -> Vec<std::collections::BTreeMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header = fields(lines.next().unwrap_or_default());
    lines
        .map(|l| {
            let f = fields(l);
            assert_eq!(f.len(), header.len(), "{}: {l}", path.display());
            header.iter().cloned().zip(f).collect()
        })
        .collect()
}

fn find<'a>(
    rows: &'a [std::collections::BTreeMap<String, String>],
    want: &[(&str, &str)],
) -> &'a std::collections::BTreeMap<String, String> {
    rows.iter()
        .find(|r| want.iter().all(|(k, v)| r.get(*k).map(String::as_str) == Some(*v)))
        .unwrap_or_else(|| panic!("no row {want:?} in {rows:#?}"))
}

fn logs_tail(out: &Path) -> String {
    let mut s = String::new();
    for e in std::fs::read_dir(out.join("logs")).into_iter().flatten().flatten() {
        if e.path().extension().is_some_and(|x| x == "failed") {
            let log = e.path().with_extension("log");
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(20).collect();
            s.push_str(&format!("--- {}\n{}\n", log.display(), tail.into_iter().rev().collect::<Vec<_>>().join("\n")));
        }
    }
    s
}

#[test]
fn smoke_pipeline_leaves_every_table_and_figure() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("repro");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../scripts/reproduce");
    let started = Instant::now();
    let o = Command::new("bash")
        .arg(&script)
        .args(["--budget", "smoke", "--out", out.to_str().unwrap()])
        .env("SEGDOOM", env!("CARGO_BIN_EXE_segdoom"))
        .env("SEGDOOM_MAPS", maps())
        .output()
        .unwrap();
    let seconds = started.elapsed().as_secs_f64();
    let stderr = String::from_utf8_lossy(&o.stderr);
    // The pipeline's progress lines and its time, for whoever reads the CI log.
    #[allow(clippy::print_stderr)]
    {
        eprintln!("{stderr}\nscripts/reproduce --budget smoke took {seconds:.0} s");
    }
    assert!(o.status.success(), "the pipeline failed:\n{stderr}\n{}", logs_tail(&out));
    // Progress lines say which step runs.
    for s in ["train rgb-ss", "evaluate ss on map2 (RT", "bot-only baseline on map3", "memory: rgb-ss", "report"] {
        assert!(stderr.contains(s), "no progress line for {s:?}");
    }

    let report = out.join("report");
    for f in
        ["README.md", "figures/box-map1.png", "figures/box-map2.png", "figures/box-map3.png", "figures/heatmaps.png"]
    {
        let bytes = std::fs::read(report.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        if f.ends_with(".png") {
            assert!(bytes.starts_with(b"\x89PNG") && bytes.len() > 1000, "{f} is no real PNG");
        }
    }
    for t in ["frags", "weapons", "miou", "memory"] {
        let md = std::fs::read_to_string(report.join(format!("tables/{t}.md"))).unwrap();
        assert!(md.contains("thesis"), "{t}.md states no thesis numbers");
        let readme = std::fs::read_to_string(report.join("README.md")).unwrap();
        assert!(readme.contains(&format!("tables/{t}.md")), "README.md does not index {t}");
    }

    // Frags: the bots and every agent on Maps 1-3, GT and (masks) RT, each
    // with the thesis' mean beside ours.
    let frags = csv(&report.join("tables/frags.csv"));
    for map in ["map1", "map2", "map3"] {
        let bots = find(&frags, &[("agent", "bots"), ("map", map)]);
        assert_eq!(bots["status"], "ok", "{bots:?}");
        assert!(!bots["thesis_frags_mean"].is_empty());
        for (agent, inputs) in
            [("rgb", &["gt"][..]), ("ss", &["gt", "rt"]), ("ss4", &["gt", "rt"]), ("rgb-ss", &["gt", "rt"])]
        {
            for input in inputs {
                let r = find(&frags, &[("agent", agent), ("map", map), ("input", input)]);
                assert_eq!((r["status"].as_str(), r["episodes"].as_str()), ("ok", "1"), "{r:?}");
                assert!(r["frags_mean"].parse::<f64>().is_ok() && !r["thesis_frags_mean"].is_empty(), "{r:?}");
            }
        }
    }

    // Weapons: every PPO row of tab:wpn-usage, shares summing to 100.
    let weapons = csv(&report.join("tables/weapons.csv"));
    let thesis_rows = weapons.iter().filter(|r| !r["thesis_shotgun_pct"].is_empty()).count();
    assert_eq!(thesis_rows, 24, "20 PPO and 4 RPPO rows of the thesis");
    for r in weapons.iter().filter(|r| !r["agent"].starts_with("RPPO")) {
        assert_eq!(r["status"], "ok", "{r:?}");
        assert_eq!(r["source"], "recording", "{r:?}");
        let sum: f64 = r["shotgun_pct"].parse::<f64>().unwrap() + r["pistol_pct"].parse::<f64>().unwrap();
        assert!((sum - 100.0).abs() < 0.05, "{r:?}");
    }

    // mIoU: the thesis' five rows, ours and theirs.
    let miou = csv(&report.join("tables/miou.csv"));
    for map in ["map1", "map1-alt-wall", "map1-alt-all", "map2", "map3"] {
        let ours = find(&miou, &[("map", map), ("source", "ours")]);
        assert_eq!(ours["status"], "ok", "{ours:?}");
        assert!(ours["frames"].parse::<u64>().unwrap() > 0, "{ours:?}");
        find(&miou, &[("map", map), ("source", "thesis")]);
    }

    // Memory: Maps 1-3 GT and RT, every thesis column measured.
    let memory = csv(&report.join("tables/memory.csv"));
    for map in ["map1", "map2", "map3"] {
        for input in ["gt", "rt"] {
            for col in ["RGB", "RGB (RLE)", "SS", "SS (RLE)", "SS (RLE-EX)"] {
                let r = find(&memory, &[("map", map), ("input", input), ("thesis_column", col)]);
                assert_eq!(r["status"], "ok", "{r:?}");
                assert!(r["bytes_per_frame"].parse::<f64>().unwrap() > 0.0, "{r:?}");
            }
        }
    }

    // --resume after an interruption in the last stage: every finished step
    // is kept (training not touched), the unfinished one runs, the report is
    // written again.
    let checkpoint = out.join("runs/ss/config.toml");
    let trained = std::fs::metadata(&checkpoint).unwrap().modified().unwrap();
    std::fs::remove_file(out.join("logs/miou-map3.done")).unwrap();
    std::fs::remove_file(out.join("segmenter/map3.json")).unwrap();
    let o = Command::new("bash")
        .arg(&script)
        .args(["--budget", "smoke", "--out", out.to_str().unwrap(), "--resume"])
        .env("SEGDOOM", env!("CARGO_BIN_EXE_segdoom"))
        .env("SEGDOOM_MAPS", maps())
        .output()
        .unwrap();
    let resumed = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "the resumed pipeline failed:\n{resumed}\n{}", logs_tail(&out));
    for kept in ["train-ss", "train-rgb-ss", "dataset", "segmenter-train", "eval-ss-map2-rt", "bots-map1", "miou-map2"]
    {
        assert!(resumed.contains(&format!("kept {kept} ")), "--resume ran {kept} again:\n{resumed}");
    }
    assert!(!resumed.contains("kept miou-map3 "), "--resume kept the step it had not finished:\n{resumed}");
    assert!(out.join("segmenter/map3.json").is_file(), "--resume did not run the unfinished step");
    assert_eq!(std::fs::metadata(&checkpoint).unwrap().modified().unwrap(), trained, "--resume trained again");
    let miou = csv(&report.join("tables/miou.csv"));
    assert_eq!(find(&miou, &[("map", "map3"), ("source", "ours")])["status"], "ok");
    // A finished run is not the budget it is resumed as.
    let o = Command::new("bash")
        .arg(&script)
        .args(["--budget", "short", "--out", out.to_str().unwrap(), "--resume"])
        .env("SEGDOOM", env!("CARGO_BIN_EXE_segdoom"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("is a 'smoke' run"));

    // Last, so a slow run still shows whether everything else holds.
    let limit = std::env::var("SEGDOOM_REPRODUCE_SMOKE_LIMIT_S").ok().and_then(|s| s.parse().ok()).unwrap_or(LIMIT_S);
    assert!(seconds <= limit, "the smoke budget took {seconds:.0} s, over its {limit:.0} s");
}
