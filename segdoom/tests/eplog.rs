//! Episode logs end to end: a real Map 1 deathmatch captured by a real actor,
//! recorded by `segdoom recorder` over loopback zenoh, then read back by the
//! Python `mcap` package (with the schemas in the file), and used by every
//! `segdoom replay` job. And the recorder's faults: `kill -9` loses at most
//! the last second, a full disk (a small tmpfs) ends the file at its last
//! complete chunk, counted, with the publishers unaffected.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use segdoom_eplog::read::LogFile;
use segdoom_proto::v1::EpisodeSummary;
use zenoh::Wait;

mod common;
use common::{bin, free_endpoint, maps, text, wait_for_role};

/// (key, payload) pairs a subscriber saw.
type Received = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

const STEPS: u64 = 150;
/// 280 tics at frame skip 4: 70 agent steps per episode, so 150 steps per
/// env finish two whole episodes.
const TIMEOUT: u32 = 280;

fn actor_config(dir: &Path) -> PathBuf {
    let m = maps();
    let body = format!(
        "run = \"eplog\"\n[actor]\nid = \"cap\"\nenvs = 2\npolicy = \"random\"\ncapture = true\n\n[actor.env]\nkind = \"doom\"\nrepresentation = \"ss\"\n\n\
         [actor.env.game]\nwad = \"{}\"\nbots_cfg = \"{}\"\nepisode_timeout = {TIMEOUT}\n",
        m.join("bots_deathmatch_map1.wad").display(),
        m.join("bots.cfg").display()
    );
    let path = dir.join("actor.toml");
    std::fs::write(&path, body).unwrap();
    path
}

/// Records one short capture session; returns the MCAP file.
fn record(dir: &Path) -> PathBuf {
    let config = actor_config(dir);
    let ep = free_endpoint();
    let logs = dir.join("logs");
    let mut recorder = bin()
        .args(["recorder", "--run", "eplog", "--out", logs.to_str().unwrap(), "--config", config.to_str().unwrap()])
        .args(["--listen", &ep, "--no-multicast-scouting"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_role(&ep, "eplog", "recorder");
    let out = bin()
        .args(["actor", "--config", config.to_str().unwrap(), "--steps", &STEPS.to_string()])
        .args(["--connect", &ep, "--no-multicast-scouting"])
        .output()
        .unwrap();
    assert!(out.status.success(), "actor: {}", text(&out));
    std::thread::sleep(Duration::from_millis(1000));
    Command::new("kill").args(["-TERM", &recorder.id().to_string()]).status().unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while recorder.try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "the recorder did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = recorder.wait_with_output().unwrap();
    assert!(out.status.success(), "recorder: {}", text(&out));
    let files: Vec<PathBuf> = std::fs::read_dir(&logs).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(files.len(), 1, "{files:?}");
    files[0].clone()
}

fn python_reads(file: &Path) -> serde_json::Value {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../python/checks/mcap_interop.py");
    let out = Command::new(env!("SEGDOOM_PYTHON_EXE")).arg(script).arg(file).output().unwrap();
    assert!(out.status.success(), "python mcap reader: {}", text(&out));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn a_recorded_deathmatch_reads_back_everywhere() {
    let dir = tempfile::tempdir().unwrap();
    let file = record(dir.path());
    let file_s = file.to_str().unwrap();

    // Other tools read it, with the schemas stored in the file.
    let py = python_reads(&file);
    assert_eq!(py["counts"]["segdoom.v1.CaptureFrame"], 2 * STEPS, "{}", py["counts"]);
    assert_eq!(py["counts"]["foxglove.CompressedImage"], 2 * 2 * STEPS, "rgb and ss per capture");
    assert!(py["counts"]["segdoom.v1.EpisodeSummary"].as_u64().unwrap() >= 4, "{}", py["counts"]);
    let rgb = &py["images"]["segdoom/eplog/capture/cap/rgb"];
    // The frame as the actor made it: an 8-bit indexed PNG (colour type 3).
    assert_eq!(rgb[0], "png", "{rgb}");
    assert_eq!(
        (rgb[2].as_u64(), rgb[3].as_u64(), rgb[4].as_u64(), rgb[5].as_u64()),
        (Some(256), Some(144), Some(8), Some(3)),
        "{rgb}"
    );
    let ss = &py["images"]["segdoom/eplog/capture/cap/ss"];
    assert_eq!((ss[0].as_str(), ss[5].as_u64()), (Some("png"), Some(3)), "{ss}");
    let meta = &py["metadata"]["segdoom"];
    assert_eq!(meta["run"], "eplog");
    assert!(meta["map"].as_str().unwrap().ends_with("bots_deathmatch_map1.wad"), "{meta}");
    assert!(meta["config"].as_str().unwrap().contains("capture = true"));

    // replay stats agrees with what the actor summarised.
    let out = bin().args(["replay", "stats", "--json", file_s]).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let stats: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let log = LogFile::open(&file).unwrap();
    assert!(log.truncated.is_none());
    let summaries: BTreeMap<(String, u64, u64), EpisodeSummary> = log
        .of_type("segdoom.v1.EpisodeSummary")
        .map(|m| m.decode::<EpisodeSummary>().unwrap())
        .map(|s| ((s.actor_id.clone(), u64::from(s.env_index), s.episode), s))
        .collect();
    let mut compared = 0;
    for e in stats["episodes"].as_array().unwrap().iter().filter(|e| e["complete"] == true) {
        let key =
            (e["actor"].as_str().unwrap().to_string(), e["env"].as_u64().unwrap(), e["episode"].as_u64().unwrap());
        let s = summaries.get(&key).unwrap_or_else(|| panic!("no summary for {key:?}"));
        let f = |k: &str| e[k].as_f64().unwrap();
        assert_eq!(f("frags"), f64::from(s.frags), "{key:?}");
        assert_eq!(f("deaths"), f64::from(s.deaths), "{key:?}");
        assert_eq!(f("damage"), f64::from(s.damage), "{key:?}");
        assert_eq!(e["length"].as_u64().unwrap(), u64::from(s.length), "{key:?}");
        assert!((f("total_reward") - f64::from(s.total_reward)).abs() < 1e-3, "{key:?}");
        let shotgun = s.weapons.iter().filter(|w| w.weapon == 3).map(|w| f64::from(w.share)).sum::<f64>();
        assert!((f("shotgun_share") - shotgun).abs() < 1e-6, "{key:?}");
        // The actor's clock of a first episode starts when its engine does,
        // before stepping begins; the recording's starts at the first frame.
        if key.2 > 0 {
            let ratio = f("steps_per_second") / f64::from(s.steps_per_second);
            assert!((ratio - 1.0).abs() < 0.25, "{key:?}: {} vs {}", f("steps_per_second"), s.steps_per_second);
        }
        assert!(f("steps_per_second") > 0.0);
        compared += 1;
    }
    assert_eq!(compared, 4, "two whole episodes per env");

    // heatmap: a PNG of the map, with positions on it.
    let png = dir.path().join("heat.png");
    let out =
        bin().args(["replay", "heatmap", file_s, "--width", "640", "--out", png.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png).unwrap()));
    let info = decoder.read_info().unwrap().info().clone();
    assert_eq!(info.width, 640);
    assert!(info.height > 100);

    // video: one GIF frame per step of the episode.
    let gif_path = dir.path().join("ep.gif");
    let out = bin()
        .args(["replay", "video", file_s, "--env", "1", "--episode", "0", "--out", gif_path.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let mut d = gif::DecodeOptions::new().read_info(std::fs::File::open(&gif_path).unwrap()).unwrap();
    let mut frames = 0;
    while let Some(f) = d.read_next_frame().unwrap() {
        assert_eq!((f.width, f.height), (512, 144));
        frames += 1;
    }
    let len = summaries[&("cap".to_string(), 1, 0)].length;
    assert_eq!(frames, len);

    // dataset: the RGB + mask pairs, readable as a log.
    let ds = dir.path().join("data.mcap");
    let out =
        bin().args(["replay", "dataset", file_s, "--every", "3", "--out", ds.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let data = LogFile::open(&ds).unwrap();
    assert_eq!(data.of_type("segdoom.v1.CaptureFrame").count() as u64, (2 * STEPS).div_ceil(3));
    assert_eq!(data.messages.len(), data.of_type("segdoom.v1.CaptureFrame").count());
    exports_read_back_with_pillow_and_numpy(dir.path(), &file, &log);

    // publish --same-run: the same messages come back on the bus, under their keys.
    let ep = free_endpoint();
    let config = segdoom_common::bus::BusArgs::loopback(vec![ep.clone()], vec![]).zenoh_config().unwrap();
    let session = zenoh::open(config).wait().unwrap();
    let got: Received = Arc::default();
    let g = got.clone();
    let _sub = session
        .declare_subscriber("segdoom/eplog/**")
        .callback(move |s| g.lock().unwrap().push((s.key_expr().to_string(), s.payload().to_bytes().into_owned())))
        .wait()
        .unwrap();
    let out = bin()
        .args(["replay", "publish", file_s, "--speed", "0", "--same-run", "--connect", &ep, "--no-multicast-scouting"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    std::thread::sleep(Duration::from_millis(500));
    let expected: Vec<(String, Vec<u8>)> = log
        .messages
        .iter()
        .filter(|m| m.message_type.starts_with("segdoom."))
        .map(|m| (m.topic.clone(), m.data.clone()))
        .collect();
    let same = got.lock().unwrap().clone();
    assert_eq!(same.len(), expected.len());
    assert!(same == expected, "replayed messages differ from the recording");
    // By default a replay goes to a run of its own: nothing on the live keys,
    // and the messages say the new run.
    got.lock().unwrap().clear();
    let moved: Received = Arc::default();
    let m = moved.clone();
    let _moved_sub = session
        .declare_subscriber("segdoom/eplog-replay/**")
        .callback(move |s| m.lock().unwrap().push((s.key_expr().to_string(), s.payload().to_bytes().into_owned())))
        .wait()
        .unwrap();
    let out = bin()
        .args(["replay", "publish", file_s, "--speed", "0", "--connect", &ep, "--no-multicast-scouting"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    std::thread::sleep(Duration::from_millis(500));
    assert!(got.lock().unwrap().is_empty(), "a default replay reached the recorded run's keys");
    let moved = moved.lock().unwrap().clone();
    assert_eq!(moved.len(), expected.len());
    let episodes: Vec<EpisodeSummary> = moved
        .iter()
        .filter(|(k, _)| k.starts_with("segdoom/eplog-replay/episode/"))
        .map(|(_, b)| segdoom_proto::decode(b).unwrap())
        .collect();
    assert!(!episodes.is_empty() && episodes.iter().all(|e| e.run_id == "eplog-replay"));
    drop(_moved_sub);
    drop(_sub);
    let _ = session.close().wait();

    // A file cut off mid-chunk reads up to its last complete chunk.
    let bytes = std::fs::read(&file).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let partial = LogFile::open(&cut).unwrap();
    assert!(partial.truncated.is_some());
    assert!(!partial.messages.is_empty() && partial.messages.len() < log.messages.len());
    assert!(log.messages.iter().zip(&partial.messages).all(|(a, b)| a.data == b.data), "a prefix of the messages");
    let out = bin().args(["replay", "stats", cut.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("ends early"), "{}", text(&out));
}

#[test]
fn bad_files_get_errors_that_name_them() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"this is not an mcap file at all").unwrap();
    let out = bin().args(["replay", "stats", junk.to_str().unwrap()]).output().unwrap();
    assert!(!out.status.success());
    assert!(text(&out).contains("junk.mcap") && text(&out).contains("not an MCAP file"), "{}", text(&out));

    // Valid MCAP, but not ours: a schema segdoom does not know, and a
    // channel without a schema.
    for (name, schema) in [("foreign.mcap", Some("acme.Telemetry")), ("schemaless.mcap", None)] {
        let path = dir.path().join(name);
        {
            let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&path).unwrap())).unwrap();
            let schema_id = match schema {
                Some(s) => w.add_schema(s, "protobuf", b"").unwrap(),
                None => 0,
            };
            let ch = w.add_channel(schema_id, "segdoom/x/stats/a", "protobuf", &BTreeMap::new()).unwrap();
            let header = mcap::records::MessageHeader { channel_id: ch, sequence: 0, log_time: 1, publish_time: 1 };
            w.write_to_known_channel(&header, b"\x08\x01").unwrap();
            w.finish().unwrap();
        }
        let out = bin().args(["replay", "stats", path.to_str().unwrap()]).output().unwrap();
        assert!(!out.status.success(), "{name}");
        let t = text(&out);
        assert!(t.contains(name), "{t}");
        let why = if schema.is_some() { "no segdoom message type" } else { "has no schema" };
        assert!(t.contains(why), "{t}");
    }

    // A missing file.
    let out = bin().args(["replay", "stats", "/nonexistent/run.mcap"]).output().unwrap();
    assert!(!out.status.success());
    assert!(text(&out).contains("/nonexistent/run.mcap"), "{}", text(&out));
}

/// `segdoom eval` plays whole episodes, reports their frags, and records
/// them when asked ("capture while evaluating").
#[test]
fn eval_scores_and_records_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let m = maps();
    let config = dir.path().join("train.toml");
    let body = format!(
        "run = \"evaltest\"\n[actor]\nenvs = 2\n[actor.env]\nkind = \"doom\"\nrepresentation = \"ss\"\n\
         [actor.env.game]\nwad = \"{}\"\nbots_cfg = \"{}\"\nepisode_timeout = 140\n",
        m.join("bots_deathmatch_map1.wad").display(),
        m.join("bots.cfg").display()
    );
    std::fs::write(&config, body).unwrap();
    let logs = dir.path().join("logs");
    let csv = dir.path().join("eval.csv");
    let out = bin()
        .args(["eval", "--config", config.to_str().unwrap(), "--random", "--episodes", "3", "--json"])
        .args(["--record", logs.to_str().unwrap(), "--out", csv.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["episodes"], 3);
    assert!(s["frags_mean"].as_f64().unwrap() >= 0.0 && s["deaths_mean"].as_f64().is_some(), "{s}");
    assert_eq!(std::fs::read_to_string(&csv).unwrap().lines().count(), 4, "a header and 3 episodes");
    let files: Vec<PathBuf> = std::fs::read_dir(&logs).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(files.len(), 1);
    let log = LogFile::open(&files[0]).unwrap();
    let ends = log
        .of_type("segdoom.v1.CaptureFrame")
        .filter(|m| m.decode::<segdoom_proto::v1::CaptureFrame>().unwrap().episode_end)
        .count();
    assert!(ends >= 3, "{ends} episode ends recorded");

    // Without --random or --checkpoint it says what is missing.
    let out = bin().args(["eval", "--config", config.to_str().unwrap()]).output().unwrap();
    assert!(!out.status.success());
    assert!(text(&out).contains("--checkpoint RUN_DIR") && text(&out).contains("--random"), "{}", text(&out));
}

/// A message of the fault tests: its sequence number first, then `len - 8`
/// bytes of noise (zstd cannot shrink it, so files fill as planned).
fn numbered(seq: u64, len: usize) -> Vec<u8> {
    let mut x = seq.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut out = seq.to_le_bytes().to_vec();
    out.extend((8..len).map(|_| {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x as u8
    }));
    out
}

fn seq_of(data: &[u8]) -> u64 {
    u64::from_le_bytes(data[..8].try_into().unwrap())
}

/// A `segdoom recorder` of `run` into `out` on a fresh loopback endpoint,
/// live, and a session of our own connected to it.
fn recorder_on(run: &str, out: &Path, log: &Path, extra: &[&str]) -> (std::process::Child, zenoh::Session, String) {
    let ep = free_endpoint();
    let file = std::fs::File::create(log).unwrap();
    let child = bin()
        .args(["recorder", "--run", run, "--out", out.to_str().unwrap(), "--listen", &ep, "--no-multicast-scouting"])
        .args(extra)
        .stdout(Stdio::from(file.try_clone().unwrap()))
        .stderr(Stdio::from(file))
        .spawn()
        .unwrap();
    wait_for_role(&ep, run, "recorder");
    let config = segdoom_common::bus::BusArgs::loopback(vec![], vec![ep.clone()]).zenoh_config().unwrap();
    let session = zenoh::open(config).wait().unwrap();
    (child, session, ep)
}

/// A publisher on `key`, once the recorder's subscription reached it when
/// `subscribed`.
fn publisher<'a>(session: &'a zenoh::Session, key: &str, subscribed: bool) -> zenoh::pubsub::Publisher<'a> {
    let p = session
        .declare_publisher(key.to_string())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while subscribed && !p.matching_status().wait().unwrap().matching() {
        assert!(Instant::now() < deadline, "the recorder never subscribed to {key}");
        std::thread::sleep(Duration::from_millis(20));
    }
    p
}

fn only_file(dir: &Path) -> PathBuf {
    let files: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(files.len(), 1, "{files:?}");
    files[0].clone()
}

/// `kill -9` loses at most the last second (`--flush-s 1`, the default):
/// the file reads to its last complete chunk, which holds everything
/// published until about a second before the kill. Rollout chunks are not
/// recorded unless asked.
#[test]
fn a_killed_recorder_loses_at_most_the_last_second() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let (mut child, session, _ep) = recorder_on("killed", &logs, &dir.path().join("rec.log"), &[]);
    let episodes = publisher(&session, "segdoom/killed/episode/a", true);
    let rollouts = publisher(&session, "segdoom/killed/rollout/a", false);
    let started = Instant::now();
    let mut sent: Vec<(u64, Instant)> = Vec::new();
    for seq in 0..40u64 {
        episodes.put(numbered(seq, 4096)).wait().unwrap();
        rollouts.put(numbered(seq, 4096)).wait().unwrap();
        sent.push((seq, Instant::now()));
        std::thread::sleep(Duration::from_millis(75));
    }
    Command::new("kill").args(["-KILL", &child.id().to_string()]).status().unwrap();
    let killed = Instant::now();
    child.wait().unwrap();
    eprintln!("published for {:.1} s, then kill -9", (killed - started).as_secs_f64());
    let log = LogFile::open(&only_file(&logs)).unwrap();
    assert!(log.truncated.is_some(), "a killed recorder leaves no summary");
    assert!(!log.messages.iter().any(|m| m.topic.contains("/rollout/")), "rollouts recorded by default");
    let got: Vec<u64> =
        log.messages.iter().filter(|m| m.topic == "segdoom/killed/episode/a").map(|m| seq_of(&m.data)).collect();
    assert_eq!(got, (0..got.len() as u64).collect::<Vec<_>>(), "a prefix, in order");
    // Everything published up to 1.5 s before the kill (a second of flush
    // interval, and slack for a loaded machine) is in the file.
    let due = sent.iter().filter(|(_, t)| killed - *t > Duration::from_millis(1500)).count();
    eprintln!("{} of {} messages in the file, {due} due", got.len(), sent.len());
    assert!(got.len() >= due, "{} messages read, {due} were published more than 1.5 s before the kill", got.len());
    drop(episodes);
    drop(rollouts);
    let _ = session.close().wait();
}

/// Unmounts on drop.
struct Mounted(PathBuf);

impl Drop for Mounted {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// A full disk (a 2 MiB tmpfs) ends the file at its last complete chunk:
/// it reads to there, the failure is counted in the recorder's stats, the
/// recorder stays up until stopped and then exits with a clear error, never
/// a panic, and publishing never slowed.
#[test]
fn a_full_disk_ends_the_file_at_its_last_complete_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let disk = dir.path().join("disk");
    std::fs::create_dir(&disk).unwrap();
    let mount = Command::new("mount").args(["-t", "tmpfs", "-o", "size=2m", "tmpfs"]).arg(&disk).output().unwrap();
    if !mount.status.success() {
        eprintln!("SKIPPED: cannot mount a tmpfs (needs root): {}", text(&mount));
        return;
    }
    let _mounted = Mounted(disk.clone());
    let log_path = dir.path().join("rec.log");
    let (child, session, ep) = recorder_on("full", &disk, &log_path, &["--flush-s", "0.2"]);
    let stats: Arc<Mutex<Vec<BTreeMap<String, f64>>>> = Arc::default();
    let seen = stats.clone();
    let _sub = session
        .declare_subscriber("segdoom/full/stats/recorder")
        .callback(move |s| {
            let m: segdoom_proto::v1::ComponentStats = segdoom_proto::decode(&s.payload().to_bytes()).unwrap();
            seen.lock().unwrap().push(m.values.into_iter().collect());
        })
        .wait()
        .unwrap();
    let episodes = publisher(&session, "segdoom/full/episode/a", true);
    // 4 MB in 48 KB messages, 5 every 150 ms: chunks of ~240 KB complete
    // (flushed every 0.2 s) before the 2 MiB run out.
    let started = Instant::now();
    let mut slowest = Duration::ZERO;
    for seq in 0..85u64 {
        let t = Instant::now();
        episodes.put(numbered(seq, 48 << 10)).wait().unwrap();
        slowest = slowest.max(t.elapsed());
        if seq % 5 == 4 {
            std::thread::sleep(Duration::from_millis(150));
        }
    }
    eprintln!("published 85 messages in {:.1} s, slowest put {slowest:?}", started.elapsed().as_secs_f64());
    assert!(slowest < Duration::from_millis(500), "a put waited {slowest:?} for the full disk");
    // The recorder stays live and says what happened in its stats.
    let deadline = Instant::now() + Duration::from_secs(15);
    let last = loop {
        let last = stats.lock().unwrap().last().cloned().unwrap_or_default();
        if last.get("write_errors").copied().unwrap_or(0.0) >= 1.0
            && last.get("dropped_write_failed").copied().unwrap_or(0.0) > 0.0
        {
            break last;
        }
        assert!(Instant::now() < deadline, "no stats with the failure: {last:?}");
        std::thread::sleep(Duration::from_millis(100));
    };
    eprintln!("recorder stats: {last:?}");
    assert_eq!(last["write_errors"], 1.0);
    // And an operator sees it in `segdoom status`.
    let shown =
        bin().args(["status", "--run", "full", "--mode", "peer", "--connect", &ep, "--no-multicast-scouting"]).output();
    let shown = text(&shown.unwrap());
    assert!(shown.contains("write errors 1") && shown.contains("dropped: write_failed"), "{shown}");
    let out = {
        Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
        let mut child = child;
        let deadline = Instant::now() + Duration::from_secs(30);
        while child.try_wait().unwrap().is_none() {
            assert!(Instant::now() < deadline, "the recorder did not stop on SIGTERM");
            std::thread::sleep(Duration::from_millis(50));
        }
        child.wait().unwrap()
    };
    let said = std::fs::read_to_string(&log_path).unwrap();
    assert!(!said.contains("panicked"), "{said}");
    assert!(!out.success(), "a recording cut short exits with an error: {said}");
    assert!(said.contains("the recording stopped early") && said.contains("last complete chunk"), "{said}");
    assert!(said.contains("No space left on device"), "{said}");
    let file = only_file(&disk);
    let log = LogFile::open(&file).unwrap();
    assert!(log.truncated.is_some(), "the file has no summary");
    // (The recorder records its own stats too.)
    let ours: Vec<_> = log.messages.iter().filter(|m| m.topic == "segdoom/full/episode/a").collect();
    let got: Vec<u64> = ours.iter().map(|m| seq_of(&m.data)).collect();
    eprintln!(
        "{} bytes, {} of 85 messages read back: {:?}",
        std::fs::metadata(&file).unwrap().len(),
        got.len(),
        log.truncated
    );
    assert!(got.len() >= 10 && got.len() < 85, "{} messages", got.len());
    assert_eq!(got, (0..got.len() as u64).collect::<Vec<_>>(), "a prefix, in order");
    assert!(ours.iter().all(|m| m.data == numbered(seq_of(&m.data), 48 << 10)), "intact");
    drop(_sub);
    drop(episodes);
    let _ = session.close().wait();
}

/// `replay dataset --format voc|npz` of `file`: Pillow reads the VOC
/// directory and numpy the npz files, and every frame they hold equals the
/// recording's (masks byte for byte, RGB by CRC-32), with the palette the
/// mask colours and the train/val lists a partition of the frames.
fn exports_read_back_with_pillow_and_numpy(dir: &Path, file: &Path, log: &LogFile) {
    let (voc, npz) = (dir.join("voc"), dir.join("npz"));
    for (format, out) in [("voc", &voc), ("npz", &npz)] {
        let o = bin()
            .args(["replay", "dataset", file.to_str().unwrap(), "--every", "3", "--format", format])
            .args(["--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(o.status.success(), "{format}: {}", text(&o));
    }
    // An export never mixes with older files.
    let again = bin()
        .args(["replay", "dataset", file.to_str().unwrap(), "--format", "npz", "--out", npz.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!again.status.success() && text(&again).contains("not an empty directory"), "{}", text(&again));

    let (mut frames, mut masks, mut shape) = (Vec::new(), Vec::new(), (0, 0));
    for m in log.of_type("segdoom.v1.CaptureFrame") {
        let f: segdoom_proto::v1::CaptureFrame = m.decode().unwrap();
        let (Some(rgb), Some(ss)) = (&f.rgb, &f.ss) else { continue };
        shape = (ss.height, ss.width);
        masks.extend(segdoom_eplog::write::decode_frame(ss).unwrap());
        let crc = segdoom_eplog::export::crc32(&segdoom_eplog::write::decode_frame(rgb).unwrap());
        frames.push(serde_json::json!([f.actor_id, f.env_index, f.episode, f.step, crc]));
    }
    let meta = dir.join("expected.json");
    let body = serde_json::json!({ "height": shape.0, "width": shape.1, "frames": frames });
    std::fs::write(&meta, body.to_string()).unwrap();
    let data = dir.join("expected.bin");
    std::fs::write(&data, &masks).unwrap();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../python/checks/dataset_export.py");
    let out = Command::new(env!("SEGDOOM_PYTHON_EXE")).arg(script).args([&voc, &npz, &meta, &data]).output().unwrap();
    assert!(out.status.success(), "python readers: {}", text(&out));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let kept = (2 * STEPS).div_ceil(3);
    for format in ["voc", "npz"] {
        let v = &r[format];
        assert_eq!(v["frames"], kept, "{format}: {v}");
        assert_eq!(v["masks_equal"], kept, "{format}: {v}");
        assert_eq!(v["rgb_equal"], kept, "{format}: {v}");
        assert_eq!(v["unknown_frames"], 0, "{format}: {v}");
        assert_eq!(v["classes_ok"], true, "{format}: {v}");
    }
    let v = &r["voc"];
    assert_eq!(v["modes"], serde_json::json!(["P", "RGB"]), "{v}");
    assert_eq!((&v["palette_ok"], &v["sets_ok"]), (&serde_json::json!(true), &serde_json::json!(true)), "{v}");
    // 100 frames make two 50-frame blocks: at least one is held out, never both.
    assert!(v["val"].as_u64().unwrap() > 0 && v["train"].as_u64().unwrap() >= v["val"].as_u64().unwrap(), "{v}");
    let v = &r["npz"];
    assert_eq!(v["arrays_ok"], true, "{v}");
    assert!(v["files"].as_u64().unwrap() >= 4, "an npz per episode, two whole episodes per env: {v}");
}
