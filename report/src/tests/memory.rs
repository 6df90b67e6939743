//! The memory table: codec bench JSONs per cell (a directory of them,
//! weighted by frames, or one file), scaled to the thesis' 100,000 frames,
//! in the thesis' layout and codec by codec; a cell without them, or with a
//! malformed one, is missing.

use super::*;

/// A `segdoom codec bench --json` output: (kind, codec, source,
/// bytes_per_frame, percent_of_rgb) rows, and the fps of every row.
fn bench(frames: u64, size: Option<(u32, u32)>, fps: (f64, f64), rows: &[(&str, &str, &str, f64, f64)]) -> String {
    let rows: Vec<_> = rows
        .iter()
        .map(|(kind, codec, source, bytes, pct)| {
            serde_json::json!({
                "kind": kind, "codec": codec, "source": source, "bytes_per_frame": bytes,
                "percent_of_rgb": pct, "encode_fps": fps.0, "decode_fps": fps.1,
            })
        })
        .collect();
    let mut v = serde_json::json!({"frames": frames, "rows": rows});
    if let Some((w, h)) = size {
        v["width"] = w.into();
        v["height"] = h.into();
    }
    v.to_string()
}

#[test]
fn bench_files_are_weighted_by_frames_and_scaled_to_the_thesis_frames() {
    let f = Fixture::new();
    f.put(
        "memory/map1-gt/a.json",
        bench(
            100,
            Some((256, 144)),
            (1000.0, 2000.0),
            &[
                ("rgb", "raw", "segdoom", 110_592.0, 100.0),
                ("rgb", "numpy rle", "thesis", 170_000.0, 153.7),
                ("mask", "raw", "segdoom", 36_864.0, 33.3333),
                ("mask", "numpy rle", "thesis", 1500.0, 1.4),
                ("mask", "zstd", "segdoom", 900.0, 0.8),
            ],
        ),
    );
    f.put(
        "memory/map1-gt/b.json",
        bench(
            300,
            Some((256, 144)),
            (3000.0, 4000.0),
            &[
                ("rgb", "raw", "segdoom", 110_592.0, 100.0),
                ("rgb", "numpy rle", "thesis", 170_000.0, 153.7),
                ("mask", "raw", "segdoom", 36_864.0, 33.3333),
                ("mask", "numpy rle", "thesis", 1100.0, 1.0),
            ],
        ),
    );
    f.put("memory/map1-gt/notes.txt", "not a bench file");
    let r = f.report();
    // (1500 * 100 + 1100 * 300) / 400 = 1200 bytes a frame, 1.2e8 for 100,000 frames.
    let row = r.row("memory", &[("map", "map1"), ("input", "gt"), ("kind", "mask"), ("codec", "numpy rle")]);
    assert_eq!(
        (&*row["frames_measured"], &*row["bytes_per_frame"], &*row["percent_of_rgb"]),
        ("400", "1200.00", "1.1000")
    );
    assert_eq!(
        (&*row["bytes_20_episodes"], &*row["encode_fps"], &*row["decode_fps"]),
        ("120000000", "2500.0", "3500.0")
    );
    assert_eq!(
        (&*row["thesis_column"], &*row["thesis_20_episodes"], &*row["status"]),
        ("SS (RLE)", "151MB (1.4%)", "ok")
    );
    // A codec of one file is weighted by that file's frames only; ours only, no thesis column.
    let zstd = r.row("memory", &[("map", "map1"), ("input", "gt"), ("codec", "zstd")]);
    assert_eq!((&*zstd["bytes_per_frame"], &*zstd["thesis_column"], &*zstd["thesis_20_episodes"]), ("900.00", "", ""));
    assert_eq!(r.csv("memory").iter().filter(|r| r["map"] == "map1" && r["input"] == "gt").count(), 5);
    // The thesis' layout: ours · thesis, and what was not measured.
    let md = r.md_row("memory", &["1 (GT)", "11.1GB (100.0%) · thesis 11GB"]);
    assert_eq!(
        md[2..],
        [
            "17.0GB (153.7%) · thesis 17GB (156.8%)",
            "3.7GB (33.3%) · thesis 3.6GB (33.3%)",
            "120MB (1.1%) · thesis 151MB (1.4%)",
            "not measured · thesis 126MB (1.2%)",
            "400 of 256x144",
        ]
    );
    assert_eq!(
        r.md_row("memory", &["1 (GT)", "mask", "numpy rle", "thesis"])[4..],
        ["1200.0", "1.10", "120MB", "2500"]
    );
    assert_eq!(r.md_row("memory", &["1 (GT)", "mask", "zstd", "segdoom"])[4..], ["900.0", "0.80", "90MB", "1000"]);
    assert_eq!(r.why("memory", "SS (RLE-EX) on 1 (GT)"), "no mask numpy rle-ex (thesis) row in the codec bench output");
    r.assert_noted("memory", "SS (RLE-EX) on 1 (GT)");
    assert!(
        r.written
            .missing
            .iter()
            .all(|m| m.table != "memory" || !m.cell.ends_with("on 1 (GT)") || m.cell.starts_with("SS (RLE-EX)"))
    );
}

#[test]
fn one_bench_file_may_stand_for_a_cell_and_frame_less_files_are_left_out() {
    let f = Fixture::new();
    f.put(
        "memory/map2-rt.json",
        bench(
            50,
            None,
            (10.0, 20.0),
            &[("rgb", "raw", "segdoom", 57_600.0, 100.0), ("mask", "numpy rle-ex", "thesis", 400.0, 0.6944)],
        ),
    );
    f.put("memory/map3-rt/a.json", bench(0, Some((1, 1)), (1.0, 1.0), &[("rgb", "raw", "segdoom", 1.0, 100.0)]));
    f.put(
        "memory/map3-rt/b.json",
        bench(10, Some((160, 120)), (1.0, 1.0), &[("rgb", "raw", "segdoom", 57_600.0, 100.0)]),
    );
    let r = f.report();
    let md = r.md_row("memory", &["2 (RT)", "5.8GB (100.0%) · thesis 11GB"]);
    assert_eq!(md[5..], ["40MB (0.7%) · thesis 129MB (1.2%)", "50"]);
    assert_eq!(md[3], "not measured · thesis 3.5GB (33.3%)");
    assert_eq!(r.why("memory", "SS on 2 (RT)"), "no mask raw (segdoom) row in the codec bench output");
    assert_eq!(r.why("memory", "RGB (RLE) on 2 (RT)"), "no rgb numpy rle (thesis) row in the codec bench output");
    let row = r.row("memory", &[("map", "map2"), ("input", "rt"), ("codec", "numpy rle-ex")]);
    assert_eq!(
        (&*row["bytes_20_episodes"], &*row["thesis_column"], &*row["frames_measured"]),
        ("40000000", "SS (RLE-EX)", "50")
    );
    // The frame-less file counts neither frames nor bytes nor size.
    let row = r.row("memory", &[("map", "map3"), ("input", "rt"), ("codec", "raw")]);
    assert_eq!((&*row["frames_measured"], &*row["bytes_per_frame"]), ("10", "57600.00"));
    assert_eq!(r.md_row("memory", &["3 (RT)", "5.8GB (100.0%) · thesis 11GB"])[6], "10 of 160x120");
}

#[test]
fn a_cell_without_bench_output_is_missing_with_every_codec() {
    let f = Fixture::new();
    let r = f.report();
    assert_eq!(r.why("memory", "every codec on 2 (GT)"), "neither memory/map2-gt/ nor memory/map2-gt.json exists");
    r.assert_noted("memory", "every codec on 2 (GT)");
    assert_eq!(r.written.missing.iter().filter(|m| m.table == "memory").count(), 6);
    let rows: Vec<_> = r.csv("memory").into_iter().filter(|r| r["map"] == "map2" && r["input"] == "gt").collect();
    let cols: Vec<_> =
        rows.iter().map(|r| (&*r["thesis_column"], &*r["thesis_20_episodes"], &*r["bytes_per_frame"])).collect();
    assert_eq!(
        cols,
        [
            ("RGB", "11GB", ""),
            ("RGB (RLE)", "16GB (150.8%)", ""),
            ("SS", "3.5GB (33.3%)", ""),
            ("SS (RLE)", "172MB (1.6%)", ""),
            ("SS (RLE-EX)", "143MB (1.4%)", "")
        ]
    );
    assert!(rows.iter().all(|r| r["status"] == "missing: neither memory/map2-gt/ nor memory/map2-gt.json exists"));
    assert_eq!(r.csv("memory").len(), 30);
    let md = r.md_row("memory", &["2 (GT)"]);
    assert_eq!(
        md[1..],
        [
            "missing · thesis 11GB",
            "missing · thesis 16GB (150.8%)",
            "missing · thesis 3.5GB (33.3%)",
            "missing · thesis 172MB (1.6%)",
            "missing · thesis 143MB (1.4%)",
            ""
        ]
    );
}

#[test]
fn a_malformed_bench_file_is_missing_with_what_is_wrong() {
    let f = Fixture::new();
    f.put("memory/map1-gt/good.json", bench(10, None, (1.0, 1.0), &[("rgb", "raw", "segdoom", 1.0, 100.0)]));
    let garbage = f.put("memory/map1-gt/x.json", "garbage");
    let no_rows = f.put("memory/map1-rt.json", r#"{"frames": 5}"#);
    std::fs::create_dir_all(f.input().join("memory/map2-gt")).unwrap();
    f.put("memory/map3-rt/a.json", bench(0, None, (1.0, 1.0), &[("rgb", "raw", "segdoom", 1.0, 100.0)]));
    let binary = f.put("memory/map3-gt/b.json", [0xff, 0xfe, 0xfd]);
    let r = f.report();
    let why = r.why("memory", "every codec on 1 (GT)");
    assert!(why.starts_with(&format!("{}: not JSON: ", garbage.display())), "{why}");
    assert_eq!(r.why("memory", "every codec on 1 (RT)"), format!("{}: no \"rows\"", no_rows.display()));
    assert_eq!(
        r.why("memory", "every codec on 2 (GT)"),
        format!("no codec bench JSON in {}", f.input().join("memory/map2-gt").display())
    );
    assert_eq!(r.why("memory", "every codec on 3 (RT)"), "the codec bench files hold no frames");
    assert!(r.why("memory", "every codec on 3 (GT)").starts_with(&format!("{}: ", binary.display())));
    for cell in ["every codec on 1 (GT)", "every codec on 1 (RT)", "every codec on 2 (GT)", "every codec on 3 (RT)"] {
        r.assert_noted("memory", cell);
    }
    let rows: Vec<_> = r.csv("memory").into_iter().filter(|r| r["map"] == "map1" && r["input"] == "rt").collect();
    assert_eq!(rows.len(), 5);
    assert!(
        rows.iter().all(|r| r["status"] == format!("missing: {}: no \"rows\"", no_rows.display())
            && r["bytes_per_frame"].is_empty())
    );
}
