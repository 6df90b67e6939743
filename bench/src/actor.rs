//! `segdoom bench actor`: agent steps/s of the actor beside the raw `vizdoom`
//! Python loop with the same game settings, measured in the same run, and
//! the bytes each agent step costs on the bus per representation.
//!
//! Each network row also gets its ceiling, measured in the same run: the
//! actor steps its envs, then runs one batched forward pass while they
//! wait, so with the engine at the raw loop's `R` steps/s (all envs
//! together) and the network at `F` FLOPs a sample on a CPU of `P` FLOP/s
//! (a large float32 matmul's rate, timed with tch on every core, for
//! 0.5 s a round: the best round) an agent
//! step costs at least `1/R + F/P` seconds: the ceiling is
//! `1 / (1/R + F/P)` steps/s, whatever the number of envs (`n` envs: `n/R`
//! engine plus `n F/P` network per batch).

use std::io::Write;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, bail};
use pyo3::prelude::*;
use segdoom_actor::config::ActorConfig;
use segdoom_actor::env::{DoomEnvConfig, EnvConfig};
use segdoom_actor::game::GameConfig;
use segdoom_actor::service::ActorReport;
use segdoom_common::bus::BusArgs;
use segdoom_common::keys::{self, RunId};
use segdoom_common::shutdown::Shutdown;
use segdoom_inference::InferenceMode;
use segdoom_inference::PolicyKind;
use segdoom_inference::serve::ServeConfig;
use segdoom_policy::{ActPrecision, Agreement, Representation};
use serde::Serialize;
use zenoh::Wait;

/// The baseline loop, run by the venv's interpreter.
const RAW_LOOP: &str = include_str!("../python/raw_loop.py");

/// `segdoom bench actor` arguments.
#[derive(Debug, clap::Args)]
pub struct ActorBenchArgs {
    /// The game [default WAD: the thesis Map 1 in SEGDOOM_MAPS or ../shared/maps/segdoom beside the checkout if it
    /// is there, else vizdoom's bundled multi_deathmatch.wad].
    #[command(flatten)]
    game: crate::game_args::GameArgs,
    /// Agent steps per environment in each measurement.
    #[arg(long, default_value_t = 1000)]
    steps: u64,
    /// Environments in the actor; the baseline runs as many raw loops side by side.
    #[arg(long, default_value_t = 1)]
    envs: u32,
    /// Measurements per row, interleaved; the median is reported.
    #[arg(long, default_value_t = 3)]
    repeat: u32,
    /// Rows to measure (raw is always measured); `ss_central` also runs SS
    /// with `inference = "central"`, the service on a second session of
    /// this process over loopback; `ss_int8` and `rgb_ss_int8` act with
    /// `act_precision = "int8"` and are also checked against float32 (see
    /// `--policy`).
    #[arg(long, value_delimiter = ',', default_value = "random,rgb,ss,rgb_ss,ss_stack")]
    rows: Vec<String>,
    /// libtorch's intra-op threads for the actor (and the forward timings)
    /// [default: the actor's, one per core its envs leave free, at least 1].
    /// The matmul peak always runs on every core: the ceiling is the
    /// machine's.
    #[arg(long)]
    torch_threads: Option<u32>,
    /// How long a ready env waits for the others to share its forward pass,
    /// in ms [default: the actor's].
    #[arg(long)]
    batch_wait_ms: Option<f64>,
    /// For the int8 rows' check: policies (`policy.safetensors` files, or
    /// checkpoint directories holding one), comma-separated; each int8 row
    /// takes the one of its network, which plays `--check-steps` steps of
    /// the game, and its int8 copy is compared with it on every observation
    /// [default: the seeded network, whose near-uniform actions make the
    /// check weak].
    #[arg(long, value_delimiter = ',')]
    policy: Vec<std::path::PathBuf>,
    /// Steps of the int8 check.
    #[arg(long, default_value_t = 1000)]
    check_steps: u32,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Clone, Serialize)]
struct Row {
    name: String,
    steps_per_second: f64,
    runs: Vec<f64>,
    /// Mean bytes on the wire per agent step (received by a subscriber).
    wire_bytes_per_step: Option<f64>,
    /// The network's FLOPs per sample (0 for the random policy; None for the raw loop).
    forward_flops: Option<f64>,
    /// The acting forward pass at the bench's batch (one sample per env),
    /// timed alone in this process, in ms (None without a network).
    forward_ms: Option<f64>,
    /// The most a float32 actor can reach: `1 / (1/raw + forward_flops / peak)`.
    ceiling_steps_per_second: Option<f64>,
    /// `steps_per_second / ceiling_steps_per_second`.
    of_ceiling: Option<f64>,
}

/// The CPU's float32 matmul rate in FLOP/s: 1024x1024 products on
/// libtorch's intra-op threads for about `seconds` (after one warm-up).
pub(crate) fn gemm_peak(seconds: f64) -> f64 {
    let opts = (tch::Kind::Float, tch::Device::Cpu);
    let (a, b) = (tch::Tensor::rand([1024, 1024], opts), tch::Tensor::rand([1024, 1024], opts));
    let _ = a.matmul(&b);
    let started = std::time::Instant::now();
    let mut products = 0u32;
    while started.elapsed().as_secs_f64() < seconds {
        let _ = a.matmul(&b);
        products += 1;
    }
    f64::from(products) * 2.0 * 1024f64.powi(3) / started.elapsed().as_secs_f64()
}

/// Milliseconds of the acting forward pass of `spec` for `envs` samples
/// (the median of rounds of 20 over about `seconds`).
fn forward_ms(
    spec: &segdoom_policy::NetworkSpec,
    precision: ActPrecision,
    envs: u32,
    seconds: f64,
) -> anyhow::Result<f64> {
    let policy = segdoom_policy::Policy::new(spec.clone(), tch::Device::Cpu, 0)?;
    let frozen = policy.inference_as(precision)?;
    let shape = [i64::from(envs), i64::from(spec.channels()), i64::from(spec.height), i64::from(spec.width)];
    let x = tch::Tensor::rand(shape, (tch::Kind::Float, tch::Device::Cpu));
    let _ = frozen.forward(&x);
    let started = std::time::Instant::now();
    let mut rounds = Vec::new();
    while started.elapsed().as_secs_f64() < seconds || rounds.is_empty() {
        let t = std::time::Instant::now();
        for _ in 0..20 {
            let _ = frozen.forward(&x);
        }
        rounds.push(t.elapsed().as_secs_f64() * 1e3 / 20.0);
    }
    Ok(median(&rounds))
}

/// The median of `v` (the upper middle one for an even count; 0 when empty).
pub(crate) fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() { 0.0 } else { s[s.len() / 2] }
}

fn game(args: &ActorBenchArgs) -> anyhow::Result<GameConfig> {
    let thesis = crate::thesis_map1();
    let fallback = if thesis.is_file() {
        Some(thesis)
    } else {
        if args.game.wad.is_none() {
            tracing::warn!(wad = %thesis.display(), "not found: benchmarking vizdoom's bundled map (pass --wad or --maps-dir)");
        }
        None
    };
    let config = args.game.config(fallback);
    config.validate()?;
    Ok(config)
}

/// `envs` raw loops side by side; their summed steps/s.
fn raw_loops(game: &GameConfig, args: &ActorBenchArgs, round: u32) -> anyhow::Result<f64> {
    let wad = match &game.wad {
        Some(w) => w.to_string_lossy().into_owned(),
        None => segdoom_pyhost::with_python(|py| {
            let dir: String = py.import("vizdoom")?.getattr("scenarios_path")?.extract()?;
            Ok(format!("{dir}/multi_deathmatch.wad"))
        })?,
    };
    let mut children = Vec::new();
    for i in 0..args.envs {
        let mut cmd = Command::new(env!("SEGDOOM_PYTHON_EXE"));
        cmd.arg("-")
            .args(["--wad", &wad, "--map", &game.map])
            .args(["--bots", &game.bots.to_string(), "--timeout", &game.episode_timeout.to_string()])
            .args(["--steps", &args.steps.to_string(), "--warmup", "0"])
            .args(["--width", &game.width.to_string(), "--height", &game.height.to_string()])
            .args(["--seed", &(round * 100 + i).to_string()]);
        if let Some(b) = &game.bots_cfg {
            cmd.arg("--bots-cfg").arg(b);
        }
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .context("cannot start the venv's python for the raw loop")?;
        child.stdin.take().context("stdin")?.write_all(RAW_LOOP.as_bytes())?;
        children.push(child);
    }
    let mut total = 0.0;
    for child in children {
        let out = child.wait_with_output()?;
        if !out.status.success() {
            bail!("the raw vizdoom loop failed: {}", String::from_utf8_lossy(&out.stderr).trim());
        }
        let line = String::from_utf8_lossy(&out.stdout);
        let v: serde_json::Value = serde_json::from_str(line.trim()).context("raw loop output")?;
        total += v["steps_per_second"].as_f64().context("steps_per_second")?;
    }
    Ok(total)
}

struct Bus {
    actor: zenoh::Session,
    received: Arc<AtomicU64>,
    counter: zenoh::Session,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

fn bus(run: &RunId) -> anyhow::Result<Bus> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let open = |a: BusArgs| zenoh::open(a.zenoh_config()?).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"));
    let counter = open(BusArgs::loopback(vec![ep.clone()], vec![]))?;
    let actor = open(BusArgs::loopback(vec![], vec![ep]))?;
    let received = Arc::new(AtomicU64::new(0));
    let r = received.clone();
    let subscriber = counter
        .declare_subscriber(keys::rollout_all(run)?)
        .callback(move |s| {
            r.fetch_add(s.payload().len() as u64, Ordering::Relaxed);
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    // Let the two peers meet, so the first chunk has a subscriber.
    std::thread::sleep(std::time::Duration::from_millis(500));
    Ok(Bus { actor, received, counter, _subscriber: subscriber })
}

fn actor_config(
    game: &GameConfig,
    args: &ActorBenchArgs,
    policy: PolicyKind,
    representation: Representation,
) -> ActorConfig {
    ActorConfig {
        run: "bench".into(),
        id: Some("bench-actor".into()),
        envs: args.envs,
        policy,
        torch_threads: args.torch_threads,
        batch_wait_ms: args.batch_wait_ms.unwrap_or(ActorConfig::default().batch_wait_ms),
        weights_query_ms: 50,
        stats_interval_s: 3600.0,
        env: EnvConfig::Doom(DoomEnvConfig { representation, stack: 4, game: game.clone(), ..Default::default() }),
        ..ActorConfig::default()
    }
}

fn actor_run(
    bus: &Bus,
    game: &GameConfig,
    args: &ActorBenchArgs,
    row: &RowKind,
    round: u32,
) -> anyhow::Result<(ActorReport, u64)> {
    let config = ActorConfig {
        seed: u64::from(round) * 100,
        inference: row.inference,
        act_precision: row.precision,
        ..actor_config(game, args, row.policy, row.repr)
    };
    let before = bus.received.load(Ordering::Relaxed);
    let (_trigger, shutdown) = Shutdown::new();
    let report = if row.inference == InferenceMode::Central {
        // The service on the other session (both act at version 0, the
        // seeded network: no learner here).
        let serve = ServeConfig::new(RunId::new(config.run.clone())?, config.env.spec()?, "cpu");
        let (stop, serving) = Shutdown::new();
        std::thread::scope(|s| {
            let service = s.spawn(|| segdoom_inference::serve::serve(&bus.counter, &serve, &serving));
            // Let its queryable reach the actor's session.
            std::thread::sleep(std::time::Duration::from_millis(300));
            let report = segdoom_actor::service::run(&config, &bus.actor, Some(args.steps), &shutdown);
            stop.trigger();
            let served = service.join().map_err(|_| anyhow::anyhow!("the inference service panicked"))??;
            tracing::info!(
                requests = served.requests,
                largest_batch = served.largest_batch,
                "central inference served"
            );
            anyhow::Ok(report?)
        })?
    } else {
        segdoom_actor::service::run(&config, &bus.actor, Some(args.steps), &shutdown)?
    };
    // Wait for the last chunk to arrive.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while bus.received.load(Ordering::Relaxed) - before < report.rollout_bytes && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    Ok((report, bus.received.load(Ordering::Relaxed) - before))
}

/// One row: who acts, on what, and where the forward passes run.
#[derive(Debug, Clone, Copy)]
struct RowKind {
    policy: PolicyKind,
    repr: Representation,
    inference: InferenceMode,
    precision: ActPrecision,
    name: &'static str,
}

fn parse_row(name: &str) -> anyhow::Result<RowKind> {
    let (n, l) = (PolicyKind::Network, InferenceMode::Local);
    let row =
        |policy, repr, inference, name| RowKind { policy, repr, inference, precision: ActPrecision::Float32, name };
    let int8 = |repr, name| RowKind { precision: ActPrecision::Int8, ..row(n, repr, l, name) };
    Ok(match name {
        "random" => row(PolicyKind::Random, Representation::Ss, l, "actor, random policy (SS on the wire)"),
        "rgb" => row(n, Representation::Rgb, l, "actor, thesis network, RGB"),
        "ss" => row(n, Representation::Ss, l, "actor, thesis network, SS"),
        "rgb_ss" => row(n, Representation::RgbSs, l, "actor, thesis network, RGB+SS"),
        "ss_stack" => row(n, Representation::SsStack, l, "actor, thesis network, SS(4)"),
        // The service on another session of this process, over loopback:
        // what a round trip per step costs where the network is no faster.
        "ss_central" => row(n, Representation::Ss, InferenceMode::Central, "actor, SS, central inference (loopback)"),
        "ss_int8" => int8(Representation::Ss, "actor, thesis network, SS, int8"),
        "rgb_ss_int8" => int8(Representation::RgbSs, "actor, thesis network, RGB+SS, int8"),
        other => {
            bail!("unknown row {other:?}: use random, rgb, ss, rgb_ss, ss_stack, ss_central, ss_int8, rgb_ss_int8")
        }
    })
}

/// Runs the benchmark and prints the table.
pub fn actor(args: ActorBenchArgs) -> anyhow::Result<()> {
    let game = game(&args)?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get() as i32);
    let acting_threads = actor_config(&game, &args, PolicyKind::Network, Representation::Ss).acting_threads() as i32;
    let rows: Vec<_> = args.rows.iter().map(|r| parse_row(r)).collect::<anyhow::Result<_>>()?;
    let run = RunId::new("bench")?;
    let bus = bus(&run)?;
    let mut raw = Vec::new();
    let mut peaks = Vec::new();
    let mut measured: Vec<(Vec<f64>, Vec<f64>)> = vec![(Vec::new(), Vec::new()); rows.len()];
    for round in 0..args.repeat.max(1) {
        tracing::info!(round = round + 1, of = args.repeat, "raw vizdoom loop");
        raw.push(raw_loops(&game, &args, round)?);
        // On every core (the actor sets its own threads when it starts).
        tch::set_num_threads(cores);
        peaks.push(gemm_peak(0.5));
        for (row, (rates, bytes)) in rows.iter().zip(measured.iter_mut()) {
            let name = row.name;
            tracing::info!(round = round + 1, of = args.repeat, "{name}");
            let (report, received) = actor_run(&bus, &game, &args, row, round)?;
            if received != report.rollout_bytes {
                bail!("{name}: published {} rollout bytes, the subscriber got {received}", report.rollout_bytes);
            }
            rates.push(report.steps_per_second());
            bytes.push(received as f64 / report.steps.max(1) as f64);
        }
    }
    // The peak: the best round's (other load on the cores only lowers it).
    let (raw_rate, peak) = (median(&raw), peaks.iter().copied().fold(0.0, f64::max));
    tch::set_num_threads(acting_threads);
    let mut table = vec![Row {
        name: "raw vizdoom Python loop (baseline)".into(),
        steps_per_second: raw_rate,
        runs: raw,
        wire_bytes_per_step: None,
        forward_flops: None,
        forward_ms: None,
        ceiling_steps_per_second: None,
        of_ceiling: None,
    }];
    let mut checks = Vec::new();
    for row in rows.iter().filter(|r| r.precision == ActPrecision::Int8) {
        tracing::info!(steps = args.check_steps, "{}: int8 against float32 on the game's observations", row.name);
        let (who, agreement) = int8_check(&game, &args, row.repr)?;
        checks.push((row.name, who, agreement));
    }
    for (row, (rates, bytes)) in rows.iter().zip(measured) {
        let (policy, repr, name) = (&row.policy, &row.repr, &row.name);
        let (flops, forward) = match policy {
            PolicyKind::Random => (0.0, None),
            PolicyKind::Network => {
                let spec = actor_config(&game, &args, *policy, *repr).env.spec()?;
                (segdoom_policy::net::forward_flops(&spec), Some(forward_ms(&spec, row.precision, args.envs, 0.3)?))
            }
        };
        let ceiling = 1.0 / (1.0 / raw_rate + flops / peak);
        let rate = median(&rates);
        table.push(Row {
            name: (*name).into(),
            steps_per_second: rate,
            runs: rates,
            wire_bytes_per_step: Some(median(&bytes)),
            forward_flops: Some(flops),
            forward_ms: forward,
            ceiling_steps_per_second: Some(ceiling),
            of_ceiling: Some(rate / ceiling),
        });
    }
    // One batched engine step: every env steps once, side by side.
    let engine_ms = 1e3 * f64::from(args.envs) / raw_rate;
    let wad = game.wad.as_ref().map_or("vizdoom multi_deathmatch.wad".into(), |w| w.display().to_string());
    if args.json {
        let doc = serde_json::json!({
            "wad": wad, "map": game.map, "bots": game.bots, "envs": args.envs,
            "steps_per_env": args.steps, "repeat": args.repeat, "torch_threads": acting_threads, "peak_threads": cores,
            "gemm_flops_per_second": peak, "gemm_runs": peaks, "engine_ms_per_batch": engine_ms, "rows": table,
            "int8_checks": checks.iter().map(|(name, policy, a)| serde_json::json!({
                "row": name, "policy": policy, "agreement": a,
            })).collect::<Vec<_>>(),
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!(
        "agent steps/s, {wad} {}, {} bots, {} env(s), {} steps per env, median of {}",
        game.map, game.bots, args.envs, args.steps, args.repeat
    );
    println!(
        "engine {engine_ms:.2} ms per batched step of {} env(s); float32 matmul peak {:.1} GFLOP/s on all {cores} \
         core(s) (measured now); the actor ran {acting_threads} torch thread(s), batch wait {} ms",
        args.envs,
        peak / 1e9,
        actor_config(&game, &args, PolicyKind::Network, Representation::Ss).batch_wait_ms
    );
    println!();
    println!(
        "{:<40} {:>9} {:>8} {:>13} {:>7} {:>8} {:>10} {:>8} {:>8}   runs",
        "", "steps/s", "vs raw", "wire B/step", "MFLOP", "fwd ms", "@peak ms", "ceiling", "of ceil"
    );
    let base = table[0].steps_per_second;
    let or_dash = |v: Option<String>| v.unwrap_or_else(|| "-".into());
    for r in &table {
        let bytes = or_dash(r.wire_bytes_per_step.map(|b| format!("{b:.0}")));
        let runs: Vec<String> = r.runs.iter().map(|v| format!("{v:.0}")).collect();
        // The network's batch at the matmul peak, against its measured time.
        let at_peak = r.forward_flops.map(|f| 1e3 * f * f64::from(args.envs) / peak);
        println!(
            "{:<40} {:>9.0} {:>7.1}% {:>13} {:>7} {:>8} {:>10} {:>8} {:>8}   {}",
            r.name,
            r.steps_per_second,
            100.0 * r.steps_per_second / base,
            bytes,
            or_dash(r.forward_flops.map(|f| format!("{:.1}", f / 1e6))),
            or_dash(r.forward_ms.map(|m| format!("{m:.2}"))),
            or_dash(at_peak.map(|m| format!("{m:.2}"))),
            or_dash(r.ceiling_steps_per_second.map(|c| format!("{c:.0}"))),
            or_dash(r.of_ceiling.map(|o| format!("{:.0}%", 100.0 * o))),
            runs.join(" ")
        );
    }
    println!();
    println!(
        "targets: random policy >= 95% of the raw loop; SS <= 1024 B on the wire per agent step; \
         SS and RGB+SS >= 75% of the ceiling (2 envs)"
    );
    if !checks.is_empty() {
        println!();
        println!(
            "int8 against float32 on {} observations of the game, played by the float32 policy:",
            args.check_steps
        );
        println!("{:<40} {:>10} {:>10} {:>8} {:>10}   policy", "", "mean KL", "max KL", "argmax", "max |dV|");
        for (name, policy, a) in &checks {
            println!(
                "{name:<40} {:>10.2e} {:>10.2e} {:>7.1}% {:>10.4}   {policy}",
                a.mean_kl,
                a.max_kl,
                100.0 * a.argmax,
                a.max_value_diff
            );
        }
        println!("targets: mean KL <= 1e-3 and argmax agreement >= 99% (issue 20)");
    }
    Ok(())
}

/// The int8 check: the float32 policy plays `--check-steps` steps of the
/// game (sampling its actions, one env), and its int8 copy is compared with
/// it on every observation it saw.
fn int8_check(game: &GameConfig, args: &ActorBenchArgs, repr: Representation) -> anyhow::Result<(String, Agreement)> {
    let config = actor_config(game, args, PolicyKind::Network, repr);
    let spec = config.env.spec()?;
    let mut policy = None;
    for path in &args.policy {
        let file = if path.is_dir() { path.join("policy.safetensors") } else { path.clone() };
        let p = segdoom_policy::Policy::load(&file, tch::Device::Cpu)
            .with_context(|| format!("--policy {}", file.display()))?;
        if *p.spec() == spec {
            policy = Some((file.display().to_string(), p));
            break;
        }
    }
    if policy.is_none() && !args.policy.is_empty() {
        tracing::warn!("no --policy has the {repr:?} row's network ({spec:?}): checking the seeded one");
    }
    let (who, policy) = match policy {
        Some(found) => found,
        None => (
            "the seeded network (weak: near-uniform actions)".into(),
            segdoom_policy::Policy::new(spec.clone(), tch::Device::Cpu, 0)?,
        ),
    };
    let (reference, int8) = (policy.inference()?, policy.inference_as(ActPrecision::Int8)?);
    let mut env = segdoom_actor::env::Env::start(&config.env, 7)?;
    let mut obs = env.reset()?;
    let (c, h, w) = (i64::from(spec.channels()), i64::from(spec.height), i64::from(spec.width));
    let mut seen: Vec<u8> = Vec::new();
    let mut rng = segdoom_policy::SplitMix64(7);
    for _ in 0..args.check_steps {
        let x = tch::Tensor::from_slice(&obs.input).view([1, c, h, w]);
        let out = reference.forward(&segdoom_policy::obs::preprocess(&spec, &x));
        let log_p: Vec<f32> = Vec::try_from(out.logits.log_softmax(-1, tch::Kind::Float).view(-1))?;
        let action = segdoom_inference::acting::sample(&log_p, &mut rng);
        seen.extend_from_slice(&obs.input);
        obs = env.step(action)?.next;
    }
    let n = i64::from(args.check_steps);
    let bytes = tch::Tensor::from_slice(&seen).view([n, c, h, w]);
    // In batches of 8 (int8's largest: see segdoom_policy::net), each made
    // floats on its own, so memory stays the bytes' size.
    let (mut want, mut got) = (Vec::new(), Vec::new());
    for part in bytes.split(8, 0) {
        let x = segdoom_policy::obs::preprocess(&spec, &part);
        want.push(reference.forward(&x));
        got.push(int8.forward(&x));
    }
    let cat = |outs: &[segdoom_policy::PolicyOutput]| segdoom_policy::PolicyOutput {
        logits: tch::Tensor::cat(&outs.iter().map(|o| o.logits.shallow_clone()).collect::<Vec<_>>(), 0),
        values: tch::Tensor::cat(&outs.iter().map(|o| o.values.shallow_clone()).collect::<Vec<_>>(), 0),
    };
    Ok((who, segdoom_policy::agreement(&cat(&want), &cat(&got))?))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The baseline presses the same buttons as the actor for every action.
    #[test]
    fn raw_loop_plays_the_thesis_actions() {
        let (buttons, actions): (Vec<String>, Vec<Vec<f64>>) = segdoom_pyhost::with_python(|py| {
            let code =
                std::ffi::CString::new(RAW_LOOP).map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))?;
            let m = pyo3::types::PyModule::from_code(py, &code, c"raw_loop.py", c"raw_loop")?;
            Ok((m.getattr("BUTTONS")?.extract()?, m.getattr("ACTIONS")?.extract()?))
        })
        .unwrap();
        assert_eq!(buttons, segdoom_actor::actions::BUTTONS);
        assert_eq!(actions.len(), 18);
        for (i, a) in actions.iter().enumerate() {
            assert_eq!(a.as_slice(), segdoom_actor::actions::buttons(i).unwrap().as_slice(), "action {i}");
        }
    }
}
