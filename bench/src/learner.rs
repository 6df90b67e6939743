//! `segdoom bench learner`: the compressed rollout buffer's memory on real
//! Map 1 play against raw uint8 and SB3's float32 buffer, and PPO update
//! throughput against SB3's `PPO.train()` with the same network, batch,
//! epochs and thread count, measured in the same run on the same samples.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, bail};

use crate::actor::median;

use segdoom_actor::config::ActorConfig;
use segdoom_actor::env::{DoomEnvConfig, EnvConfig};
use segdoom_common::bus::BusArgs;
use segdoom_common::keys::{self, RunId};
use segdoom_common::shutdown::Shutdown;
use segdoom_inference::PolicyKind;
use segdoom_learner::buffer::{Carry, Memory, Rollout};
use segdoom_learner::ppo::PpoConfig;
use segdoom_policy::{NetworkSpec, Policy, Precision, Representation, SplitMix64};
use segdoom_proto::v1::{RolloutChunk, Step};
use segdoom_torchkit::adam::Adam;
use serde::Serialize;
use tch::{Device, Tensor};
use zenoh::Wait;

/// `segdoom bench learner` arguments.
#[derive(Debug, clap::Args)]
pub struct LearnerBenchArgs {
    /// The game [default WAD: the thesis Map 1 in SEGDOOM_MAPS or ../shared/maps/segdoom beside the checkout].
    #[command(flatten)]
    game: crate::game_args::GameArgs,
    /// Environments of the memory rollout (thesis: 4).
    #[arg(long, default_value_t = 4)]
    envs: u32,
    /// Steps per environment of the memory rollout (thesis: 4096, so 16,384 samples).
    #[arg(long, default_value_t = 4096)]
    rollout_steps: u64,
    /// Samples of the throughput measurement (SB3 gets them as float32).
    #[arg(long, default_value_t = 1024)]
    samples: usize,
    /// Minibatch size (thesis: 32).
    #[arg(long, default_value_t = 32)]
    batch: u32,
    /// Epochs over the samples.
    #[arg(long, default_value_t = 1)]
    epochs: u32,
    /// Rounds of the throughput measurement (each: segdoom float32, segdoom
    /// bf16, SB3, back to back); the tables give medians over the rounds.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    repeat: u32,
    /// Print JSON instead of tables.
    #[arg(long)]
    json: bool,
    /// Also time the recurrent update (the thesis SS network with sb3-contrib's
    /// shared LSTM of 64) against sb3-contrib's `RecurrentPPO.train()` on the
    /// same samples and splits, side by side.
    #[arg(long)]
    recurrent: bool,
    /// Time only the recurrent update against sb3-contrib's (implies
    /// --recurrent; skips the memory table and the feed-forward rows).
    #[arg(long)]
    recurrent_only: bool,
    /// Also profile SB3's PPO.train() once per row (torch.profiler: its time
    /// in the convolution and GEMM kernels both sides run) and measure the
    /// float32 matmul peak, for the update's GFLOP/s against it.
    #[arg(long)]
    profile: bool,
}

/// Where SB3's PPO.train() (or sb3-contrib's RecurrentPPO.train()) spends
/// its time (one run under torch.profiler, which is slower than the timed
/// rounds).
#[derive(Debug, Serialize)]
struct Sb3Profile {
    profiled_wall_seconds: f64,
    convolution_seconds: f64,
    gemm_seconds: f64,
    /// torch.nn.LSTM's cell kernels (0 without an LSTM).
    lstm_seconds: f64,
    /// (convolution + GEMM) / profiled wall.
    kernel_share: f64,
    /// (convolution + GEMM + LSTM) / profiled wall.
    kernel_share_with_lstm: f64,
}

impl Sb3Profile {
    /// Runs `case` once more with `"profile": true` through `run` (its
    /// script's runner).
    fn measure(
        case: &serde_json::Value,
        dir: &Path,
        run: &dyn Fn(&Path) -> anyhow::Result<serde_json::Value>,
    ) -> anyhow::Result<Self> {
        let mut c = case.clone();
        c["profile"] = serde_json::Value::Bool(true);
        let file = dir.join("profile.json");
        std::fs::write(&file, c.to_string())?;
        Self::parse(&run(&file)?)
    }

    /// From the JSON `ppo_sb3.profile` prints.
    fn parse(v: &serde_json::Value) -> anyhow::Result<Self> {
        let num = |x: &serde_json::Value| x.as_f64().context("SB3's profile");
        let wall = num(&v["profiled_wall_seconds"])?;
        let k = &v["kernel_seconds"];
        let (conv, gemm, lstm) = (num(&k["convolution"])?, num(&k["gemm"])?, num(&k["lstm"])?);
        Ok(Self {
            profiled_wall_seconds: wall,
            convolution_seconds: conv,
            gemm_seconds: gemm,
            lstm_seconds: lstm,
            kernel_share: (conv + gemm) / wall,
            kernel_share_with_lstm: (conv + gemm + lstm) / wall,
        })
    }
}

#[derive(Debug, Serialize)]
struct RecurrentRow {
    representation: &'static str,
    lstm_hidden: u32,
    samples: usize,
    rounds: usize,
    /// Medians over the rounds.
    segdoom_samples_per_second: f64,
    sb3_contrib_samples_per_second: f64,
    /// Median of each round's ratio to sb3-contrib, and their range.
    ratio: f64,
    ratio_range: (f64, f64),
    decode_fraction: f64,
    /// sb3-contrib's RecurrentPPO.train() under the profiler (--profile).
    sb3_contrib_profile: Option<Sb3Profile>,
}

#[derive(Debug, Serialize)]
struct ThroughputRow {
    representation: &'static str,
    samples: usize,
    rounds: usize,
    /// Medians over the rounds.
    segdoom_samples_per_second: f64,
    /// The same update with `precision = "bf16"`.
    segdoom_bf16_samples_per_second: f64,
    sb3_samples_per_second: f64,
    /// Medians of each round's ratio to SB3 in that round, and their range.
    ratio: f64,
    ratio_range: (f64, f64),
    bf16_ratio: f64,
    bf16_ratio_range: (f64, f64),
    /// Share of the update spent decoding minibatches (float32, bf16; on the
    /// CPU decoding runs in line with the steps).
    decode_fraction: f64,
    bf16_decode_fraction: f64,
    /// RGB representations: the bf16 update's decoding share (and samples/s)
    /// on the same samples with RGB stored as interleaved `lz4`, the wire
    /// codec before `lz4-planar`, measured in the same rounds.
    bf16_decode_fraction_lz4: Option<f64>,
    bf16_samples_per_second_lz4: Option<f64>,
    /// The float32 update's FLOP/s: forward and backward taken as 3x the
    /// forward pass's FLOPs (`forward_flops`), per sample and epoch.
    segdoom_flops_per_second: f64,
    sb3_profile: Option<Sb3Profile>,
}

fn range(v: &[f64]) -> (f64, f64) {
    v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| (lo.min(x), hi.max(x)))
}

/// Plays `steps` per env with random actions and returns each env's steps.
fn collect(
    game: &segdoom_actor::game::GameConfig,
    representation: Representation,
    envs: u32,
    steps: u64,
) -> anyhow::Result<Vec<Vec<Step>>> {
    let run = RunId::new("bench-learner")?;
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let open = |a: BusArgs| zenoh::open(a.zenoh_config()?).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"));
    let sink = open(BusArgs::loopback(vec![ep.clone()], vec![]))?;
    let actor = open(BusArgs::loopback(vec![], vec![ep]))?;
    let chunks: Arc<Mutex<Vec<RolloutChunk>>> = Arc::default();
    let c = chunks.clone();
    let _sub = sink
        .declare_subscriber(keys::rollout_all(&run)?)
        .callback(move |s| {
            if let Ok(chunk) = segdoom_proto::decode::<RolloutChunk>(&s.payload().to_bytes()) {
                c.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(chunk);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    std::thread::sleep(Duration::from_millis(500));
    let config = ActorConfig {
        run: run.to_string(),
        id: Some("bench".into()),
        envs,
        chunk_steps: 256,
        policy: PolicyKind::Random,
        weights_query_ms: 50,
        stats_interval_s: 3600.0,
        env: EnvConfig::Doom(DoomEnvConfig { representation, game: game.clone(), ..DoomEnvConfig::default() }),
        ..ActorConfig::default()
    };
    let (_t, shutdown) = Shutdown::new();
    let report = segdoom_actor::service::run(&config, &actor, Some(steps), &shutdown)?;
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while chunks.lock().unwrap_or_else(std::sync::PoisonError::into_inner).len() < report.chunks as usize {
        if std::time::Instant::now() > deadline {
            bail!("the rollout did not arrive within 30 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut by_env: BTreeMap<u32, Vec<Step>> = BTreeMap::new();
    for chunk in chunks.lock().unwrap_or_else(std::sync::PoisonError::into_inner).drain(..) {
        for e in chunk.envs {
            by_env.entry(e.env_index).or_default().extend(e.steps);
        }
    }
    Ok(by_env.into_values().collect())
}

fn rollout(spec: &NetworkSpec, streams: &[Vec<Step>], per_env: usize) -> anyhow::Result<Rollout> {
    let mut r = Rollout::new(spec.clone());
    for s in streams {
        let n = per_env.min(s.len());
        r.add_stream(&s[..n], 0.0, &mut Carry::default(), 0.99, 0.95)?;
    }
    Ok(r)
}

/// `streams` with every RGB frame re-encoded as interleaved `lz4`.
fn with_interleaved_rgb(streams: &[Vec<Step>]) -> anyhow::Result<Vec<Vec<Step>>> {
    let mut out = streams.to_vec();
    for f in out.iter_mut().flatten().flat_map(|s| s.frames.iter_mut()).filter(|f| f.channels == 3) {
        let mut pixels = vec![0; segdoom_codec::checked_frame_bytes(f.height, f.width, 3)?];
        segdoom_codec::decode_frame(f, &mut pixels)?;
        *f = segdoom_codec::encode_image(segdoom_codec::ImageCodec::Lz4, &pixels, f.height, f.width, 3)?;
    }
    Ok(out)
}

/// Our update (float32 and bf16) and SB3's on the first `samples` samples, `repeat` rounds.
fn throughput(
    name: &'static str,
    spec: &NetworkSpec,
    streams: &[Vec<Step>],
    args: &LearnerBenchArgs,
) -> anyhow::Result<ThroughputRow> {
    let per_env = args.samples.div_ceil(streams.len().max(1));
    let r = rollout(spec, streams, per_env)?;
    let has_rgb = matches!(spec.representation, Representation::Rgb | Representation::RgbSs);
    let interleaved = if has_rgb { Some(rollout(spec, &with_interleaved_rgb(streams)?, per_env)?) } else { None };
    let policy = Policy::new(spec.clone(), Device::Cpu, 0)?;
    let dir = tempfile::tempdir()?;
    let weights = dir.path().join("w.safetensors");
    policy.save(&weights)?;
    let n = r.len();
    let config = PpoConfig { batch_size: args.batch, n_epochs: args.epochs, ..PpoConfig::default() };
    let timed_on = |r: &Rollout, precision: Precision| -> anyhow::Result<segdoom_learner::update::UpdateStats> {
        let mut p = Policy::new(spec.clone(), Device::Cpu, 0)?;
        p.set_precision(precision);
        Ok(segdoom_learner::update::update(
            &p,
            &mut Adam::new(1e-3),
            r,
            &config,
            0,
            &mut SplitMix64(1),
            Device::Cpu,
            segdoom_learner::update::Decoding::for_device(Device::Cpu),
        )?)
    };
    let timed = |precision: Precision| timed_on(&r, precision);

    // SB3 gets the same samples as [n_steps, 1 env, ...] float32, as its buffer holds them.
    let all: Vec<usize> = (0..n).collect();
    let mb = r.minibatch(&all, Device::Cpu, tch::Kind::Float)?;
    let step1 = |t: &Tensor| t.unsqueeze(1);
    let zeros = Tensor::zeros([n as i64, 1], (tch::Kind::Float, Device::Cpu));
    let tensors = [
        ("obs", step1(&mb.obs)),
        ("actions", step1(&mb.actions.to_kind(tch::Kind::Float))),
        ("rewards", zeros.shallow_clone()),
        ("episode_starts", zeros.shallow_clone()),
        ("values", step1(&mb.old_values)),
        ("log_probs", step1(&mb.old_log_prob)),
        ("last_values", Tensor::zeros([1], (tch::Kind::Float, Device::Cpu))),
        ("dones", Tensor::zeros([1], (tch::Kind::Float, Device::Cpu))),
    ];
    let rollout_file = dir.path().join("r.safetensors");
    let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, t)| (*k, t)).collect();
    Tensor::write_safetensors(&refs, &rollout_file)?;
    drop((tensors, mb));
    let case = serde_json::json!({
        "weights": weights, "rollout": rollout_file, "output": dir.path().join("out.safetensors"),
        "n_envs": 1, "n_steps": n, "batch_size": args.batch, "time": true, "threads": tch::get_num_threads(),
        "hyper": {"n_epochs": args.epochs, "learning_rate": 1e-3, "gamma": 0.99, "gae_lambda": 0.95,
                  "clip_range": 0.2, "ent_coef": 0.0, "vf_coef": 0.5, "max_grad_norm": 0.5},
    });
    let case_file = dir.path().join("case.json");
    std::fs::write(&case_file, case.to_string())?;
    std::fs::write(dir.path().join("ppo_sb3.py"), PPO_SB3)?;
    std::fs::write(dir.path().join("policy_torch.py"), POLICY_TORCH)?;
    let sb3_run = |case_file: &Path| python_json(&dir.path().join("ppo_sb3.py"), case_file, "SB3");
    let sb3_seconds =
        || -> anyhow::Result<f64> { sb3_run(&case_file)?["train_seconds"].as_f64().context("train_seconds") };

    // Rounds of the three back to back, so drift of the machine's speed
    // reaches all three alike; each ratio compares runs of the same round.
    let samples = (n * args.epochs as usize) as f64;
    let (mut ours, mut low, mut sb3) = (Vec::new(), Vec::new(), Vec::new());
    let (mut wait, mut low_wait) = (Vec::new(), Vec::new());
    let (mut lz4_wait, mut lz4_low) = (Vec::new(), Vec::new());
    for round in 0..args.repeat {
        tracing::info!(round = round + 1, of = args.repeat, "segdoom f32, segdoom bf16, SB3");
        let f = timed(Precision::F32)?;
        // The interleaved-lz4 bf16 update runs beside the planar one, before
        // it in odd rounds and after it in even ones, so neither has the
        // better place.
        let lz4 = || interleaved.as_ref().map(|r| timed_on(r, Precision::Bf16)).transpose();
        let early = if round % 2 == 1 { lz4()? } else { None };
        let b = timed(Precision::Bf16)?;
        let late = if round % 2 == 0 { lz4()? } else { None };
        ours.push(samples / f.seconds);
        low.push(samples / b.seconds);
        sb3.push(samples / sb3_seconds()?);
        wait.push(f.decode_seconds / f.seconds);
        low_wait.push(b.decode_seconds / b.seconds);
        if let Some(b) = early.or(late) {
            lz4_low.push(samples / b.seconds);
            lz4_wait.push(b.decode_seconds / b.seconds);
        }
    }
    let sb3_profile = if args.profile {
        tracing::info!("SB3 PPO.train() under torch.profiler");
        Some(Sb3Profile::measure(&case, dir.path(), &sb3_run)?)
    } else {
        None
    };
    let some_median = |v: &[f64]| (!v.is_empty()).then(|| median(v));
    let ratios: Vec<f64> = ours.iter().zip(&sb3).map(|(o, s)| o / s).collect();
    let low_ratios: Vec<f64> = low.iter().zip(&sb3).map(|(o, s)| o / s).collect();
    Ok(ThroughputRow {
        representation: name,
        samples: n,
        rounds: ours.len(),
        ratio_range: range(&ratios),
        bf16_ratio_range: range(&low_ratios),
        ratio: median(&ratios),
        bf16_ratio: median(&low_ratios),
        segdoom_samples_per_second: median(&ours),
        segdoom_bf16_samples_per_second: median(&low),
        sb3_samples_per_second: median(&sb3),
        decode_fraction: median(&wait),
        bf16_decode_fraction: median(&low_wait),
        bf16_decode_fraction_lz4: some_median(&lz4_wait),
        bf16_samples_per_second_lz4: some_median(&lz4_low),
        segdoom_flops_per_second: 3.0 * segdoom_policy::net::forward_flops(spec) * median(&ours),
        sb3_profile,
    })
}

/// Our recurrent update and sb3-contrib's on the same samples: the streams
/// cut to equal length (sb3-contrib's buffer is `[n_steps, n_envs]`), LSTM
/// states replayed from the zero state, the same split index per epoch.
fn recurrent_throughput(
    name: &'static str,
    spec: &NetworkSpec,
    streams: &[Vec<Step>],
    args: &LearnerBenchArgs,
) -> anyhow::Result<RecurrentRow> {
    let n_envs = streams.len().max(1);
    let per_env = args.samples.div_ceil(n_envs).min(streams.iter().map(Vec::len).min().unwrap_or(0));
    if per_env == 0 {
        bail!("no samples for the recurrent update");
    }
    let policy = Policy::new(spec.clone(), Device::Cpu, 0)?;
    let mut r = Rollout::new(spec.clone());
    for s in streams {
        r.add_stream(&s[..per_env], 0.0, &mut Carry::default(), 0.99, 0.95)?;
    }
    r.replay_states(&|_| Some(&policy), Device::Cpu)?;
    let n = r.len();
    let mut rng = SplitMix64(1);
    let splits: Vec<usize> = (0..args.epochs).map(|_| (rng.next_u64() % n as u64) as usize).collect();
    let config = PpoConfig { batch_size: args.batch, n_epochs: args.epochs, ..PpoConfig::default() };
    let timed = || -> anyhow::Result<segdoom_learner::update::UpdateStats> {
        let p = Policy::new(spec.clone(), Device::Cpu, 0)?;
        Ok(segdoom_learner::update::update_recurrent(
            &p,
            &mut Adam::new(1e-3),
            &r,
            &config,
            0,
            &splits,
            Device::Cpu,
            segdoom_learner::update::Decoding::for_device(Device::Cpu),
        )?)
    };
    let dir = tempfile::tempdir()?;
    let weights = dir.path().join("w.safetensors");
    policy.save(&weights)?;
    // sb3-contrib's layout: [n_steps, n_envs, ...]; ours is env after env.
    let all: Vec<usize> = (0..n).collect();
    let mb = r.minibatch(&all, Device::Cpu, tch::Kind::Float)?;
    let (e, t) = (n_envs as i64, per_env as i64);
    let by_step = |x: &Tensor| -> anyhow::Result<Tensor> {
        let mut shape = vec![e, t];
        shape.extend_from_slice(&x.size()[1..]);
        Ok(x.f_view(shape.as_slice())?.f_transpose(0, 1)?.f_contiguous()?)
    };
    let starts: Vec<f32> =
        streams.iter().flat_map(|s| s[..per_env].iter().map(|s| f32::from(u8::from(s.episode_start)))).collect();
    let (h, c) = r.lstm_states().context("a recurrent rollout")?;
    let hidden = i64::from(spec.lstm_hidden);
    let zeros = Tensor::zeros([n as i64], (tch::Kind::Float, Device::Cpu));
    let tensors = [
        ("obs", by_step(&mb.obs)?),
        ("actions", by_step(&mb.actions.to_kind(tch::Kind::Float))?),
        ("rewards", by_step(&zeros)?),
        ("episode_starts", by_step(&Tensor::from_slice(&starts))?),
        ("values", by_step(&mb.old_values)?),
        ("log_probs", by_step(&mb.old_log_prob)?),
        ("hidden", by_step(&Tensor::from_slice(h).f_view([n as i64, hidden])?)?),
        ("cell", by_step(&Tensor::from_slice(c).f_view([n as i64, hidden])?)?),
        ("last_values", Tensor::zeros([e], (tch::Kind::Float, Device::Cpu))),
        ("dones", Tensor::zeros([e], (tch::Kind::Float, Device::Cpu))),
    ];
    let rollout_file = dir.path().join("r.safetensors");
    let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, t)| (*k, t)).collect();
    Tensor::write_safetensors(&refs, &rollout_file)?;
    drop((tensors, mb));
    let case = serde_json::json!({
        "weights": weights, "rollout": rollout_file, "output": dir.path().join("out.safetensors"),
        "n_envs": n_envs, "n_steps": per_env, "batch_size": args.batch, "split_indices": splits, "time": true,
        "threads": tch::get_num_threads(),
        "hyper": {"n_epochs": args.epochs, "learning_rate": 1e-3, "gamma": 0.99, "gae_lambda": 0.95,
                  "clip_range": 0.2, "ent_coef": 0.0, "vf_coef": 0.5, "max_grad_norm": 0.5},
    });
    let case_file = dir.path().join("case.json");
    std::fs::write(&case_file, case.to_string())?;
    std::fs::write(dir.path().join("rppo_sb3.py"), RPPO_SB3)?;
    std::fs::write(dir.path().join("ppo_sb3.py"), PPO_SB3)?;
    std::fs::write(dir.path().join("policy_torch.py"), POLICY_TORCH)?;
    let sb3_run = |case_file: &Path| python_json(&dir.path().join("rppo_sb3.py"), case_file, "sb3-contrib");
    let sb3_seconds =
        || -> anyhow::Result<f64> { sb3_run(&case_file)?["train_seconds"].as_f64().context("train_seconds") };
    let samples = (n * args.epochs as usize) as f64;
    let (mut ours, mut theirs, mut wait) = (Vec::new(), Vec::new(), Vec::new());
    for round in 0..args.repeat {
        tracing::info!(round = round + 1, of = args.repeat, "recurrent: segdoom, sb3-contrib");
        // sb3-contrib first in every second round, so neither side always runs on
        // the warmer machine.
        if round % 2 == 1 {
            theirs.push(samples / sb3_seconds()?);
        }
        let u = timed()?;
        ours.push(samples / u.seconds);
        wait.push(u.decode_seconds / u.seconds);
        if round % 2 == 0 {
            theirs.push(samples / sb3_seconds()?);
        }
    }
    let sb3_contrib_profile = if args.profile {
        tracing::info!("sb3-contrib RecurrentPPO.train() under torch.profiler");
        Some(Sb3Profile::measure(&case, dir.path(), &sb3_run)?)
    } else {
        None
    };
    let ratios: Vec<f64> = ours.iter().zip(&theirs).map(|(o, s)| o / s).collect();
    Ok(RecurrentRow {
        representation: name,
        lstm_hidden: spec.lstm_hidden,
        samples: n,
        rounds: ours.len(),
        segdoom_samples_per_second: median(&ours),
        sb3_contrib_samples_per_second: median(&theirs),
        ratio: median(&ratios),
        ratio_range: range(&ratios),
        decode_fraction: median(&wait),
        sb3_contrib_profile,
    })
}

fn print_recurrent(r: &RecurrentRow, args: &LearnerBenchArgs) {
    println!(
        "recurrent (LSTM {}) {:<8} {:>7} samples, batch {}, {} epoch(s), median of {} rounds: sb3-contrib {:.0}/s, \
         segdoom {:.0}/s, {:.2}x ({:.2}-{:.2}), decoding {:.1}%",
        r.lstm_hidden,
        r.representation,
        r.samples,
        args.batch,
        args.epochs,
        r.rounds,
        r.sb3_contrib_samples_per_second,
        r.segdoom_samples_per_second,
        r.ratio,
        r.ratio_range.0,
        r.ratio_range.1,
        100.0 * r.decode_fraction
    );
    if let Some(p) = &r.sb3_contrib_profile {
        println!(
            "recurrent (LSTM {}) sb3-contrib RecurrentPPO.train() profiled: {:.2} s, convolution kernels {:.2} s, GEMM \
             {:.2} s, LSTM cell kernels {:.2} s: {:.0} % in convolution + GEMM ({:.0} % with the LSTM's), so the same \
             kernels with nothing around them would be {:.2}x sb3-contrib ({:.2}x counting its LSTM kernels as work \
             ours must do too); segdoom's ratio is {:.0} % ({:.0} %) of that",
            r.lstm_hidden,
            p.profiled_wall_seconds,
            p.convolution_seconds,
            p.gemm_seconds,
            p.lstm_seconds,
            100.0 * p.kernel_share,
            100.0 * p.kernel_share_with_lstm,
            1.0 / p.kernel_share,
            1.0 / p.kernel_share_with_lstm,
            100.0 * r.ratio * p.kernel_share,
            100.0 * r.ratio * p.kernel_share_with_lstm
        );
    }
}

/// Runs `script CASE` with the virtualenv's python and parses what it prints.
fn python_json(script: &Path, case_file: &Path, who: &str) -> anyhow::Result<serde_json::Value> {
    let out = Command::new(env!("SEGDOOM_PYTHON_EXE"))
        .arg(script)
        .arg(case_file)
        .output()
        .with_context(|| format!("cannot run the venv's python for {who}"))?;
    if !out.status.success() {
        bail!("{who} failed: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    serde_json::from_slice(&out.stdout).with_context(|| format!("{who} output"))
}

/// SB3's side: the script the update test uses, and the torch network it
/// imports, built in so the installed binary needs no checkout.
const PPO_SB3: &str = include_str!("../../python/checks/ppo_sb3.py");
const POLICY_TORCH: &str = include_str!("../../python/checks/policy_torch.py");
const RPPO_SB3: &str = include_str!("../../python/checks/rppo_sb3.py");

/// Runs the benchmark.
pub fn learner(args: LearnerBenchArgs) -> anyhow::Result<()> {
    let thesis = crate::thesis_map1();
    let game = args.game.config(thesis.is_file().then_some(thesis));
    game.validate()?;
    tracing::info!(envs = args.envs, steps = args.rollout_steps, "collecting an SS rollout of real play");
    let ss_streams = collect(&game, Representation::Ss, args.envs, args.rollout_steps)?;
    let ss = NetworkSpec::thesis(Representation::Ss, 1).with_frame(game.height, game.width);
    if args.recurrent_only {
        tracing::info!("recurrent PPO update throughput, SS + LSTM 64");
        let r = recurrent_throughput("SS+LSTM", &ss.clone().with_lstm(64), &ss_streams, &args)?;
        if args.json {
            let doc = serde_json::json!({
                "recurrent": r, "batch": args.batch, "epochs": args.epochs, "torch_threads": tch::get_num_threads(),
            });
            println!("{}", serde_json::to_string_pretty(&doc)?);
        } else {
            print_recurrent(&r, &args);
        }
        return Ok(());
    }
    let memory: Memory = rollout(&ss, &ss_streams, args.rollout_steps as usize)?.memory();
    tracing::info!("PPO update throughput, SS");
    let mut rows = vec![throughput("SS", &ss, &ss_streams, &args)?];
    let recurrent = if args.recurrent {
        tracing::info!("recurrent PPO update throughput, SS + LSTM 64");
        Some(recurrent_throughput("SS+LSTM", &ss.clone().with_lstm(64), &ss_streams, &args)?)
    } else {
        None
    };
    let per_env = (args.samples as u64).div_ceil(u64::from(args.envs));
    tracing::info!(steps = per_env, "collecting an RGB+SS rollout");
    let rgb_ss_streams = collect(&game, Representation::RgbSs, args.envs, per_env)?;
    let rgb_ss = NetworkSpec::thesis(Representation::RgbSs, 1).with_frame(game.height, game.width);
    tracing::info!("PPO update throughput, RGB+SS");
    rows.push(throughput("RGB+SS", &rgb_ss, &rgb_ss_streams, &args)?);
    let mib = |b: usize| b as f64 / (1024.0 * 1024.0);
    // The peak right after the update rounds, on the same threads.
    let peak = args.profile.then(|| crate::actor::gemm_peak(0.5));
    if args.json {
        let doc = serde_json::json!({
            "memory": {"samples": memory.samples, "bytes": memory.bytes, "raw_uint8_bytes": memory.raw_uint8_bytes,
                       "sb3_float32_bytes": memory.sb3_float32_bytes},
            "throughput": rows, "recurrent": recurrent, "batch": args.batch, "epochs": args.epochs, "torch_threads": tch::get_num_threads(),
            "gemm_flops_per_second": peak,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!(
        "rollout buffer, {} SS samples of real play ({} envs x {} steps, random policy)",
        memory.samples, args.envs, args.rollout_steps
    );
    println!("  segdoom (segv1 frames + per-sample fields) {:>10.2} MiB", mib(memory.bytes));
    println!("  raw uint8 observations                     {:>10.2} MiB", mib(memory.raw_uint8_bytes));
    println!("  SB3 float32 observations                   {:>10.2} MiB", mib(memory.sb3_float32_bytes));
    println!("  target: <= 16 MiB for 16,384 samples");
    println!();
    println!(
        "PPO update throughput, thesis network, batch {}, {} epoch(s), {} torch threads (both), median of {} rounds",
        args.batch,
        args.epochs,
        tch::get_num_threads(),
        args.repeat
    );
    println!(
        "{:<8} {:>7} {:>6} {:>9} {:>6} {:>18} {:>18} {:>16}",
        "", "samples", "SB3/s", "segdoom/s", "bf16/s", "ratio (range)", "bf16 (range)", "decoding f32/bf16"
    );
    for r in &rows {
        let pct = |x: f64| 100.0 * x;
        println!(
            "{:<8} {:>7} {:>6.0} {:>9.0} {:>6.0} {:>6.2}x ({:.2}-{:.2}) {:>6.2}x ({:.2}-{:.2}) {:>8.1}% / {:>4.1}%",
            r.representation,
            r.samples,
            r.sb3_samples_per_second,
            r.segdoom_samples_per_second,
            r.segdoom_bf16_samples_per_second,
            r.ratio,
            r.ratio_range.0,
            r.ratio_range.1,
            r.bf16_ratio,
            r.bf16_ratio_range.0,
            r.bf16_ratio_range.1,
            pct(r.decode_fraction),
            pct(r.bf16_decode_fraction)
        );
    }
    for r in &rows {
        if let (Some(share), Some(rate)) = (r.bf16_decode_fraction_lz4, r.bf16_samples_per_second_lz4) {
            println!(
                "{:<8} RGB as lz4-planar (what actors send): bf16 decoding {:.1}%, {:.0}/s; as interleaved lz4 (before): \
                 {:.1}%, {:.0}/s (same samples and rounds)",
                r.representation,
                100.0 * r.bf16_decode_fraction,
                r.segdoom_bf16_samples_per_second,
                100.0 * share,
                rate
            );
        }
    }
    if let Some(r) = &recurrent {
        print_recurrent(r, &args);
    }
    if let Some(peak) = peak {
        println!(
            "float32 matmul peak (1024x1024, {} torch threads, measured now): {:.1} GFLOP/s",
            tch::get_num_threads(),
            peak / 1e9
        );
        for r in &rows {
            println!(
                "{:<8} segdoom float32 update {:.1} GFLOP/s ({:.0} % of the matmul peak; fwd+bwd as 3x the forward FLOPs)",
                r.representation,
                r.segdoom_flops_per_second / 1e9,
                100.0 * r.segdoom_flops_per_second / peak
            );
            if let Some(p) = &r.sb3_profile {
                println!(
                    "{:<8} SB3 PPO.train() profiled: {:.2} s, convolution kernels {:.2} s, GEMM {:.2} s: {:.0} % in the \
                     kernels both sides run, so the same kernels with nothing around them would be {:.2}x SB3",
                    r.representation,
                    p.profiled_wall_seconds,
                    p.convolution_seconds,
                    p.gemm_seconds,
                    100.0 * p.kernel_share,
                    1.0 / p.kernel_share
                );
            }
        }
    }
    println!("SB3 and segdoom train in float32; bf16 is segdoom with precision = \"bf16\" (SB3 has no such mode)");
    println!("decoding: share of each update spent turning stored frames into the minibatch tensor");
    println!("targets: >= 2x SB3; decoding <= 5 % of update time");
    Ok(())
}
