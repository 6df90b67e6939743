//! The `segdoom` binary as a user runs it: with an empty environment (no
//! LD_LIBRARY_PATH, no virtualenv), end to end on a real deathmatch.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use prost::Message;

fn segdoom(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_segdoom")).args(args).env_clear().current_dir(cwd).output().expect("run segdoom")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

#[test]
fn help_runs_with_an_empty_environment() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = segdoom(&["--help"], dir.path());
    assert!(out.status.success(), "{}", text(&out));
    for sub in ["schema", "codec"] {
        assert!(text(&out).contains(sub), "{sub} missing from --help");
    }
    let out = segdoom(&["codec", "bench", "--help"], dir.path());
    assert!(text(&out).contains("--frames"), "{}", text(&out));
}

#[test]
fn schema_writes_a_descriptor_set() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("segdoom.fds");
    let out = segdoom(&["schema", "--descriptor-set", path.to_str().expect("utf8")], dir.path());
    assert!(out.status.success(), "{}", text(&out));
    let fds = prost_types::FileDescriptorSet::decode(&*std::fs::read(&path).expect("read")).expect("valid set");
    assert!(fds.file.iter().any(|f| f.package() == "segdoom.v1"));
    let out = segdoom(&["schema", "--descriptor-set", "/nonexistent/dir/x.fds"], dir.path());
    assert!(!out.status.success());
    assert!(text(&out).contains("/nonexistent/dir/x.fds"), "{}", text(&out));
}

#[test]
fn record_then_bench_on_real_map1_frames() {
    let dir = tempfile::tempdir().expect("tempdir");
    let maps = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/maps/segdoom");
    let wad = maps.join("bots_deathmatch_map1.wad");
    let npz = dir.path().join("f.npz");
    let out = segdoom(
        &[
            "codec",
            "record",
            "--wad",
            wad.to_str().expect("utf8"),
            "--frames",
            "120",
            "--out",
            npz.to_str().expect("utf8"),
        ],
        dir.path(),
    );
    assert!(out.status.success(), "record: {}", text(&out));
    let out =
        segdoom(&["codec", "bench", "--frames", npz.to_str().expect("utf8"), "--json", "--repeat", "1"], dir.path());
    assert!(out.status.success(), "bench: {}", text(&out));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json on stdout");
    assert_eq!(doc["frames"], 120);
    let rows = doc["rows"].as_array().expect("rows");
    let find = |codec: &str| rows.iter().find(|r| r["codec"] == codec).unwrap_or_else(|| panic!("{codec} row"));
    let pct = |codec: &str| find(codec)["percent_of_rgb"].as_f64().expect("number");
    let bytes = |codec: &str| find(codec)["bytes_per_frame"].as_f64().expect("number");
    // Sizes are deterministic facts of the codecs, not timings: the thesis
    // layouts hold the numpy anchors' arrays byte for byte plus our varint run
    // count (1-3 bytes), and segv1 must beat both.
    for (ours, numpy) in [("rle", "numpy rle"), ("rle4", "numpy rle-ex")] {
        let extra = bytes(ours) - bytes(numpy);
        assert!((1.0..=3.0).contains(&extra), "{ours} {} vs {numpy} {}", bytes(ours), bytes(numpy));
    }
    assert!(pct("segv1") < pct("rle4") && pct("rle4") < pct("rle"), "{rows:?}");
    assert!((pct("raw") - 100.0 / 3.0).abs() < 1e-9);
    for anchor in ["rle", "zstd", "lz4-block"] {
        assert!(rows.iter().any(|r| r["codec"] == anchor && r["source"] == "sb3-extra-buffers"), "{anchor} anchor");
    }
}

#[test]
fn bad_frame_files_get_clear_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = segdoom(&["codec", "bench", "--frames", "missing.npz"], dir.path());
    assert!(!out.status.success());
    assert!(text(&out).contains("missing.npz") && text(&out).contains("codec record"), "{}", text(&out));
    let junk = dir.path().join("junk.npz");
    std::fs::write(&junk, b"this is not a zip file").expect("write");
    let out = segdoom(&["codec", "bench", "--frames", junk.to_str().expect("utf8")], dir.path());
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(text(&out).contains("junk.npz"), "{}", text(&out));
    assert!(!text(&out).contains("panicked"), "{}", text(&out));
}
