//! The segmentation service end to end, with real parts: frames of real Map 1
//! deathmatches recorded by `segdoom eval --record`, DeepLabV3 (the small
//! backbone) trained on them by `segdoom segmenter train` and scored on frames
//! of another game by `segdoom segmenter eval`; `segdoom segmenter serve` (a
//! converted torchvision MobileNetV3-Large model) answering real actors with
//! `ss_source = "model"` over loopback zenoh.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prost::Message;
use segdoom_proto::v1::{EpisodeSummary, SegmentReply, SegmentRequest};
use zenoh::Wait;

mod common;
use common::{bin, free_endpoint, maps, text, wait_for_role};

fn game_section(timeout: u32) -> String {
    let m = maps();
    format!(
        "wad = \"{}\"\nbots_cfg = \"{}\"\nepisode_timeout = {timeout}\n",
        m.join("bots_deathmatch_map1.wad").display(),
        m.join("bots.cfg").display()
    )
}

/// Plays `episodes` random-policy episodes of Map 1 (the thesis game: 256x144,
/// 150 s, 8 bots) on 2 envs and records them; returns the recording's
/// directory. (2 episodes: ~2,500 frames.)
fn record(dir: &Path, name: &str, episodes: u32, seed: u64) -> PathBuf {
    let config = dir.join(format!("{name}.toml"));
    let body = format!(
        "run = \"segrec\"\n[actor]\nenvs = 2\n[actor.env]\nkind = \"doom\"\nrepresentation = \"ss\"\n\
         [actor.env.game]\n{}",
        game_section(5250)
    );
    std::fs::write(&config, body).unwrap();
    let logs = dir.join(name);
    let out = bin()
        .args(["eval", "--config", config.to_str().unwrap(), "--random", "--json"])
        .args(["--episodes", &episodes.to_string(), "--seed", &seed.to_string(), "--record", logs.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    logs
}

fn json(out: &Output) -> serde_json::Value {
    assert!(out.status.success(), "{}", text(out));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", text(out)))
}

/// IoU of a class in a `segmenter eval --json` row.
fn iou(row: &serde_json::Value, class: &str) -> f64 {
    let cells = row["iou"].as_array().unwrap();
    let cell = cells.iter().find(|c| c[0] == class).unwrap();
    cell[1].as_f64().unwrap_or(f64::NAN)
}

/// A few minutes of training a small model (`--backbone small`, 10 epochs)
/// on recorded Map 1 frames reach IoU >= 0.9 on Floor/Ceiling and Wall on
/// frames of another game (another seed). The run stops early
/// (`--max-minutes`) and `--resume` finishes it. Training is bounded by
/// epochs, not time, so a busy machine makes it slower, never worse.
#[test]
fn a_model_trained_on_recorded_frames_segments_new_games() {
    let dir = tempfile::tempdir().unwrap();
    let train_logs = record(dir.path(), "train", 2, 11);
    let test_logs = record(dir.path(), "test", 1, 977);
    let out_dir = dir.path().join("model");
    let train = |extra: &[&str]| {
        bin()
            .args(["segmenter", "train", "--data", train_logs.to_str().unwrap(), "--out", out_dir.to_str().unwrap()])
            .args(["--backbone", "small", "--lr", "2e-3", "--lr-end", "1e-4"])
            .args(["--epochs", "10", "--device", "cpu", "--threads", "2", "--json"])
            .args(extra)
            .output()
            .unwrap()
    };
    let started = Instant::now();
    let first = json(&train(&["--max-minutes", "0.3"]));
    assert_eq!(first["stopped_early"], true, "{first}");
    let steps = first["steps"].as_u64().unwrap();
    assert!(steps > 0, "{first}");
    for f in ["model.safetensors", "checkpoint/state.json", "checkpoint/optimizer.safetensors"] {
        assert!(out_dir.join(f).exists(), "{f}");
    }
    // Starting over in the same directory is refused; --resume continues the step count to the end.
    let again = train(&[]);
    assert!(!again.status.success() && text(&again).contains("--resume"), "{}", text(&again));
    let report = json(&train(&["--resume"]));
    eprintln!("trained in {:.0} s: {report}", started.elapsed().as_secs_f64());
    assert_eq!((report["stopped_early"].as_bool(), report["epochs"].as_u64()), (Some(false), Some(10)), "{report}");
    assert!(report["steps"].as_u64().unwrap() > steps, "{report}");
    let metrics = std::fs::read_to_string(out_dir.join("metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 11, "a header and one row per epoch: {metrics}");
    assert!(out_dir.join("best.safetensors").exists());
    assert!(std::fs::read_dir(out_dir.join("tb")).unwrap().count() > 0, "TensorBoard events");

    let eval = bin()
        .args(["segmenter", "eval", "--model", out_dir.join("model.safetensors").to_str().unwrap()])
        .args(["--data", test_logs.to_str().unwrap(), "--device", "cpu", "--json"])
        .output()
        .unwrap();
    let row = json(&eval);
    eprintln!("on another game: {row}");
    let (floor, wall) = (iou(&row, "Floor/Ceiling"), iou(&row, "Wall"));
    assert!(floor >= 0.9 && wall >= 0.9, "Floor/Ceiling {floor:.3}, Wall {wall:.3}: {row}");
    assert!(row["frames"].as_u64().unwrap() > 500);
    // The table prints the thesis' columns beside its Map 1 row.
    let table = bin()
        .args(["segmenter", "eval", "--model", out_dir.to_str().unwrap(), "--data", test_logs.to_str().unwrap()])
        .args(["--split", "val", "--device", "cpu"])
        .output()
        .unwrap();
    assert!(table.status.success(), "{}", text(&table));
    let t = String::from_utf8_lossy(&table.stdout);
    assert!(t.contains("Floor.") && t.contains("DoomP.") && t.contains("0.846"), "{t}");

    // The "RT" evaluation: `segdoom eval --segmenter` serves the model on
    // its own bus and acts on its masks; their online mIoU is close to the
    // recorded frames' (a random-policy game, as both recordings were).
    let config = dir.path().join("rt.toml");
    let body = format!(
        "run = \"rt\"\n[actor]\nenvs = 2\n[actor.env]\nkind = \"doom\"\nrepresentation = \"ss\"\n\
         [actor.env.game]\n{}",
        game_section(350)
    );
    std::fs::write(&config, body).unwrap();
    let rt = bin()
        .args(["eval", "--config", config.to_str().unwrap(), "--random", "--episodes", "2", "--json"])
        .args(["--segmenter", out_dir.to_str().unwrap(), "--seed", "5"])
        .output()
        .unwrap();
    let rt = json(&rt);
    eprintln!("RT evaluation: {rt}");
    let (online, offline) = (rt["online_miou"].as_f64(), row["miou"].as_f64().unwrap());
    assert!(online.is_some_and(|m| (m - offline).abs() < 0.15), "online mIoU {online:?}, recorded frames' {offline}");
}

/// Episode summaries a subscriber saw.
type Summaries = Arc<Mutex<Vec<EpisodeSummary>>>;

fn spawn_service(model: &Path, endpoint: &str, run: &str) -> Child {
    bin()
        .args(["segmenter", "serve", "--model", model.to_str().unwrap(), "--backbone", "mobilenet_v3_large"])
        .args(["--run", run, "--max-batch", "32", "--max-wait-ms", "30", "--device", "cpu", "--json"])
        .args(["--stats-interval-s", "1", "--listen", endpoint, "--no-multicast-scouting"])
        // The actors wait 20 s for a mask (a CPU is slow): requests may too.
        .args(["--request-timeout-ms", "15000"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn actor_config(dir: &Path, name: &str, run: &str, timeout_s: f64) -> PathBuf {
    let body = format!(
        "run = \"{run}\"\n[actor]\nid = \"{name}\"\nenvs = 2\npolicy = \"random\"\nmax_restarts = 1\n\n[actor.env]\nkind = \"doom\"\n\
         representation = \"ss\"\nss_source = \"model\"\nsegment_timeout_s = {timeout_s}\n\n[actor.env.game]\n{}",
        game_section(120)
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, body).unwrap();
    path
}

fn stop(child: Child) -> Output {
    Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut child = child;
    while child.try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "the service did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    }
    child.wait_with_output().unwrap()
}

/// `segmenter serve` answers two real actors with `ss_source = "model"`,
/// batching their concurrent requests; it answers a direct request with masks
/// of the frame's shape and class range, and a malformed one with an error.
#[test]
fn the_service_answers_real_actors_and_batches_them() {
    let dir = tempfile::tempdir().unwrap();
    // A randomly initialised torchvision model (what a user converts).
    let model = dir.path().join("tv.safetensors");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../python/segmenter/export_torchvision.py");
    let out = Command::new(env!("SEGDOOM_PYTHON_EXE"))
        .arg(script)
        .arg(&model)
        .args(["--arch", "mobilenet_v3_large"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let ep = free_endpoint();
    let run = "segserve";
    let service = spawn_service(&model, &ep, run);
    wait_for_role(&ep, run, "segmenter");

    let mut config = zenoh::Config::default();
    config.insert_json5("mode", "\"peer\"").unwrap();
    config.insert_json5("connect/endpoints", &format!("[\"{ep}\"]")).unwrap();
    config.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let session = zenoh::open(config).wait().unwrap();
    let summaries: Summaries = Arc::default();
    let seen = summaries.clone();
    let _sub = session
        .declare_subscriber(format!("segdoom/{run}/episode/**"))
        .callback(move |s| seen.lock().unwrap().push(EpisodeSummary::decode(&*s.payload().to_bytes()).unwrap()))
        .wait()
        .unwrap();

    // Two actors at once, 2 envs each, one 30-step episode per env.
    let actors: Vec<Child> = ["seg-a", "seg-b"]
        .iter()
        .map(|name| {
            let config = actor_config(dir.path(), name, run, 20.0);
            bin()
                .args(["actor", "--config", config.to_str().unwrap(), "--steps", "30"])
                .args(["--connect", &ep, "--no-multicast-scouting"])
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for a in actors {
        let out = a.wait_with_output().unwrap();
        assert!(out.status.success(), "actor: {}", text(&out));
    }

    // A direct request: one 256x144 frame in, one mask of that shape out.
    let rgb: Vec<u8> = (0..144 * 256 * 3).map(|i| (i % 251) as u8).collect();
    let frame = segdoom_codec::encode_image(segdoom_codec::ImageCodec::Lz4, &rgb, 144, 256, 3).unwrap();
    let ask = |payload: Vec<u8>| {
        let replies = session
            .get(format!("segdoom/{run}/segment"))
            .payload(payload)
            .timeout(Duration::from_secs(20))
            .wait()
            .unwrap();
        let reply = replies.recv().unwrap();
        SegmentReply::decode(&*reply.result().unwrap().payload().to_bytes()).unwrap()
    };
    let r = ask(SegmentRequest { actor_id: "test".into(), request_id: 42, rgb: vec![frame] }.encode_to_vec());
    assert_eq!((r.request_id, r.error.as_str(), r.masks.len()), (42, "", 1));
    let m = &r.masks[0];
    assert_eq!((m.height, m.width, m.channels, m.num_classes), (144, 256, 1, 13));
    let mut mask = vec![0u8; 144 * 256];
    segdoom_codec::decode_frame(m, &mut mask).unwrap();
    assert!(mask.iter().all(|&c| c < 13));
    assert!(mask[120 * 256..].iter().all(|&c| c == 0), "the status bar is class 0");
    let bad = ask(b"\x08\x01\x12\x03abc".to_vec());
    assert!(!bad.error.is_empty(), "a malformed request gets an error reply");

    let summaries = summaries.lock().unwrap().clone();
    assert!(summaries.len() >= 4, "{} summaries", summaries.len());
    for s in &summaries {
        let m = s.online_miou.expect("served masks with ground truth: online mIoU");
        assert!((0.0..=1.0).contains(&m), "{m}");
    }
    drop(_sub);
    let _ = session.close().wait();
    let out = stop(service);
    assert!(out.status.success(), "service: {}", text(&out));
    let report: serde_json::Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", text(&out)));
    eprintln!("service: {report}");
    // 2 actors x 2 envs x (30 steps + first observations) frames, and the direct one.
    assert!(report["frames"].as_u64().unwrap() > 4 * 30, "{report}");
    assert!(report["errors"].as_u64().unwrap() >= 1, "{report}");
    assert!(report["multi_actor_batches"].as_u64().unwrap() > 0, "no batch held both actors' frames: {report}");
    assert!(report["mean_batch"].as_f64().unwrap() > 1.5, "{report}");
}

/// Without a service, an actor with `ss_source = "model"` stops with a
/// message that says what to start.
#[test]
fn an_actor_without_a_service_says_what_to_start() {
    let dir = tempfile::tempdir().unwrap();
    let ep = free_endpoint();
    let config = actor_config(dir.path(), "lonely", "nosegmenter", 0.3);
    // Output to a file, not a pipe: the test waits for the actor, not for
    // every process that might inherit its stdout (an engine it orphaned
    // once did, and a pipe would have hung here).
    let log = dir.path().join("lonely.log");
    let file = std::fs::File::create(&log).unwrap();
    let mut actor = bin()
        .args(["actor", "--config", config.to_str().unwrap(), "--steps", "5"])
        .args(["--listen", &ep, "--no-multicast-scouting"])
        .stdout(Stdio::from(file.try_clone().unwrap()))
        .stderr(Stdio::from(file))
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    let status = loop {
        if let Some(status) = actor.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "the actor did not give up");
        std::thread::sleep(Duration::from_millis(50));
    };
    let out = std::fs::read_to_string(&log).unwrap();
    assert!(!status.success());
    assert!(out.contains("segmenter serve"), "{out}");
}
