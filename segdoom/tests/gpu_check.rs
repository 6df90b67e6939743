//! `scripts/gpu-check` off the GPU. The borrowed GPU machines have no Rust
//! toolchain, so the script checks its device decode against masks the Rust
//! codec decoded here and carried along (python/gpucheck/fixtures): this
//! test holds that fixture to the codec (encoded frames, spans and mask
//! CRCs), and runs the whole script on the CPU in `--quick` mode with the
//! virtualenv's torch, checking its JSON and table.
//!
//! The fixture is regenerated from a fresh Map 1 recording with
//! `cargo test --release -p segdoom --test gpu_check -- --ignored regenerate`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use segdoom_codec::{MaskCodec, MaskShape, append_spans, encode_mask};
use segdoom_eplog::export::crc32;
use segdoom_proto::v1::EncodedFrame;

mod common;
use common::{bin, maps, text};

const NUM_CLASSES: u32 = 13;
/// Frames in the fixture: enough for batches of 32 and 256 without
/// repeats, ~0.3 MB in all.
const FIXTURE_FRAMES: usize = 256;
/// One frame of every RECORD_EVERY recorded: consecutive steps are near
/// copies.
const RECORD_EVERY: usize = 4;
const SEED: u64 = 0;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn fixture_dir() -> PathBuf {
    root().join("python/gpucheck/fixtures")
}

/// One frame of the fixture.
struct FixtureFrame {
    encoded: Vec<u8>,
    values: Vec<i16>,
    lengths: Vec<i64>,
    crc: u32,
}

fn read_fixture(dir: &Path) -> (serde_json::Value, Vec<FixtureFrame>) {
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("map1-segv1.json")).unwrap()).unwrap();
    let blob = std::fs::read(dir.join(meta["blob"].as_str().unwrap())).unwrap();
    let section = |name: &str| {
        let s = &meta["sections"][name];
        let (off, len) = (s[0].as_u64().unwrap() as usize, s[1].as_u64().unwrap() as usize);
        &blob[off..off + len]
    };
    let (encoded, values, lengths) = (section("encoded"), section("values_i16"), section("lengths_i32"));
    let values: Vec<i16> = values.chunks_exact(2).map(|c| i16::from_le_bytes([c[0], c[1]])).collect();
    let lengths: Vec<i64> =
        lengths.chunks_exact(4).map(|c| i64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]]))).collect();
    let n = meta["frames"].as_u64().unwrap() as usize;
    let (mut e, mut s) = (0, 0);
    let frames = (0..n)
        .map(|i| {
            let len = meta["encoded_bytes"][i].as_u64().unwrap() as usize;
            let count = meta["span_counts"][i].as_u64().unwrap() as usize;
            let f = FixtureFrame {
                encoded: encoded[e..e + len].to_vec(),
                values: values[s..s + count].to_vec(),
                lengths: lengths[s..s + count].to_vec(),
                crc: meta["crc32"][i].as_u64().unwrap() as u32,
            };
            (e, s) = (e + len, s + count);
            f
        })
        .collect();
    assert_eq!((e, s), (encoded.len(), values.len()), "every byte of the blob belongs to a frame");
    (meta, frames)
}

fn segv1_frame(data: Vec<u8>, shape: MaskShape) -> EncodedFrame {
    let template = encode_mask(MaskCodec::Segv1, &vec![0; shape.pixels().unwrap()], shape, NUM_CLASSES).unwrap();
    EncodedFrame { data: data.into(), ..template }
}

#[test]
fn the_fixture_is_what_the_rust_codec_makes_of_its_frames() {
    let (meta, frames) = read_fixture(&fixture_dir());
    let shape = MaskShape::new(meta["height"].as_u64().unwrap() as u32, meta["width"].as_u64().unwrap() as u32);
    assert_eq!((shape, meta["codec"].as_str()), (MaskShape::THESIS, Some("segv1")), "{meta}");
    assert_eq!(frames.len(), FIXTURE_FRAMES);
    let mut out = vec![0u8; shape.pixels().unwrap()];
    let mut classes = [0u64; NUM_CLASSES as usize];
    for (i, f) in frames.iter().enumerate() {
        MaskCodec::Segv1.decode(&f.encoded, shape, NUM_CLASSES, &mut out).unwrap();
        assert_eq!(crc32(&out), f.crc, "frame {i}: the mask's CRC");
        let (mut values, mut lengths) = (Vec::new(), Vec::new());
        assert!(append_spans(&segv1_frame(f.encoded.clone(), shape), &mut values, &mut lengths).unwrap());
        assert_eq!((&values, &lengths), (&f.values, &f.lengths), "frame {i}: the spans");
        for &c in &out {
            classes[c as usize] += 1;
        }
    }
    // Real deathmatch frames: walls, floor and the agent's weapon in every
    // frame, other players and items in some, so the decode sees many classes.
    let present = classes.iter().filter(|&&c| c > 0).count();
    assert!(present >= 6, "classes present in the fixture: {classes:?}");
}

#[test]
fn gpu_check_runs_on_the_cpu() {
    let out = tempfile::tempdir().unwrap();
    let started = Instant::now();
    let o = Command::new("bash")
        .arg(root().join("scripts/gpu-check"))
        .args(["--device", "cpu", "--quick", "--out"])
        .arg(out.path())
        .env("PYTHON", env!("SEGDOOM_PYTHON_EXE"))
        .env_remove("OUT")
        .output()
        .unwrap();
    let seconds = started.elapsed().as_secs_f64();
    assert!(o.status.success(), "scripts/gpu-check: {}", text(&o));
    eprintln!("gpu-check --quick --device cpu: {seconds:.1} s");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("gpu-check.json")).unwrap()).unwrap();
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["quick"], true);
    let check = &r["decode"]["check"];
    assert_eq!((check["equal"].as_u64(), check["frames"].as_u64()), (Some(256), Some(256)), "{check}");
    let positive = |rows: &serde_json::Value, key: &str| {
        rows.as_array().unwrap().iter().all(|row| row[key].as_f64().is_some_and(|v| v.is_finite() && v > 0.0))
    };
    let decode = &r["decode"]["throughput"];
    assert!(!decode.as_array().unwrap().is_empty() && positive(decode, "frames_per_s"), "{decode}");
    let seg = &r["segmenter"];
    let models: Vec<&str> = seg.as_array().unwrap().iter().map(|s| s["model"].as_str().unwrap()).collect();
    assert_eq!(models, ["deeplabv3_mobilenet_v3_large", "deeplabv3_resnet101"], "{seg}");
    assert!(positive(seg, "frames_per_s"), "{seg}");
    let update = &r["update"];
    let cases: Vec<(&str, u64, &str)> = update
        .as_array()
        .unwrap()
        .iter()
        .map(|u| (u["representation"].as_str().unwrap(), u["batch"].as_u64().unwrap(), u["syncs"].as_str().unwrap()))
        .collect();
    assert_eq!(cases, [("ss", 32, "sb3"), ("ss", 32, "none"), ("rgb_ss", 32, "sb3"), ("rgb_ss", 32, "none")]);
    assert!(positive(update, "steps_per_s"), "{update}");
    assert_eq!(r["skipped"], serde_json::json!([]));
    let table = std::fs::read_to_string(out.path().join("gpu-check.md")).unwrap();
    for needle in ["256/256 Map 1 frames equal", "| deeplabv3_resnet101 | fp32 | 1 |", "| rgb_ss | 32 | sb3 |"] {
        assert!(table.contains(needle), "{needle:?} not in the table:\n{table}");
    }
}

/// Rewrites the fixture from a fresh recording of Map 1 (`segdoom codec
/// record`, a seeded random agent against 8 bots): every RECORD_EVERY-th of
/// FIXTURE_FRAMES * RECORD_EVERY frames, encoded with segv1, their spans as
/// the device decode receives them and the CRC-32 of each mask.
/// SEGDOOM_GPU_CHECK_FIXTURE_DIR writes it elsewhere.
#[test]
#[ignore = "rewrites python/gpucheck/fixtures: run by hand (see the module doc)"]
fn regenerate_the_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let npz = dir.path().join("frames.npz");
    let wad = maps().join("bots_deathmatch_map1.wad");
    let recorded = FIXTURE_FRAMES * RECORD_EVERY;
    let o = bin()
        .args(["codec", "record", "--wad"])
        .arg(&wad)
        .args(["--frames", &recorded.to_string(), "--seed", &SEED.to_string(), "--out"])
        .arg(&npz)
        .output()
        .unwrap();
    assert!(o.status.success(), "codec record: {}", text(&o));
    let raw = dir.path().join("ss.u8");
    let o = Command::new(env!("SEGDOOM_PYTHON_EXE"))
        .args([
            "-c",
            "import sys, numpy as np; ss = np.load(sys.argv[1])['ss']; ss.tofile(sys.argv[2]); print(*ss.shape)",
        ])
        .arg(&npz)
        .arg(&raw)
        .output()
        .unwrap();
    assert!(o.status.success(), "reading the npz: {}", text(&o));
    let dims: Vec<u32> = String::from_utf8_lossy(&o.stdout).split_whitespace().map(|d| d.parse().unwrap()).collect();
    assert_eq!(dims[0] as usize, recorded);
    let shape = MaskShape::new(dims[1], dims[2]);
    let pixels = shape.pixels().unwrap();
    let ss = std::fs::read(&raw).unwrap();

    let (mut encoded, mut values, mut lengths) = (Vec::new(), Vec::new(), Vec::new());
    let (mut encoded_bytes, mut span_counts, mut crcs) = (Vec::new(), Vec::new(), Vec::new());
    for mask in ss.chunks_exact(pixels).step_by(RECORD_EVERY) {
        let frame = encode_mask(MaskCodec::Segv1, mask, shape, NUM_CLASSES).unwrap();
        let (mut v, mut l) = (Vec::new(), Vec::new());
        assert!(append_spans(&frame, &mut v, &mut l).unwrap());
        encoded.extend_from_slice(&frame.data);
        encoded_bytes.push(frame.data.len());
        span_counts.push(v.len());
        crcs.push(crc32(mask));
        values.extend(v.iter().flat_map(|x| x.to_le_bytes()));
        lengths.extend(l.iter().flat_map(|&x| i32::try_from(x).unwrap().to_le_bytes()));
    }
    let (e, v) = (encoded.len(), values.len());
    let sections = serde_json::json!({
        "encoded": [0, e],
        "values_i16": [e, v],
        "lengths_i32": [e + v, lengths.len()],
    });
    let mut blob = encoded;
    blob.extend(values);
    blob.extend(lengths);
    let meta = serde_json::json!({
        "format": "segdoom.gpu_check.fixture.v1",
        "codec": "segv1",
        "height": shape.height,
        "width": shape.width,
        "num_classes": NUM_CLASSES,
        "frames": crcs.len(),
        "source": format!(
            "segdoom codec record --wad bots_deathmatch_map1.wad --frames {recorded} --seed {SEED} \
             (8 bots, a seeded random agent): every {RECORD_EVERY}th frame"
        ),
        "regenerate": "cargo test --release -p segdoom --test gpu_check -- --ignored regenerate",
        "about": "blob sections: the segv1 frames' data concatenated; their spans as \
                  segdoom_codec::append_spans gives them (values i16 with -1 = copy of the pixel above, lengths \
                  i32), little-endian; crc32 = zlib.crc32 of each decoded mask (144x256 uint8 class ids)",
        "blob": "map1-segv1.bin",
        "sections": sections,
        "encoded_bytes": encoded_bytes,
        "span_counts": span_counts,
        "crc32": crcs,
    });
    let out = std::env::var_os("SEGDOOM_GPU_CHECK_FIXTURE_DIR").map_or_else(fixture_dir, PathBuf::from);
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("map1-segv1.bin"), &blob).unwrap();
    std::fs::write(out.join("map1-segv1.json"), serde_json::to_string_pretty(&meta).unwrap() + "\n").unwrap();
    eprintln!("wrote {} frames, {} bytes, to {}", meta["frames"], blob.len(), out.display());
}
