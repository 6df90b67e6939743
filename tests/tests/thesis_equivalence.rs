//! segdoom against the thesis' own Python on real Map 1 frames: the Rust RLE
//! run extraction against the thesis' numpy `rle()`, and the Rust mask builder
//! against masks computed independently with numpy from the same states.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::PyBytes;
use segdoom_actor::game::{DoomGame, GameConfig};
use segdoom_actor::mask::build_mask;
use segdoom_codec::rle;

fn maps_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/maps/segdoom")
}

/// The thesis' numpy `rle()`, as the codec benchmark's anchors run it.
const ANCHORS: &str = include_str!("../../python/checks/codec_anchors.py");

const PY: &str = r#"
import numpy as np
from codec_anchors import thesis_rle

CLASSES = {"ItemFog": 2, "TeleportFog": 3, "BulletPuff": 4, "Blood": 5, "Clip": 6,
           "ShellBox": 7, "Shotgun": 8, "Medikit": 9, "DeadDoomPlayer": 10, "DoomPlayer": 11}

def runs(mask_bytes):
    z, p, v = thesis_rle(np.frombuffer(mask_bytes, dtype=np.uint8))
    return z.astype(np.int64).tolist(), p.astype(np.int64).tolist(), v.astype(np.int64).tolist()

def mask(labels_bytes, h, w, labels):
    # The thesis' construction, written separately from the Rust one.
    lb = np.frombuffer(labels_bytes, dtype=np.uint8).reshape(h, w)
    m = np.zeros((h, w), dtype=np.uint8)
    m[lb == 1] = 1
    for k, (value, name) in enumerate(labels):
        c = 12 if (k == len(labels) - 1 and name == "DoomPlayer") else CLASSES.get(name, 0)
        m[lb == value] = c
    m[h * 120 // 144:] = 0
    return m.tobytes()
"#;

/// The reference module, with `codec_anchors` importable beside it.
fn reference(py: Python<'_>) -> PyResult<Bound<'_, PyModule>> {
    let anchors = PyModule::from_code(py, &std::ffi::CString::new(ANCHORS)?, c"codec_anchors.py", c"codec_anchors")?;
    py.import("sys")?.getattr("modules")?.set_item("codec_anchors", anchors)?;
    PyModule::from_code(py, &std::ffi::CString::new(PY)?, c"ref.py", c"ref")
}

#[test]
fn rust_matches_thesis_python_on_real_frames() {
    let maps = maps_dir();
    assert!(maps.join("bots_deathmatch_map1.wad").is_file(), "thesis maps missing at {}", maps.display());
    let config = GameConfig { seed: Some(3), ..GameConfig::thesis_map(&maps, "bots_deathmatch_map1.wad") };
    let (h, w) = (config.height as usize, config.width as usize);
    let mut game = DoomGame::start(config).expect("start Map 1");
    let mut checked = 0;
    let mut classes_seen = std::collections::BTreeSet::new();
    for step in 0..400 {
        if game.respawn_if_dead().expect("respawn") {
            continue;
        }
        let Some(obs) = game.observe().expect("observe") else { break };
        // The production path: the mask built from ViZDoom's buffer in place.
        let ours = game
            .with_state(|s| {
                let mut m = vec![0u8; h * w];
                build_mask(s.labels_buffer, w, s.labels, &mut m);
                m
            })
            .expect("state")
            .expect("a state");
        classes_seen.extend(ours.iter().copied());
        if step % 4 == 0 {
            let (py_mask, py_runs) = segdoom_pyhost::with_python(|py| {
                let m = reference(py)?;
                let labels: Vec<(u8, String)> = obs.labels.clone();
                let mask: Vec<u8> =
                    m.getattr("mask")?.call1((PyBytes::new(py, &obs.labels_buffer), h, w, labels))?.extract()?;
                let runs: (Vec<i64>, Vec<i64>, Vec<i64>) =
                    m.getattr("runs")?.call1((PyBytes::new(py, &ours),))?.extract()?;
                Ok((mask, runs))
            })
            .expect("python reference");
            assert_eq!(ours, py_mask, "mask differs from the numpy construction at step {step}");
            let r = rle::runs(&ours);
            let as_i64 = |v: &[u32]| v.iter().map(|&x| i64::from(x)).collect::<Vec<_>>();
            assert_eq!(as_i64(&r.lengths), py_runs.0, "lengths at step {step}");
            assert_eq!(as_i64(&r.starts), py_runs.1, "starts at step {step}");
            assert_eq!(r.values.iter().map(|&x| i64::from(x)).collect::<Vec<_>>(), py_runs.2, "values at step {step}");
            checked += 1;
        }
        game.step(if step % 7 == 0 { 0 } else { 9 + step % 9 }).expect("step");
    }
    assert!(checked >= 50, "only {checked} frames checked");
    assert!(
        classes_seen.contains(&1) && classes_seen.contains(&12),
        "walls and the agent's weapon in {classes_seen:?}"
    );
}

#[test]
fn rle_matches_numpy_on_adversarial_masks() {
    let n = 144 * 256;
    let masks: Vec<Vec<u8>> = vec![
        vec![7; n],
        (0..n).map(|i| (i % 13) as u8).collect(),
        (0..n).map(|i| ((i / 256 + i % 256) % 2) as u8).collect(),
        (0..n).map(|i| if i == n - 1 { 12 } else { 0 }).collect(),
        vec![5],
    ];
    for m in masks {
        let r = rle::runs(&m);
        let py: (Vec<i64>, Vec<i64>, Vec<i64>) = segdoom_pyhost::with_python(|py| {
            let module = reference(py)?;
            module.getattr("runs")?.call1((PyBytes::new(py, &m),))?.extract()
        })
        .expect("python");
        assert_eq!(r.lengths.iter().map(|&x| i64::from(x)).collect::<Vec<_>>(), py.0);
        assert_eq!(r.starts.iter().map(|&x| i64::from(x)).collect::<Vec<_>>(), py.1);
        assert_eq!(r.values.iter().map(|&x| i64::from(x)).collect::<Vec<_>>(), py.2);
    }
}
