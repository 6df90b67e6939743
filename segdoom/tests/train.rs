//! `segdoom train` end to end: real actor processes stepping Gymnasium's
//! CartPole, real zenoh on loopback, the learner's PPO; then checkpoints,
//! resume and config errors. Metrics are read back as other tools would:
//! the CSV, and TensorBoard's own reader on the event files.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn segdoom(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_segdoom")).args(args).env_clear().current_dir(cwd).output().expect("run segdoom")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// `(column -> values)` of a metrics.csv.
fn metrics(run_dir: &Path) -> std::collections::HashMap<String, Vec<Option<f64>>> {
    let csv = std::fs::read_to_string(run_dir.join("metrics.csv")).expect("metrics.csv");
    let mut lines = csv.lines();
    let header: Vec<String> = lines.next().expect("header").split(',').map(String::from).collect();
    let mut cols: std::collections::HashMap<String, Vec<Option<f64>>> =
        header.iter().map(|h| (h.clone(), Vec::new())).collect();
    for line in lines {
        for (h, v) in header.iter().zip(line.split(',')) {
            cols.get_mut(h).unwrap().push(v.parse().ok());
        }
    }
    cols
}

fn python(code: &str, args: &[&str]) -> String {
    let out = Command::new(env!("SEGDOOM_PYTHON_EXE")).arg("-c").arg(code).args(args).output().expect("python");
    assert!(out.status.success(), "{}", text(&out));
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

#[test]
fn cartpole_reaches_475_within_200k_steps() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("cp");
    let out = segdoom(&["train", "--preset", "cartpole", "--run-dir", run_dir.to_str().unwrap()], dir.path());
    assert!(out.status.success(), "{}", text(&out));
    let m = metrics(&run_dir);
    let steps: Vec<f64> = m["time/total_timesteps"].iter().map(|v| v.unwrap()).collect();
    let reward = &m["rollout/ep_rew_mean"];
    let first = steps.iter().zip(reward).find(|(_, r)| r.is_some_and(|r| r >= 475.0)).map(|(s, _)| *s);
    assert!(
        first.is_some_and(|s| s <= 200_000.0),
        "mean return over 100 episodes never reached 475: last {:?}",
        reward.last()
    );
    assert!(steps.windows(2).all(|w| w[0] < w[1]));
    // Sync mode: nothing stale, every sample used.
    assert!(m["train/dropped_samples"].iter().all(|d| *d == Some(0.0)));
    // TensorBoard's reader sees the same curve.
    let tb = python(
        "import sys\nfrom tensorboard.backend.event_processing.event_accumulator import EventAccumulator as E\n\
         a = E(sys.argv[1]); a.Reload(); s = a.Scalars('rollout/ep_rew_mean'); print(len(s), s[-1].step, s[-1].value)",
        &[run_dir.join("tb").to_str().unwrap()],
    );
    let last_reward = reward.iter().rev().find_map(|r| *r).unwrap();
    let parts: Vec<f64> = tb.split(' ').map(|p| p.parse().unwrap()).collect();
    assert_eq!(parts[1], *steps.last().unwrap(), "{tb}");
    assert!((parts[2] - last_reward).abs() < 1e-3, "{tb} vs {last_reward}");
    // The checkpoint's weights load into PyTorch under SB3's names.
    let keys = python(
        "import sys\nfrom safetensors.torch import load_file\nprint(' '.join(sorted(load_file(sys.argv[1]))))",
        &[run_dir.join("checkpoint/policy.safetensors").to_str().unwrap()],
    );
    assert!(keys.contains("action_net.weight") && keys.contains("mlp_extractor.value_net.2.bias"), "{keys}");
}

/// The best `rollout/ep_rew_mean` (SB3's mean return over the last 100
/// episodes) a run reached, and the step it first did.
fn best_return(run_dir: &Path) -> (f64, f64) {
    let m = metrics(run_dir);
    let steps = &m["time/total_timesteps"];
    m["rollout/ep_rew_mean"]
        .iter()
        .zip(steps)
        .filter_map(|(r, s)| Some((r.as_ref().copied()?, s.unwrap_or(0.0))))
        .fold((0.0, 0.0), |best, (r, s)| if r > best.0 { (r, s) } else { best })
}

/// Issue 19: CartPole showing only the cart's position and the pole's angle
/// (`obs_indices = [0, 2]`) needs memory to infer the velocities. The
/// recurrent policy of the `cartpole-novel` preset (LSTM 64) balances it; the
/// same preset without the LSTM, on the same seed and step budget, cannot.
#[test]
fn recurrent_ppo_balances_cartpole_without_velocities_where_feed_forward_cannot() {
    let dir = tempfile::tempdir().unwrap();
    let preset = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/cartpole-novel.toml"))
        .expect("configs/cartpole-novel.toml");
    assert!(preset.contains("lstm_hidden = 64") && preset.contains("obs_indices = [0, 2]"), "{preset}");
    let ff_config = dir.path().join("ff.toml");
    std::fs::write(&ff_config, preset.replace("lstm_hidden = 64", "lstm_hidden = 0")).unwrap();
    let (rec_dir, ff_dir) = (dir.path().join("rec"), dir.path().join("ff"));
    let started = std::time::Instant::now();
    let out = segdoom(&["train", "--preset", "cartpole-novel", "--run-dir", rec_dir.to_str().unwrap()], dir.path());
    assert!(out.status.success(), "{}", text(&out));
    let rec_seconds = started.elapsed().as_secs_f64();
    let out = segdoom(
        &["train", "--config", ff_config.to_str().unwrap(), "--run", "novel-ff", "--run-dir", ff_dir.to_str().unwrap()],
        dir.path(),
    );
    assert!(out.status.success(), "{}", text(&out));
    let (rec, rec_at) = best_return(&rec_dir);
    let (ff, ff_at) = best_return(&ff_dir);
    eprintln!(
        "CartPole without velocities: recurrent best {rec:.1} (at {rec_at} steps, {rec_seconds:.0} s), \
         feed-forward best {ff:.1} (at {ff_at} steps)"
    );
    let steps = |d: &Path| metrics(d)["time/total_timesteps"].iter().filter_map(|v| *v).fold(0.0, f64::max);
    assert!(steps(&rec_dir) <= 300_000.0 && steps(&rec_dir) == steps(&ff_dir), "the same budget, at most 300k");
    assert!(rec >= 300.0, "the recurrent policy's mean return over 100 episodes reached only {rec:.1}");
    assert!(rec >= 2.0 * ff, "recurrent {rec:.1} is not twice feed-forward {ff:.1}");
    // The checkpoint's LSTM loads into PyTorch under sb3-contrib's names.
    let keys = python(
        "import sys\nfrom safetensors.torch import load_file\nprint(' '.join(sorted(load_file(sys.argv[1]))))",
        &[rec_dir.join("checkpoint/policy.safetensors").to_str().unwrap()],
    );
    assert!(keys.contains("lstm_actor.weight_hh_l0") && keys.contains("action_net.weight"), "{keys}");
}

#[test]
fn resume_continues_and_bad_configs_stop_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("r");
    let rd = run_dir.to_str().unwrap();
    let out = segdoom(
        &["train", "--preset", "cartpole", "--run", "resume", "--run-dir", rd, "--total-steps", "2048"],
        dir.path(),
    );
    assert!(out.status.success(), "{}", text(&out));
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run_dir.join("checkpoint/state.json")).unwrap()).unwrap();
    assert_eq!((state["steps"].as_u64(), state["version"].as_u64()), (Some(2048), Some(9)));
    let out = segdoom(
        &["train", "--preset", "cartpole", "--run", "resume", "--run-dir", rd, "--total-steps", "4096"],
        dir.path(),
    );
    assert!(!out.status.success() && text(&out).contains("--resume"), "{}", text(&out));
    let out = segdoom(
        &["train", "--preset", "cartpole", "--run", "resume", "--run-dir", rd, "--total-steps", "4096", "--resume"],
        dir.path(),
    );
    assert!(out.status.success(), "{}", text(&out));
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run_dir.join("checkpoint/state.json")).unwrap()).unwrap();
    assert_eq!((state["steps"].as_u64(), state["version"].as_u64()), (Some(4096), Some(17)), "{state}");
    let steps: Vec<f64> = metrics(&run_dir)["time/total_timesteps"].iter().map(|v| v.unwrap()).collect();
    assert_eq!(steps.len(), 16);
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "the resumed run counts on: {steps:?}");
    let none = dir.path().join("none");
    let out = segdoom(&["train", "--preset", "cartpole", "--run-dir", none.to_str().unwrap(), "--resume"], dir.path());
    assert!(!out.status.success() && text(&out).contains("no checkpoint"), "{}", text(&out));
    // The ViZDoom presets read their maps from the maps directory, whatever
    // the working directory, and say how to point at them.
    let out = segdoom(&["train", "--maps-dir", "/nonexistent/maps", "--run-dir", none.to_str().unwrap()], dir.path());
    let t = text(&out);
    assert!(!out.status.success() && t.contains("/nonexistent/maps/bots_deathmatch_map1.wad"), "{t}");
    assert!(!none.join("checkpoint").exists());

    let maps = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/maps/segdoom");
    let wad = maps.join("bots_deathmatch_map1.wad");
    for (body, names) in [
        ("[learner.ppo]\nn_steps = 8\nbatch_size = 64", "batch_size"),
        ("[learner.ppo]\nbatch_size = 1", "batch norm needs at least 2"),
        ("actorz = 2", "actorz"),
        ("actors = 2", "[train]"),
        ("[actor.env]\nkind = \"doom\"\nrepresentation = \"ss_stack\"\nstack = 0", "stack"),
        ("[actor.env]\nkind = \"doom\"\n[actor.env.game]\nwad = \"/nonexistent/map.wad\"", "/nonexistent/map.wad"),
        (
            &format!("[actor.env]\nkind = \"doom\"\n[actor.env.game]\nwad = \"{}\"\nframe_skip = 0", wad.display()),
            "frame_skip",
        ),
    ] {
        let cfg = dir.path().join("bad.toml");
        std::fs::write(&cfg, body).unwrap();
        let out = segdoom(
            &["train", "--config", cfg.to_str().unwrap(), "--run-dir", dir.path().join("b").to_str().unwrap()],
            dir.path(),
        );
        assert!(!out.status.success(), "{body}");
        assert!(text(&out).contains(names), "{body}: {}", text(&out));
        assert!(!dir.path().join("b/checkpoint").exists(), "nothing starts on a bad config");
    }
}

/// Actors that cannot start do not leave `train` waiting for rollouts: it
/// stops the learner (with a checkpoint) and says what happened.
#[test]
fn train_stops_when_every_actor_dies() {
    let dir = tempfile::tempdir().unwrap();
    let preset =
        std::fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/cartpole.toml")).unwrap();
    let cfg = dir.path().join("broken.toml");
    // No GPU here: the actors fail to start, the learner (on the CPU) does not.
    let body = preset.replace("[actor]\n", "[actor]\ndevice = \"cuda:7\"\n");
    assert!(body.contains("cuda:7"));
    std::fs::write(&cfg, &body).unwrap();
    let run_dir = dir.path().join("b");
    let out =
        segdoom(&["train", "--config", cfg.to_str().unwrap(), "--run-dir", run_dir.to_str().unwrap()], dir.path());
    let t = text(&out);
    assert!(!out.status.success() && t.contains("every actor exited"), "{t}");
    assert!(t.contains("actor-0 | ") && t.contains("cuda"), "the actor's own error reaches the log: {t}");
    assert!(run_dir.join("checkpoint/state.json").is_file(), "the learner stopped with a checkpoint");
}

#[test]
fn async_mode_learns_and_reports_policy_lag() {
    let dir = tempfile::tempdir().unwrap();
    let preset =
        std::fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/cartpole.toml")).unwrap();
    let cfg = dir.path().join("async.toml");
    let body = preset
        .replace("run = \"cartpole\"", "run = \"cartpole-async\"")
        .replace("batch_wait_ms = 1000.0", "batch_wait_ms = 0.5")
        .replace("[learner]\n", "[learner]\nmode = \"async\"\nmax_policy_lag = 2\n");
    std::fs::write(&cfg, body).unwrap();
    let run_dir = dir.path().join("a");
    let out = segdoom(
        &["train", "--config", cfg.to_str().unwrap(), "--run-dir", run_dir.to_str().unwrap(), "--total-steps", "40000"],
        dir.path(),
    );
    assert!(out.status.success(), "{}", text(&out));
    let m = metrics(&run_dir);
    let lag: Vec<f64> = m["train/policy_lag"].iter().map(|v| v.unwrap()).collect();
    assert!(lag.iter().any(|&l| l > 0.0), "actors kept collecting during updates: {lag:?}");
    assert!(lag.iter().all(|&l| l <= 2.0), "nothing older than max_policy_lag is trained on");
    let reward: Vec<f64> = m["rollout/ep_rew_mean"].iter().filter_map(|v| *v).collect();
    assert!(reward.last().unwrap() > &100.0, "async PPO learns too (random: ~22): {:?}", reward.last());
    let dropped = m["train/dropped_samples"].last().unwrap().unwrap();
    let trained = m["time/total_timesteps"].last().unwrap().unwrap();
    // Actors outrun a learner that trains 20 epochs per 256 samples: what
    // falls more than max_policy_lag behind is dropped and counted.
    assert!(dropped > 0.0, "stale samples are dropped and counted: {dropped} beside {trained} trained");
}

/// `inference = "central"`: the learner's process runs every forward pass
/// for the actors, and a seeded run is the same run as with local
/// inference, update for update (the same batches reach the same network,
/// and the actor samples with its own generators).
#[test]
fn central_inference_trains_the_same_run_as_local() {
    let dir = tempfile::tempdir().unwrap();
    let preset =
        std::fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/cartpole.toml")).unwrap();
    let mut curves = Vec::new();
    for inference in ["local", "central"] {
        let cfg = dir.path().join(format!("{inference}.toml"));
        let body = preset
            .replace("run = \"cartpole\"", &format!("run = \"cp-{inference}\""))
            .replace("[actor]\n", &format!("[actor]\ninference = \"{inference}\"\n"));
        std::fs::write(&cfg, body).unwrap();
        let run_dir = dir.path().join(inference);
        let out = segdoom(
            &[
                "train",
                "--config",
                cfg.to_str().unwrap(),
                "--run-dir",
                run_dir.to_str().unwrap(),
                "--total-steps",
                "8192",
            ],
            dir.path(),
        );
        let t = text(&out);
        assert!(out.status.success(), "{t}");
        if inference == "central" {
            assert!(t.contains("forward passes run on the central inference service"), "{t}");
            assert!(t.contains("central inference stopped"), "{t}");
        }
        let m = metrics(&run_dir);
        // Every loss is a function of the rollouts (actions, log-probs,
        // values): equal to the last bit only if the rollouts are.
        let losses = ["train/approx_kl", "train/entropy_loss", "train/value_loss", "train/policy_gradient_loss"];
        curves.push((losses.map(|c| m[c].clone()), m["rollout/ep_rew_mean"].clone()));
    }
    let ((local, local_return), (central, central_return)) = (&curves[0], &curves[1]);
    assert_eq!(local[0].len(), 8192 / 256, "one row per update");
    assert_eq!(local, central, "central inference changed the rollouts");
    // ep_rew_mean averages the episode summaries that reached the learner
    // by each update, which is timing (the same for two local runs).
    let last = |r: &[Option<f64>]| r.iter().rev().find_map(|x| *x).unwrap();
    assert!((last(local_return) - last(central_return)).abs() < 2.0, "{local_return:?} {central_return:?}");
}
