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
    for sub in ["schema", "codec", "actor", "bench"] {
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
    // The thesis' RLE on RGB frames too (its tab:mem-cmp "RGB (RLE)"):
    // colour runs are short, so it costs many times the mask's.
    let rgb_rle = rows
        .iter()
        .find(|r| r["kind"] == "rgb" && r["codec"] == "numpy rle" && r["source"] == "thesis")
        .expect("rgb numpy rle row");
    assert!(rgb_rle["bytes_per_frame"].as_f64().expect("number") > 10.0 * bytes("numpy rle"), "{rgb_rle}");
    assert!((pct("raw") - 100.0 / 3.0).abs() < 1e-9);
    // Every RGB codec is also read as channel planes, from the same bytes.
    let rgb_bytes = |c: &str| {
        let rgb = rows.iter().find(|r| r["kind"] == "rgb" && r["codec"] == c).unwrap_or_else(|| panic!("rgb {c}"));
        assert_eq!(find(&format!("{c} (planes)"))["bytes_per_frame"], rgb["bytes_per_frame"], "{c}");
        rgb["bytes_per_frame"].as_f64().expect("number")
    };
    for c in ["raw", "lz4", "lz4-planar", "png"] {
        rgb_bytes(c);
    }
    // Real Doom frames have at most 256 colours: an indexed PNG is lossless
    // (the bench checks every decode) and much smaller than lz4-planar (0.43x
    // on Map 1 random play; an RGB PNG, what > 256 colours would make, is
    // larger than lz4-planar).
    assert!(
        rgb_bytes("png") < 0.6 * rgb_bytes("lz4-planar"),
        "png {} lz4-planar {}",
        rgb_bytes("png"),
        rgb_bytes("lz4-planar")
    );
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

/// Pids of live (not zombie) `vizdoom` processes whose parent is `parent`.
fn engines_of(parent: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").expect("/proc").flatten() {
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else { continue };
        let Some((head, rest)) = stat.rsplit_once(") ") else { continue };
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let Some((pid, comm)) = head.split_once(" (") else { continue };
        if comm == "vizdoom" && fields.get(1) == Some(&parent.to_string().as_str()) && fields[0] != "Z" {
            out.push(pid.parse().expect("pid"));
        }
    }
    out
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .is_ok_and(|s| s.rsplit_once(") ").is_some_and(|(_, rest)| !rest.starts_with('Z')))
}

#[test]
fn actor_stops_cleanly_on_sigterm() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().expect("tempdir");
    let mut child = Command::new(env!("CARGO_BIN_EXE_segdoom"))
        .args(["actor", "--envs", "2", "--run", "sigterm", "--no-multicast-scouting"])
        .env_clear()
        .env("SEGDOOM_LOG", "info")
        .current_dir(dir.path())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn the actor");
    let stderr = child.stderr.take().expect("stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let mut log = Vec::new();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while !log.iter().any(|l: &String| l.contains("until weights arrive")) {
        assert!(std::time::Instant::now() < deadline, "the actor did not start: {log:#?}");
        if let Ok(line) = rx.recv_timeout(std::time::Duration::from_millis(100)) {
            log.push(line);
        }
    }
    // Let it play a moment, then stop it as a user or an orchestrator would.
    std::thread::sleep(std::time::Duration::from_secs(2));
    let engines = engines_of(child.id());
    assert_eq!(engines.len(), 2, "one engine per env: {engines:?}");
    Command::new("kill").args(["-TERM", &child.id().to_string()]).status().expect("kill");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait") {
            break status;
        }
        assert!(std::time::Instant::now() < deadline, "the actor did not stop within 30 s of SIGTERM");
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    log.extend(rx.try_iter());
    assert!(status.success(), "exit {status}: {log:#?}");
    assert!(log.iter().any(|l| l.contains("actor stopped")), "{log:#?}");
    std::thread::sleep(std::time::Duration::from_millis(500));
    let left: Vec<u32> = engines.into_iter().filter(|&p| alive(p)).collect();
    assert!(left.is_empty(), "engine processes left behind: {left:?}");
}

#[test]
fn actor_config_errors_name_the_file_and_field() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = dir.path().join("actor.toml");
    std::fs::write(&cfg, "[actor]\nenvs = 2\nchunk_step = 64\n").expect("write");
    let out = segdoom(&["actor", "--config", cfg.to_str().expect("utf8")], dir.path());
    assert!(!out.status.success());
    let t = text(&out);
    assert!(t.contains("actor.toml") && t.contains("chunk_step"), "{t}");
    let out = segdoom(&["actor", "--run", "no/slashes"], dir.path());
    assert!(!out.status.success() && text(&out).contains("no/slashes"), "{}", text(&out));
    let out = segdoom(&["bench", "actor", "--rows", "quake"], dir.path());
    assert!(!out.status.success() && text(&out).contains("quake"), "{}", text(&out));
}

#[test]
fn bench_actor_reports_rates_and_wire_bytes() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = segdoom(
        &[
            "bench",
            "actor",
            "--steps",
            "150",
            "--repeat",
            "1",
            "--rows",
            "random,ss,ss_int8",
            "--check-steps",
            "40",
            "--json",
        ],
        &root,
    );
    assert!(out.status.success(), "{}", text(&out));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert!(doc["wad"].as_str().expect("wad").ends_with("bots_deathmatch_map1.wad"), "the thesis Map 1 by default");
    let rows = doc["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 4);
    for r in rows {
        assert!(r["steps_per_second"].as_f64().expect("rate") > 10.0, "{r}");
    }
    assert!(rows[0]["wire_bytes_per_step"].is_null(), "the raw loop publishes nothing");
    let ss = rows[2]["wire_bytes_per_step"].as_f64().expect("bytes");
    assert!(ss > 50.0 && ss < 1024.0, "SS costs {ss} B per agent step on the wire");
    // The ceiling, measured in the same run: a matmul peak, the network's
    // FLOPs (70.3 M for SS at 144x256), and the achieved share of it.
    let peak = doc["gemm_flops_per_second"].as_f64().expect("peak");
    assert!(peak > 1e9 && peak < 1e14, "matmul peak {peak}");
    assert!(doc["engine_ms_per_batch"].as_f64().expect("engine") > 0.0);
    // The peak is the machine's (every core), whatever the actor runs on.
    let (peak_threads, acting) = (doc["peak_threads"].as_u64().expect("cores"), doc["torch_threads"].as_u64());
    assert!(acting.is_some_and(|t| t >= 1 && t <= peak_threads), "{acting:?} of {peak_threads}");
    assert!(rows[0]["ceiling_steps_per_second"].is_null(), "the raw loop is the baseline");
    let raw = rows[0]["steps_per_second"].as_f64().expect("raw");
    let flops = rows[2]["forward_flops"].as_f64().expect("flops");
    assert!((flops / 1e6 - 70.3).abs() < 0.1, "SS network: {flops} FLOPs");
    assert!(rows[2]["forward_ms"].as_f64().expect("forward ms") > 0.0);
    assert_eq!(rows[1]["forward_flops"].as_f64(), Some(0.0), "the random policy runs no network");
    // The int8 row acts, and is checked against float32 on the game's
    // observations (the seeded network here: no --policy).
    assert!(rows[3]["name"].as_str().expect("name").contains("int8"));
    let checks = doc["int8_checks"].as_array().expect("int8 checks");
    assert_eq!(checks.len(), 1);
    let a = &checks[0]["agreement"];
    assert_eq!(a["samples"].as_u64(), Some(40));
    let (kl, argmax) = (a["mean_kl"].as_f64().expect("kl"), a["argmax"].as_f64().expect("argmax"));
    assert!((0.0..1e-3).contains(&kl) && argmax > 0.5 && argmax <= 1.0, "{a}");
    assert!(checks[0]["policy"].as_str().expect("policy").contains("seeded"));
    for r in &rows[1..] {
        let ceiling = r["ceiling_steps_per_second"].as_f64().expect("ceiling");
        assert!(ceiling > 0.0 && ceiling <= raw * (1.0 + 1e-9), "a ceiling above the raw loop: {r}");
        let share = r["of_ceiling"].as_f64().expect("share");
        let rate = r["steps_per_second"].as_f64().expect("rate");
        assert!(share > 0.0 && (share - rate / ceiling).abs() < 1e-9, "{r}");
    }
}

#[test]
fn bench_learner_profiles_sb3_and_times_the_recurrent_update() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let small = ["--envs", "1", "--rollout-steps", "64", "--samples", "64", "--batch", "32", "--repeat", "1", "--json"];
    let out = segdoom(&[&["bench", "learner", "--profile", "--recurrent"][..], &small[..]].concat(), &root);
    assert!(out.status.success(), "{}", text(&out));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let peak = doc["gemm_flops_per_second"].as_f64().expect("peak");
    assert!(peak > 1e9 && peak < 1e14, "matmul peak {peak}");
    let rows = doc["throughput"].as_array().expect("rows");
    assert_eq!(rows.len(), 2, "SS and RGB+SS");
    for r in rows {
        // Our update's rate in FLOP/s: 3x the forward FLOPs per sample.
        let flops = r["segdoom_flops_per_second"].as_f64().expect("flops");
        let rate = r["segdoom_samples_per_second"].as_f64().expect("rate");
        assert!(flops > 0.0 && flops < peak * 1.5 && (flops / rate / 3.0 - 70.3e6).abs() < 11e6, "{r}");
        // SB3's time in the shared kernels: some, and less than all of it.
        let p = &r["sb3_profile"];
        let (conv, gemm) =
            (p["convolution_seconds"].as_f64().expect("conv"), p["gemm_seconds"].as_f64().expect("gemm"));
        let wall = p["profiled_wall_seconds"].as_f64().expect("wall");
        assert!(conv > 0.0 && gemm > 0.0 && conv + gemm < wall, "{p}");
        assert!((p["kernel_share"].as_f64().expect("share") - (conv + gemm) / wall).abs() < 1e-9, "{p}");
    }
    let rec = &doc["recurrent"];
    assert_eq!(rec["lstm_hidden"].as_u64(), Some(64), "{rec}");
    assert_eq!(rec["samples"].as_u64(), Some(64), "{rec}");
    assert!(rec["ratio"].as_f64().expect("ratio") > 0.0, "{rec}");
    // sb3-contrib's profile: its torch.nn.LSTM kernels found, beside the CNN's.
    let p = &rec["sb3_contrib_profile"];
    let secs = |k: &str| p[k].as_f64().unwrap_or_else(|| panic!("{k}: {p}"));
    let (conv, gemm, lstm, wall) =
        (secs("convolution_seconds"), secs("gemm_seconds"), secs("lstm_seconds"), secs("profiled_wall_seconds"));
    assert!(conv > 0.0 && gemm > 0.0 && lstm > 0.0 && conv + gemm + lstm < wall, "{p}");
    assert!((secs("kernel_share_with_lstm") - (conv + gemm + lstm) / wall).abs() < 1e-9, "{p}");

    // --recurrent-only: just that row.
    let out = segdoom(&[&["bench", "learner", "--recurrent-only"][..], &small[..]].concat(), &root);
    assert!(out.status.success(), "{}", text(&out));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert!(
        doc["throughput"].is_null() && doc["recurrent"]["sb3_contrib_samples_per_second"].as_f64().expect("rate") > 0.0
    );
}

#[test]
fn the_example_actor_config_runs() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = segdoom(
        &["actor", "--config", "deploy/actor-map1.toml", "--envs", "1", "--steps", "30", "--no-multicast-scouting"],
        &root,
    );
    assert!(out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("actor stopped"), "{}", text(&out));
}

/// `--wad NAME` reaches the game through `segdoom eval`: on Map 2 a random
/// agent holds the shotgun its ACS hands out, on Map 1 the pistol it spawns
/// with; a mistyped name or a map on a config without ViZDoom is an error
/// that says what to pass.
#[test]
fn maps_by_name_reach_the_game_and_typos_list_the_names() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = dir.path().join("short.toml");
    // Short episodes: the point is which map plays, not how well.
    let body = "run = \"maps\"\n[actor]\nenvs = 1\n[actor.env]\nkind = \"doom\"\nrepresentation = \"ss\"\n\
                [actor.env.game]\nwad = \"maps:bots_deathmatch_map1.wad\"\nbots_cfg = \"maps:bots.cfg\"\n\
                episode_timeout = 200\n";
    std::fs::write(&config, body).expect("write");
    let c = config.to_str().expect("utf8");
    let mut shares = Vec::new();
    for wad in ["map2", "map1"] {
        let out = segdoom(&["eval", "--config", c, "--random", "--episodes", "1", "--json", "--wad", wad], dir.path());
        assert!(out.status.success(), "{wad}: {}", text(&out));
        let s: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
        shares.push(s["shotgun_share"].as_f64().expect("shotgun_share"));
    }
    assert!(shares[0] > 0.8 && shares[1] < 0.5, "shotgun share on map2, map1: {shares:?}");
    for args in [
        vec!["eval", "--random", "--wad", "map4"],
        vec!["train", "--wad", "Map-2"],
        vec!["codec", "record", "--out", "x.npz", "--wad", "map5"],
    ] {
        let out = segdoom(&args, dir.path());
        let t = text(&out);
        assert!(!out.status.success() && t.contains("map1-alt-wall") && t.contains("map3"), "{args:?}: {t}");
    }
    let out = segdoom(&["train", "--preset", "cartpole", "--wad", "map2"], dir.path());
    assert!(!out.status.success() && text(&out).contains("plays no ViZDoom"), "{}", text(&out));
}

/// With only the system directories on PATH (where Debian's own Python 3.11
/// lives) the embedded interpreter still loads its own standard library:
/// numpy imported and the game ran (it failed on Debian's `datetime` once).
#[test]
fn a_system_python_on_path_does_not_leak_in() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = dir.path().join("short.toml");
    let body = "run = \"path\"\n[actor]\nenvs = 1\n[actor.env]\nkind = \"doom\"\nrepresentation = \"ss\"\n\
                [actor.env.game]\nwad = \"maps:bots_deathmatch_map1.wad\"\nbots_cfg = \"maps:bots.cfg\"\n\
                episode_timeout = 100\n";
    std::fs::write(&config, body).expect("write");
    let out = Command::new(env!("CARGO_BIN_EXE_segdoom"))
        .env_clear()
        .env("PATH", "/usr/bin:/bin")
        .args(["eval", "--config", config.to_str().expect("utf8"), "--random", "--episodes", "1", "--json"])
        .current_dir(dir.path())
        .output()
        .expect("run");
    assert!(out.status.success(), "{}", text(&out));
}

/// `segdoom eval --bots-only`: the thesis' bot-only protocol really plays 9
/// bots around an observer that neither scores nor dies (without
/// `bot_observer 1` it died 1 to 3 times per 2,000 tics here), and the CSV's
/// `frags` is the best bot's.
#[test]
fn bots_only_baseline_plays_nine_bots_around_a_passive_observer() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = dir.path().join("bots.toml");
    // 60 s of game: long enough for the best bot to frag, short for CI.
    let body = "run = \"bots\"\n[actor]\nenvs = 2\n[actor.env]\nkind = \"doom\"\nrepresentation = \"ss\"\n\
                [actor.env.game]\nwad = \"maps:bots_deathmatch_map1.wad\"\nbots_cfg = \"maps:bots.cfg\"\n\
                episode_timeout = 2100\n";
    std::fs::write(&config, body).expect("write");
    let (c, csv) = (config.to_str().expect("utf8"), dir.path().join("bots.csv"));
    let args =
        ["eval", "--config", c, "--bots-only", "--episodes", "3", "--json", "--out", csv.to_str().expect("utf8")];
    let out = segdoom(&args, dir.path());
    assert!(out.status.success(), "{}", text(&out));
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(s["episodes"], 3, "{s}");
    assert_eq!(s["observer_deaths"], 0.0, "the observer died: {s}");
    assert_eq!(s["observer_frags"], 0.0, "the observer scored: {s}");
    assert_eq!(s["bot_frags_mean"].as_array().expect("per bot").len(), 9, "{s}");
    let table = std::fs::read_to_string(&csv).expect("csv");
    let mut lines = table.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no {name} in {header:?}"));
    let rows: Vec<Vec<f64>> = lines.map(|l| l.split(',').map(|v| v.parse().expect("number")).collect()).collect();
    assert_eq!(rows.len(), 3, "{table}");
    let mut total = 0.0;
    for r in &rows {
        let bots: Vec<f64> = (1..=9).map(|b| r[col(&format!("bot{b}_frags"))]).collect();
        let best = bots.iter().copied().fold(f64::MIN, f64::max);
        assert_eq!(r[col("frags")], best, "frags is not the best bot's: {table}");
        assert_eq!(r[col("players")], 10.0, "{table}");
        assert_eq!((r[col("observer_frags")], r[col("observer_deaths")]), (0.0, 0.0), "{table}");
        total += bots.iter().sum::<f64>();
    }
    assert!(total > 0.0, "no bot fragged anyone in 3 minutes of game: {table}");
    let out = segdoom(&["eval", "--bots-only", "--random"], dir.path());
    assert!(!out.status.success() && text(&out).contains("--random"), "{}", text(&out));
}
