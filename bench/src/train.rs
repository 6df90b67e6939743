//! `segdoom bench train`: end-to-end environment frames/s of `segdoom train`
//! on the thesis SS preset against SB3's PPO with 4 `SubprocVecEnv` ViZDoom
//! envs (the original code's set-up), same rollout size, batch, epochs and
//! thread count, measured in the same run. Both clocks include starting the
//! engines, collecting and updating. A third side runs the same `segdoom
//! train` with `learner.precision = "bf16"` (the thesis presets train in
//! float32, as SB3 does).

use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{Context, bail};
use segdoom_policy::Precision;
use serde::Serialize;

use segdoom_cluster::config::{self as run_config, RunConfig as TrainConfig, Source};

const SB3_TRAIN: &str = include_str!("../python/sb3_train.py");
const RAW_LOOP: &str = include_str!("../python/raw_loop.py");
const PPO_SB3: &str = include_str!("../../python/checks/ppo_sb3.py");
const POLICY_TORCH: &str = include_str!("../../python/checks/policy_torch.py");

/// `segdoom bench train` arguments.
#[derive(Debug, clap::Args)]
pub struct TrainBenchArgs {
    /// The preset both sides train (its game, envs, batch, epochs, lr).
    #[arg(long, default_value = "thesis-ss")]
    preset: String,
    /// Steps per env per rollout (thesis: 4096; smaller keeps the benchmark short).
    #[arg(long, default_value_t = 512)]
    n_steps: u32,
    /// Rollouts (each followed by its update) per side.
    #[arg(long, default_value_t = 2)]
    rollouts: u32,
    /// The WAD both sides play, over the preset's: a thesis map by name
    /// (map1, map1-alt-wall, map1-alt-all, map2, map3) or a path.
    #[arg(long, value_name = "NAME|PATH", value_parser = segdoom_common::maps::wad_arg)]
    wad: Option<std::path::PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
struct Result {
    steps: u64,
    segdoom_seconds: f64,
    segdoom_frames_per_second: f64,
    sb3_seconds: f64,
    sb3_frames_per_second: f64,
    ratio: f64,
    /// The same `segdoom train` with `learner.precision = "bf16"` (SB3 has
    /// no such mode; the thesis presets train in float32 as SB3 does).
    bf16_seconds: f64,
    bf16_frames_per_second: f64,
    bf16_ratio: f64,
}

fn segdoom_side(config: &TrainConfig, dir: &std::path::Path) -> anyhow::Result<f64> {
    std::fs::create_dir_all(dir)?;
    let path = dir.join("bench.toml");
    std::fs::write(&path, toml::to_string(config)?)?;
    let exe = std::env::current_exe().context("cannot find the segdoom binary")?;
    let started = Instant::now();
    let out = Command::new(exe)
        .arg("train")
        .arg("--config")
        .arg(&path)
        .arg("--run-dir")
        .arg(dir.join("run"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .context("cannot start segdoom train")?;
    let seconds = started.elapsed().as_secs_f64();
    if !out.status.success() {
        bail!("segdoom train failed: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    Ok(seconds)
}

fn sb3_side(config: &TrainConfig, n_steps: u32, rollouts: u32, dir: &std::path::Path) -> anyhow::Result<f64> {
    for (name, text) in [
        ("sb3_train.py", SB3_TRAIN),
        ("raw_loop.py", RAW_LOOP),
        ("ppo_sb3.py", PPO_SB3),
        ("policy_torch.py", POLICY_TORCH),
    ] {
        std::fs::write(dir.join(name), text)?;
    }
    let segdoom_actor::env::EnvConfig::Doom(d) = &config.actor.env else {
        bail!("the SB3 baseline plays ViZDoom: choose a ViZDoom preset");
    };
    if d.representation != segdoom_policy::Representation::Ss || (d.game.width, d.game.height) != (256, 144) {
        bail!("the SB3 baseline builds 256x144 SS observations: use thesis-ss");
    }
    let spec = config.actor.spec()?;
    let mut cmd = Command::new(env!("SEGDOOM_PYTHON_EXE"));
    cmd.arg(dir.join("sb3_train.py"))
        .arg("--wad")
        .arg(d.game.wad.as_ref().context("the preset names no WAD")?)
        .args(["--map", &d.game.map, "--bots", &d.game.bots.to_string()])
        .args(["--envs", &config.actor.envs.to_string(), "--n-steps", &n_steps.to_string()])
        .args(["--rollouts", &rollouts.to_string(), "--threads", &num_cpus().to_string()])
        .args(["--spec", &serde_json::to_string(&spec)?]);
    if let Some(b) = &d.game.bots_cfg {
        cmd.arg("--bots-cfg").arg(b);
    }
    let out = cmd.stderr(Stdio::piped()).output().context("cannot start the venv's python")?;
    if !out.status.success() {
        bail!("the SB3 baseline failed: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    let v: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap_or_default())
            .context("SB3 baseline output")?;
    v["seconds"].as_f64().context("seconds")
}

fn num_cpus() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
}

/// Runs the benchmark.
pub fn train(args: TrainBenchArgs) -> anyhow::Result<()> {
    let mut config = run_config::load(&Source::Preset(args.preset.clone()), None, |c| {
        if let (Some(w), segdoom_actor::env::EnvConfig::Doom(d)) = (&args.wad, &mut c.actor.env) {
            d.game.wad = Some(w.clone());
        }
    })?
    .config;
    config.learner.ppo.n_steps = args.n_steps;
    let steps = u64::from(args.n_steps) * u64::from(config.actor.envs) * u64::from(config.train.actors);
    config.learner.ppo.total_steps = steps * u64::from(args.rollouts);
    config.run = "bench-train".into();
    config.learner.checkpoint_every = 1000;
    let dir = tempfile::tempdir()?;
    let theirs = dir.path().join("sb3");
    std::fs::create_dir_all(&theirs)?;
    tracing::info!(n_steps = args.n_steps, rollouts = args.rollouts, precision = ?config.learner.precision, "segdoom train");
    let segdoom_seconds = segdoom_side(&config, &dir.path().join("segdoom"))?;
    tracing::info!("SB3 PPO with SubprocVecEnv");
    let sb3_seconds = sb3_side(&config, args.n_steps, args.rollouts, &theirs)?;
    tracing::info!("segdoom train, precision bf16");
    let mut low = config.clone();
    low.learner.precision = Precision::Bf16;
    let bf16_seconds = segdoom_side(&low, &dir.path().join("segdoom-bf16"))?;
    let total = config.learner.ppo.total_steps;
    let r = Result {
        steps: total,
        segdoom_seconds,
        segdoom_frames_per_second: total as f64 / segdoom_seconds,
        sb3_seconds,
        sb3_frames_per_second: total as f64 / sb3_seconds,
        ratio: sb3_seconds / segdoom_seconds,
        bf16_seconds,
        bf16_frames_per_second: total as f64 / bf16_seconds,
        bf16_ratio: sb3_seconds / bf16_seconds,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "{} env steps per side ({} envs x {} steps x {} rollouts, batch {}, {} epochs)",
            total,
            config.actor.envs,
            args.n_steps,
            args.rollouts,
            config.learner.ppo.batch_size,
            config.learner.ppo.n_epochs
        );
        println!("{:<44} {:>9} {:>10}", "", "seconds", "frames/s");
        println!(
            "{:<44} {:>9.1} {:>10.1}",
            "SB3 PPO, 4 SubprocVecEnv (baseline)", r.sb3_seconds, r.sb3_frames_per_second
        );
        let precision = format!("{:?}", config.learner.precision).to_lowercase();
        let ours = format!("segdoom train ({precision})");
        println!("{ours:<44} {:>9.1} {:>10.1}", r.segdoom_seconds, r.segdoom_frames_per_second);
        println!("{:<44} {:>9.1} {:>10.1}", "segdoom train (bf16)", r.bf16_seconds, r.bf16_frames_per_second);
        println!("segdoom / SB3: {:.2}x ({precision}), {:.2}x (bf16)", r.ratio, r.bf16_ratio);
    }
    Ok(())
}
