//! The soak: a cluster on this machine (a router, a sync CartPole learner,
//! three actors and a recorder, each its own process and a client of the
//! router) trained for `SEGDOOM_SOAK_MINUTES` (default 20) while faults are
//! injected at random, one every 10-25 s: actor and learner kill -9 (the
//! learner resumed with `--resume`), an actor frozen with SIGSTOP for
//! 2-30 s (to the bus, a partition: its session stops answering), a hostile
//! burst (garbage, NaN, wrong-run chunks, replays, rogue u64::MAX weights),
//! a flood of 50 MB messages at the learner, and recorder kill -9. After
//! each, the cluster must be back: every role live, a new update. It ends
//! with a table: faults by kind and how many were survived, updates,
//! samples trained, samples dropped and messages refused by reason, and
//! peak resident memory per role.
//!
//! Not in CI (it is `#[ignore]`d): `scripts/soak --minutes M` runs it.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr, clippy::print_stdout)]

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use common::free_endpoint;
use prost::Message;
use segdoom_common::bus::BusArgs;
use segdoom_proto::v1::{EnvSteps, RolloutChunk, Step};
use zenoh::Wait;

const RUN: &str = "soak";

/// The binary under test: `SEGDOOM_BIN` (a copy, so a rebuild during a
/// 20-minute soak does not change what is restarted), else the built one.
fn bin() -> std::process::Command {
    match std::env::var_os("SEGDOOM_BIN") {
        Some(path) => {
            let mut c = std::process::Command::new(path);
            c.env_clear();
            c
        }
        None => common::bin(),
    }
}

/// One role's process, restarted as the soak says.
struct Proc {
    name: String,
    args: Vec<String>,
    child: Option<Child>,
    starts: u32,
    /// Peak resident set of every instance so far, in KiB.
    peak_kib: u64,
}

impl Proc {
    fn start(&mut self, logs: &Path) {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(logs.join(format!("{}.log", self.name)))
            .unwrap();
        let child = bin().args(&self.args).stdout(Stdio::null()).stderr(log).spawn().unwrap();
        self.child = Some(child);
        self.starts += 1;
    }

    fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// Reads this instance's VmHWM into the peak.
    fn sample(&mut self) {
        if let Some(pid) = self.pid()
            && let Ok(s) = std::fs::read_to_string(format!("/proc/{pid}/status"))
            && let Some(kib) =
                s.lines().find_map(|l| l.strip_prefix("VmHWM:")).and_then(|v| v.split_whitespace().next()?.parse().ok())
        {
            self.peak_kib = self.peak_kib.max(kib);
        }
    }

    fn signal(&mut self, sig: &str) {
        self.sample();
        if let Some(pid) = self.pid() {
            let _ = std::process::Command::new("kill").args([sig, &pid.to_string()]).status();
        }
    }

    fn kill(&mut self) {
        self.signal("-KILL");
        if let Some(mut c) = self.child.take() {
            let _ = c.wait();
        }
    }

    fn exited(&mut self) -> bool {
        self.child.as_mut().is_none_or(|c| c.try_wait().ok().flatten().is_some())
    }
}

/// `(kind, id) -> stats` of the run through `endpoint`.
fn status(endpoint: &str) -> BTreeMap<(String, String), BTreeMap<String, f64>> {
    let out = bin().args(["status", "--run", RUN, "--connect", endpoint, "--json", "--timeout", "3"]).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
    v["roles"]
        .as_array()
        .cloned()
        .unwrap_or_default()
        .iter()
        .map(|r| {
            let stats = r["stats"].as_object().cloned().unwrap_or_default();
            let stats = stats.iter().filter_map(|(k, v)| Some((k.clone(), v.as_f64()?))).collect();
            ((r["kind"].as_str().unwrap_or("").into(), r["id"].as_str().unwrap_or("").into()), stats)
        })
        .collect()
}

fn learner(s: &BTreeMap<(String, String), BTreeMap<String, f64>>) -> BTreeMap<String, f64> {
    s.iter().find(|((k, _), _)| k == "learner").map(|(_, v)| v.clone()).unwrap_or_default()
}

/// A 64-bit LCG: the soak's faults are random but replayable by seed.
struct Rng(u64);

impl Rng {
    fn below(&mut self, n: u64) -> u64 {
        self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 33) % n.max(1)
    }
}

#[derive(Default)]
struct Tally {
    injected: BTreeMap<&'static str, u32>,
    survived: BTreeMap<&'static str, u32>,
    /// Refusal and drop counters of every learner process, summed; the
    /// last one's steps.
    counters: BTreeMap<String, f64>,
    recovery_s: BTreeMap<&'static str, f64>,
}

#[test]
#[ignore = "a 20-minute soak: scripts/soak runs it"]
fn soak() {
    let minutes: f64 = std::env::var("SEGDOOM_SOAK_MINUTES").ok().and_then(|m| m.parse().ok()).unwrap_or(20.0);
    let seed: u64 = std::env::var("SEGDOOM_SOAK_SEED").ok().and_then(|m| m.parse().ok()).unwrap_or(1);
    let keep = std::env::var_os("SEGDOOM_SOAK_DIR").map(PathBuf::from);
    let tmp = tempfile::tempdir().unwrap();
    let dir = keep.unwrap_or_else(|| tmp.path().to_path_buf());
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let endpoint = free_endpoint();
    let preset = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/cartpole.toml")).unwrap();
    let config = dir.join("run.toml");
    std::fs::write(
        &config,
        preset
            .replace("run = \"cartpole\"", &format!("run = \"{RUN}\""))
            .replace("checkpoint_every = 100", "checkpoint_every = 10")
            .replace("total_steps = 200000", "total_steps = 1000000000"),
    )
    .unwrap();
    let bus = ["--connect", endpoint.as_str(), "--mode", "client"].map(String::from);
    let role = |name: &str, args: &[&str]| Proc {
        name: name.into(),
        args: args
            .iter()
            .map(|s| s.to_string())
            .chain(["--config".into(), config.display().to_string(), "--run".into(), RUN.into()])
            .chain(bus.clone())
            .collect(),
        child: None,
        starts: 0,
        peak_kib: 0,
    };
    let run_dir = dir.join("run").display().to_string();
    let mut router = Proc {
        name: "router".into(),
        args: vec!["router".into(), "--listen".into(), endpoint.clone()],
        child: None,
        starts: 0,
        peak_kib: 0,
    };
    router.start(&logs);
    let mut learner_p = role("learner", &["learner", "--run-dir", &run_dir]);
    learner_p.start(&logs);
    let learner_resume: Vec<String> = learner_p.args.iter().cloned().chain(["--resume".to_string()]).collect();
    let mut actors: Vec<Proc> =
        (0..3).map(|i| role(&format!("actor-{i}"), &["actor", "--id", &format!("actor-{i}")])).collect();
    for a in &mut actors {
        a.start(&logs);
    }
    let rec_dir = dir.join("recordings").display().to_string();
    let mut recorder = role("recorder", &["recorder", "--out", &rec_dir]);
    recorder.start(&logs);

    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let session = runtime.block_on(BusArgs::loopback(Vec::new(), vec![endpoint.clone()]).open()).unwrap();
    let key = |rest: &str| format!("segdoom/{RUN}/{rest}");

    let mut rng = Rng(seed);
    let mut tally = Tally::default();
    let started = Instant::now();
    let end = started + Duration::from_secs_f64(minutes * 60.0);
    // Up first: a few updates with every actor.
    let healthy = |what: &str, patience: Duration, floor: f64| -> Option<Duration> {
        let t = Instant::now();
        while t.elapsed() < patience {
            let s = status(&endpoint);
            let l = learner(&s);
            let actors = s.keys().filter(|(k, _)| k == "actor").count();
            let recorders = s.keys().filter(|(k, _)| k == "recorder").count();
            if actors == 3 && recorders == 1 && l.get("policy_version").is_some_and(|v| *v > floor) {
                return Some(t.elapsed());
            }
            std::thread::sleep(Duration::from_millis(500));
        }
        eprintln!("not healthy {patience:?} after {what}");
        None
    };
    assert!(
        healthy("the start", Duration::from_secs(120), 2.0).is_some(),
        "the cluster did not come up: see {}",
        logs.display()
    );
    let version = |s: &BTreeMap<(String, String), BTreeMap<String, f64>>| {
        learner(s).get("policy_version").copied().unwrap_or(0.0)
    };
    let progress = indicatif_free_progress(minutes);
    while Instant::now() < end {
        std::thread::sleep(Duration::from_secs(10 + rng.below(16)));
        for p in [&mut router, &mut learner_p, &mut recorder].into_iter().chain(actors.iter_mut()) {
            p.sample();
        }
        let before = status(&endpoint);
        let v0 = version(&before);
        let kind: &'static str = match rng.below(6) {
            0 => {
                let a = &mut actors[rng.below(3) as usize];
                a.kill();
                std::thread::sleep(Duration::from_secs(1));
                a.start(&logs);
                "actor kill -9"
            }
            1 => {
                for (k, v) in learner(&before) {
                    if k.starts_with("rejected_") || k.starts_with("dropped_") {
                        *tally.counters.entry(k).or_default() += v;
                    }
                }
                learner_p.kill();
                std::thread::sleep(Duration::from_secs(1));
                learner_p.args.clone_from(&learner_resume);
                learner_p.start(&logs);
                "learner kill -9 + --resume"
            }
            2 => {
                let secs = 2 + rng.below(29);
                let a = &mut actors[rng.below(3) as usize];
                a.signal("-STOP");
                std::thread::sleep(Duration::from_secs(secs));
                a.signal("-CONT");
                "actor frozen 2-30 s (partition)"
            }
            3 => {
                hostile_burst(&session, &key, Duration::from_secs(10));
                "hostile burst 10 s"
            }
            4 => {
                // 50 MB each, 20 of them: 1 GB at the learner's rollout key.
                let blob = vec![0x5au8; 50_000_000];
                // Block, not zenoh's default Drop: every one must arrive.
                for _ in 0..20 {
                    let _ = session
                        .put(key("rollout/actor-0"), blob.clone())
                        .congestion_control(zenoh::qos::CongestionControl::Block)
                        .wait();
                }
                "flood 20 x 50 MB"
            }
            _ => {
                recorder.kill();
                std::thread::sleep(Duration::from_secs(1));
                recorder.start(&logs);
                "recorder kill -9"
            }
        };
        *tally.injected.entry(kind).or_default() += 1;
        // Survived: every role live again and a newer version, in 90 s.
        match healthy(kind, Duration::from_secs(90), v0) {
            Some(t) => {
                *tally.survived.entry(kind).or_default() += 1;
                let r = tally.recovery_s.entry(kind).or_default();
                *r = r.max(t.as_secs_f64());
            }
            None => {
                // Bring it back for the next fault: restart what exited.
                for p in [&mut learner_p, &mut recorder].into_iter().chain(actors.iter_mut()) {
                    if p.exited() {
                        eprintln!("{} had exited; restarting it", p.name);
                        p.start(&logs);
                    }
                }
            }
        }
        progress(started.elapsed());
    }
    let last = status(&endpoint);
    for p in [&mut router, &mut learner_p, &mut recorder].into_iter().chain(actors.iter_mut()) {
        p.sample();
    }
    for (k, v) in learner(&last) {
        // Counters start at 0 with every learner process; steps resume.
        if k.starts_with("rejected_") || k.starts_with("dropped_") || k == "steps" {
            *tally.counters.entry(k).or_default() += v;
        }
    }
    let l = learner(&last);
    println!("\n## soak: {minutes} min, seed {seed}\n");
    println!("| fault | injected | survived | slowest recovery |\n|---|---|---|---|");
    for (k, n) in &tally.injected {
        println!(
            "| {k} | {n} | {} | {:.1} s |",
            tally.survived.get(k).copied().unwrap_or(0),
            tally.recovery_s.get(k).copied().unwrap_or(f64::NAN)
        );
    }
    let injected: u32 = tally.injected.values().sum();
    let survived: u32 = tally.survived.values().sum();
    println!("| **all** | {injected} | {survived} | |\n");
    println!("| | |\n|---|---|");
    println!("| updates | {} |", l.get("updates").copied().unwrap_or(0.0));
    println!("| policy version | {} |", l.get("policy_version").copied().unwrap_or(0.0));
    println!(
        "| samples trained (over every learner start) | {} |",
        tally.counters.get("steps").copied().unwrap_or(0.0)
    );
    for (k, v) in &tally.counters {
        if k != "steps" {
            println!("| {} | {v} |", k.replace('_', " "));
        }
    }
    println!("\n| role | starts | peak RSS (MiB) |\n|---|---|---|");
    for p in [&router, &learner_p, &recorder].into_iter().chain(actors.iter()) {
        println!("| {} | {} | {:.0} |", p.name, p.starts, p.peak_kib as f64 / 1024.0);
    }
    for p in [&mut learner_p, &mut recorder, &mut router].into_iter().chain(actors.iter_mut()) {
        p.signal("-INT");
    }
    std::thread::sleep(Duration::from_secs(5));
    for p in [&mut learner_p, &mut recorder, &mut router].into_iter().chain(actors.iter_mut()) {
        p.kill();
    }
    let (policy, _, _) = segdoom_learner::checkpoint::load(Path::new(&run_dir), tch::Device::Cpu).unwrap();
    assert!(policy.is_finite(), "the checkpoint holds non-finite weights");
    assert_eq!(survived, injected, "faults not survived: see {}", logs.display());
}

/// Prints the soak's progress every fault (a bar would fight the roles'
/// logs on a terminal).
fn indicatif_free_progress(minutes: f64) -> impl Fn(Duration) {
    move |t| eprintln!("soak: {:.1} of {minutes} min", t.as_secs_f64() / 60.0)
}

/// Malformed, wrong-run, NaN and replayed-looking chunks, and rogue
/// weights, for `d`.
fn hostile_burst(session: &zenoh::Session, key: &dyn Fn(&str) -> String, d: Duration) {
    let step = Step { vector_obs: vec![0.1; 4], log_prob: -0.7, policy_version: 1, ..Step::default() };
    let chunk = |edit: &dyn Fn(&mut RolloutChunk)| {
        let mut c = RolloutChunk {
            actor_id: "actor-0".into(),
            run_id: RUN.into(),
            sequence: 1 << 40,
            envs: vec![EnvSteps { env_index: 0, steps: vec![step.clone(); 4], ..EnvSteps::default() }],
            ..RolloutChunk::default()
        };
        edit(&mut c);
        c.encode_to_vec()
    };
    let spec = segdoom_policy::NetworkSpec::mlp(4, 2);
    let rogue =
        segdoom_policy::Policy::new(spec, tch::Device::Cpu, 666).unwrap().to_weights_message(RUN, u64::MAX, 1).unwrap();
    let bad: Vec<(String, Vec<u8>)> = vec![
        (key("rollout/actor-0"), b"\x0a\xff\xff\xff not protobuf".to_vec()),
        (key("rollout/actor-0"), chunk(&|c| c.run_id = "elsewhere".into())),
        (key("rollout/actor-0"), chunk(&|c| c.envs[0].steps[0].reward = f32::NAN)),
        (key("rollout/actor-0"), chunk(&|c| c.envs[0].steps[1].action = 9)),
        (key("rollout/actor-1"), chunk(&|c| c.sequence = 0)),
        (key("rollout/intruder"), chunk(&|c| c.actor_id = "intruder".into())),
        (key("weights"), rogue),
        (key("weights"), b"garbage".to_vec()),
    ];
    let t = Instant::now();
    while t.elapsed() < d {
        for (k, b) in &bad {
            let _ = session.put(k.as_str(), b.clone()).wait();
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}
