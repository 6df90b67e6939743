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
    /// Also profile SB3's run (a second, profiled pass; the timed one is
    /// not) and time the raw engine loop, for the end-to-end limit: the
    /// convolution and GEMM kernels SB3 ran plus the engine's own steps,
    /// with both cores busy all the time, is the least time any
    /// implementation of the same kernels could take.
    #[arg(long)]
    profile: bool,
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
    /// With `--profile`: the end-to-end limit.
    limit: Option<Limit>,
}

/// Where SB3's end-to-end time goes (its profiled pass) and the least time
/// any implementation running the same kernels could take.
#[derive(Debug, Serialize)]
struct Limit {
    /// The profiled pass's wall time (the profiler slows it).
    sb3_profiled_seconds: f64,
    /// SB3's phases, wall: collecting (env waits included) and `train()`.
    sb3_collect_seconds: f64,
    sb3_train_seconds: f64,
    /// Collect waiting on the env processes, and their own CPU.
    sb3_env_wait_seconds: f64,
    sb3_env_cpu_seconds: f64,
    /// Self CPU seconds of SB3's convolution and GEMM ops (forward passes
    /// while collecting, forward and backward in `train()`), and of all ops.
    kernel_seconds: f64,
    op_seconds: f64,
    /// One raw engine loop alone (no network): CPU seconds per step.
    engine_ms_per_step: f64,
    cores: usize,
    /// kernels + steps x engine / cores: the ops run on every core already
    /// (their self time is wall time of multi-threaded kernels), the engines
    /// can spread over the cores.
    least_seconds: f64,
    /// SB3's timed seconds / least seconds: the best ratio to SB3 those
    /// kernels allow; the target is 2x, or 90 % of this where it is lower.
    limit_ratio: f64,
    /// segdoom's float32 ratio / the limit ratio.
    achieved_of_limit: f64,
}

fn engine_ms_per_step(config: &TrainConfig, dir: &std::path::Path) -> anyhow::Result<f64> {
    let segdoom_actor::env::EnvConfig::Doom(d) = &config.actor.env else {
        bail!("the raw loop plays ViZDoom: choose a ViZDoom preset");
    };
    std::fs::write(dir.join("raw_loop.py"), RAW_LOOP)?;
    let mut cmd = Command::new(env!("SEGDOOM_PYTHON_EXE"));
    cmd.arg(dir.join("raw_loop.py"))
        .arg("--wad")
        .arg(d.game.wad.as_ref().context("the preset names no WAD")?)
        .args(["--map", &d.game.map, "--bots", &d.game.bots.to_string(), "--steps", "1000"])
        .args(["--width", &d.game.width.to_string(), "--height", &d.game.height.to_string()]);
    if let Some(b) = &d.game.bots_cfg {
        cmd.arg("--bots-cfg").arg(b);
    }
    let out = cmd.stderr(Stdio::piped()).output().context("cannot start the venv's python")?;
    if !out.status.success() {
        bail!("the raw loop failed: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    let v: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap_or_default())
            .context("raw loop output")?;
    Ok(1e3 / v["steps_per_second"].as_f64().context("steps_per_second")?)
}

fn limit(sb3_seconds: f64, ratio: f64, steps: u64, engine_ms: f64, p: &serde_json::Value) -> anyhow::Result<Limit> {
    let f = |k: &str| p[k].as_f64().with_context(|| format!("SB3 profile: {k}"));
    let kernel_seconds = p["kernel_seconds"]
        .as_object()
        .context("SB3 profile: kernel_seconds")?
        .values()
        .map(|v| v.as_f64().context("SB3 profile: kernel seconds"))
        .sum::<anyhow::Result<f64>>()?;
    let cores = num_cpus();
    let least_seconds = kernel_seconds + steps as f64 * engine_ms / 1e3 / cores as f64;
    let limit_ratio = sb3_seconds / least_seconds;
    Ok(Limit {
        sb3_profiled_seconds: f("seconds")?,
        sb3_collect_seconds: f("collect_seconds")?,
        sb3_train_seconds: f("train_seconds")?,
        sb3_env_wait_seconds: f("env_wait_seconds")?,
        sb3_env_cpu_seconds: f("env_cpu_seconds")?,
        kernel_seconds,
        op_seconds: f("op_seconds")?,
        engine_ms_per_step: engine_ms,
        cores,
        least_seconds,
        limit_ratio,
        achieved_of_limit: ratio / limit_ratio,
    })
}

fn segdoom_side(config: &TrainConfig, dir: &std::path::Path, exe: &std::path::Path) -> anyhow::Result<f64> {
    std::fs::create_dir_all(dir)?;
    let path = dir.join("bench.toml");
    std::fs::write(&path, toml::to_string(config)?)?;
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

/// SB3's run; returns its JSON line (`seconds`, and with `profile` where
/// the time went).
fn sb3_side(
    config: &TrainConfig,
    n_steps: u32,
    rollouts: u32,
    profile: bool,
    dir: &std::path::Path,
) -> anyhow::Result<serde_json::Value> {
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
    if profile {
        cmd.arg("--profile");
    }
    let out = cmd.stderr(Stdio::piped()).output().context("cannot start the venv's python")?;
    if !out.status.success() {
        bail!("the SB3 baseline failed: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap_or_default())
        .context("SB3 baseline output")
}

fn num_cpus() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
}

/// Runs the benchmark; `exe` is the segdoom binary whose `train` it times.
pub fn train(args: TrainBenchArgs, exe: &std::path::Path) -> anyhow::Result<()> {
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
    let segdoom_seconds = segdoom_side(&config, &dir.path().join("segdoom"), exe)?;
    tracing::info!("SB3 PPO with SubprocVecEnv");
    let sb3_seconds = sb3_side(&config, args.n_steps, args.rollouts, false, &theirs)?["seconds"]
        .as_f64()
        .context("SB3 baseline: seconds")?;
    tracing::info!("segdoom train, precision bf16");
    let mut low = config.clone();
    low.learner.precision = Precision::Bf16;
    let bf16_seconds = segdoom_side(&low, &dir.path().join("segdoom-bf16"), exe)?;
    let total = config.learner.ppo.total_steps;
    let ratio = sb3_seconds / segdoom_seconds;
    let limit = if args.profile {
        tracing::info!("the raw engine loop, then SB3 again under torch.profiler");
        let engine_ms = engine_ms_per_step(&config, &theirs)?;
        let profiled = sb3_side(&config, args.n_steps, args.rollouts, true, &theirs)?;
        Some(limit(sb3_seconds, ratio, total, engine_ms, &profiled)?)
    } else {
        None
    };
    let r = Result {
        steps: total,
        segdoom_seconds,
        segdoom_frames_per_second: total as f64 / segdoom_seconds,
        sb3_seconds,
        sb3_frames_per_second: total as f64 / sb3_seconds,
        ratio,
        bf16_seconds,
        bf16_frames_per_second: total as f64 / bf16_seconds,
        bf16_ratio: sb3_seconds / bf16_seconds,
        limit,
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
        if let Some(l) = &r.limit {
            println!();
            println!("SB3's run under torch.profiler ({:.1} s; the profiler slows it):", l.sb3_profiled_seconds);
            println!(
                "  collect {:.1} s (waiting on the env processes {:.1} s; their CPU {:.1} s), train() {:.1} s",
                l.sb3_collect_seconds, l.sb3_env_wait_seconds, l.sb3_env_cpu_seconds, l.sb3_train_seconds
            );
            println!(
                "  convolution + GEMM ops {:.1} s of {:.1} s in all ops; raw engine {:.2} ms per step",
                l.kernel_seconds, l.op_seconds, l.engine_ms_per_step
            );
            println!(
                "limit: those kernels + {total} engine steps over {} cores = {:.1} s at the least, {:.2}x SB3's {:.1} s",
                l.cores, l.least_seconds, l.limit_ratio, r.sb3_seconds
            );
            // The target: 2x, or 90 % of the limit where the limit is below 2x.
            let target = if l.limit_ratio >= 2.0 { 2.0 } else { 0.9 * l.limit_ratio };
            println!(
                "achieved {:.2}x = {:.0} % of the limit (target: {:.2}x, {})",
                r.ratio,
                100.0 * l.achieved_of_limit,
                target,
                if r.ratio >= target { "met" } else { "not met" }
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The limit is SB3's kernels plus the engine's steps spread over the
    /// cores; a profile missing a field is an error naming it.
    #[test]
    fn the_end_to_end_limit_adds_kernels_and_spread_engine_steps() {
        let profile = serde_json::json!({
            "seconds": 139.0, "collect_seconds": 13.6, "train_seconds": 49.3,
            "env_wait_seconds": 3.9, "env_cpu_seconds": 2.2, "op_seconds": 53.6,
            "kernel_seconds": {"convolution": 30.0, "gemm": 10.0},
        });
        let l = limit(80.0, 1.5, 4000, 1.0, &profile).unwrap();
        let cores = num_cpus() as f64;
        assert!((l.kernel_seconds - 40.0).abs() < 1e-9);
        assert!((l.least_seconds - (40.0 + 4.0 / cores)).abs() < 1e-9, "{l:?}");
        assert!((l.limit_ratio - 80.0 / l.least_seconds).abs() < 1e-9);
        assert!((l.achieved_of_limit - 1.5 / l.limit_ratio).abs() < 1e-9);
        let mut broken = profile.clone();
        broken.as_object_mut().unwrap().remove("train_seconds");
        let e = limit(80.0, 1.5, 4000, 1.0, &broken).unwrap_err();
        assert!(e.to_string().contains("train_seconds"), "{e}");
    }
}
