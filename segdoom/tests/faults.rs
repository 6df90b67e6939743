//! Faults, with real processes and zenoh on loopback.
//!
//! A hostile bus: while `segdoom train` runs a 3-actor CartPole run, a
//! foreign zenoh session connected to its router puts malformed, oversized,
//! wrong-run, wrong-network, NaN-laden, out-of-range, replayed and
//! unannounced messages on the run's rollout, episode, weights and stats
//! keys, and answers `weights/latest` with a rogue policy of version
//! u64::MAX. The run trains on: no role exits, versions keep rising, the
//! weights stay finite, and `segdoom status` shows every refusal counted
//! under its reason. (The rogue starts once the actors act with the
//! learner's weights: without TLS, an actor that joins while an impostor
//! answers `weights/latest` cannot tell the two apart; see the README's
//! trust model.) Then actors are killed with SIGKILL, one after another:
//! `train` starts each again and the run trains on. A learner is killed
//! with SIGKILL and resumed under live actors, and killed inside its
//! checkpoint save at its failpoints. A learner stopped and resumed on a
//! recorded chunk stream ends bit for bit where an uninterrupted one does.
//!
//! CI runs lean counts; `scripts/faults` sets `SEGDOOM_FAULTS_FULL=1` for
//! the full ones (10 actor kills, 5 learner restarts, every
//! failpoint).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use common::{bin, free_endpoint, learner_stat, run_status, wait_for_role};
use prost::Message;
use segdoom_common::bus::BusArgs;
use segdoom_policy::{NetworkSpec, Policy};
use segdoom_proto::v1::{EncodedFrame, EnvSteps, EpisodeSummary, RolloutChunk, Step};
use zenoh::Wait;

const RUN: &str = "hostile";

/// Kills `segdoom train` if the test ends early (its roles stop when it goes).
struct Reap(std::process::Child);

impl Drop for Reap {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A `segdoom router` listening on `endpoint`, stopped when dropped.
fn router(endpoint: &str) -> Reap {
    let child = bin()
        .args(["router", "--listen", endpoint])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    Reap(child)
}

fn status(endpoint: &str) -> BTreeMap<(String, String), BTreeMap<String, f64>> {
    run_status(endpoint, RUN)
}

/// A CartPole chunk from `actor` that `edit` may damage.
fn chunk(actor: &str, sequence: u64, edit: impl Fn(&mut RolloutChunk)) -> Vec<u8> {
    let step = Step { vector_obs: vec![0.1; 4], log_prob: -0.7, policy_version: 1, ..Step::default() };
    let mut c = RolloutChunk {
        actor_id: actor.into(),
        run_id: RUN.into(),
        sequence,
        envs: vec![EnvSteps { env_index: 0, steps: vec![step; 4], ..EnvSteps::default() }],
        ..RolloutChunk::default()
    };
    edit(&mut c);
    c.encode_to_vec()
}

#[test]
fn a_hostile_bus_neither_stops_nor_poisons_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = free_endpoint();
    // The CartPole preset with a 1 MiB message limit, so "oversized" is cheap.
    let preset = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/cartpole.toml")).unwrap();
    let config = dir.path().join("run.toml");
    std::fs::write(&config, preset.replace("[learner]\n", "[learner]\nmax_message_mib = 1\n")).unwrap();
    let run_dir = dir.path().join("run");
    let log = std::fs::File::create(dir.path().join("train.log")).unwrap();
    let train = bin()
        .args(["train", "--config", config.to_str().unwrap(), "--run", RUN, "--actors", "3"])
        .args(["--total-steps", "10000000", "--listen", &endpoint, "--run-dir", run_dir.to_str().unwrap()])
        .stdout(std::process::Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    let mut train = Reap(train);
    let train_log = || std::fs::read_to_string(dir.path().join("train.log")).unwrap_or_default();
    wait_for_role(&endpoint, RUN, "learner");
    wait_for_role(&endpoint, RUN, "actor");

    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let session = runtime.block_on(BusArgs::loopback(Vec::new(), vec![endpoint.clone()]).open()).unwrap();
    let key = |rest: &str| format!("segdoom/{RUN}/{rest}");
    // A real chunk to replay later: any after the first of its actor.
    let rollouts = session.declare_subscriber(key("rollout/*")).wait().unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    let (replay_key, replay) = loop {
        assert!(Instant::now() < deadline, "no rollout seen: {}", train_log());
        let s = rollouts.recv_timeout(Duration::from_secs(1)).unwrap();
        let Some(s) = s else { continue };
        let bytes = s.payload().to_bytes().into_owned();
        if RolloutChunk::decode(bytes.as_slice()).unwrap().sequence > 0 {
            break (s.key_expr().to_string(), bytes);
        }
    };
    drop(rollouts);
    let actor = replay_key.rsplit('/').next().unwrap().to_string();
    // Both actors act with the learner's weights before the impostor comes.
    let started = Instant::now();
    let version_at_start = loop {
        let s = status(&endpoint);
        let actors: Vec<f64> = s
            .iter()
            .filter(|((k, _), _)| k == "actor")
            .map(|(_, v)| v.get("policy_version").copied().unwrap_or(-1.0))
            .collect();
        if actors.len() == 3 && actors.iter().all(|v| *v >= 1.0) {
            break learner_stat(&s, "policy_version");
        }
        assert!(started.elapsed() < Duration::from_secs(60), "actors never got weights: {s:?}");
        std::thread::sleep(Duration::from_millis(500));
    };

    let spec = NetworkSpec::mlp(4, 2);
    let rogue = Policy::new(spec.clone(), tch::Device::Cpu, 666).unwrap().to_weights_message(RUN, u64::MAX, 1).unwrap();
    let poisoned = {
        let p = Policy::new(spec, tch::Device::Cpu, 667).unwrap();
        tch::no_grad(|| {
            for (_, mut v) in p.var_store().variables() {
                let _ = v.fill_(f64::NAN);
            }
        });
        p.to_weights_message(RUN, version_at_start as u64 + 1, 1).unwrap()
    };
    let answer = rogue.clone();
    let _impostor = session
        .declare_queryable(key("weights/latest"))
        .callback(move |q| {
            let _ = q.reply(q.key_expr().clone(), answer.clone()).wait();
        })
        .wait()
        .unwrap();
    let bad_chunks: Vec<(String, Vec<u8>)> = vec![
        (key(&format!("rollout/{actor}")), b"\x0a\xff\xff\xff not protobuf".to_vec()),
        (key(&format!("rollout/{actor}")), vec![7u8; 3 << 19]),
        (key(&format!("rollout/{actor}")), chunk(&actor, 1 << 40, |c| c.run_id = "elsewhere".into())),
        (key(&format!("rollout/{actor}")), chunk(&actor, 1 << 40, |c| c.envs[0].steps[0].vector_obs = vec![0.0; 9])),
        (
            key(&format!("rollout/{actor}")),
            chunk(&actor, 1 << 40, |c| c.envs[0].steps[1].frames = vec![EncodedFrame::default()]),
        ),
        (key(&format!("rollout/{actor}")), chunk(&actor, 1 << 40, |c| c.envs[0].steps[2].reward = f32::NAN)),
        (key(&format!("rollout/{actor}")), chunk(&actor, 1 << 40, |c| c.envs[0].steps[3].action = 7)),
        (key(&format!("rollout/{actor}")), chunk("someone-else", 1 << 40, |_| {})),
        (key("rollout/intruder"), chunk("intruder", 0, |_| {})),
        (replay_key.clone(), replay),
        (key(&format!("episode/{actor}")), b"\xff\xff".to_vec()),
        (
            key(&format!("episode/{actor}")),
            EpisodeSummary { run_id: RUN.into(), total_reward: f32::INFINITY, ..EpisodeSummary::default() }
                .encode_to_vec(),
        ),
        (key("weights"), rogue),
        (key("weights"), poisoned),
        (key("weights"), b"\x12\x34 not weights".to_vec()),
        (key("stats/learner"), b"\xff\xff garbage stats".to_vec()),
    ];
    let attack = Instant::now();
    while attack.elapsed() < Duration::from_secs(20) {
        for (k, bytes) in &bad_chunks {
            session.put(k.as_str(), bytes.clone()).wait().unwrap();
        }
        std::thread::sleep(Duration::from_millis(200));
        assert!(train.0.try_wait().unwrap().is_none(), "train exited under attack: {}", train_log());
    }
    // Give the last puts time to land, then read the counters.
    std::thread::sleep(Duration::from_secs(3));
    let s = status(&endpoint);
    eprintln!("after the attack: {s:#?}");
    assert_eq!(s.keys().filter(|(k, _)| k == "actor").count(), 3, "an actor left: {s:?}\n{}", train_log());
    for reason in ["malformed", "too_large", "other_run", "vector", "non_finite", "action", "wrong_actor"] {
        assert!(learner_stat(&s, &format!("rejected_{reason}")) > 0.0, "nothing counted as {reason}: {s:?}");
    }
    assert!(learner_stat(&s, "rejected_not_live") > 0.0, "the intruder's chunks: {s:?}");
    assert!(learner_stat(&s, "dropped_replayed") > 0.0, "the replayed chunk: {s:?}");
    for ((kind, id), v) in &s {
        if kind == "actor" {
            assert!(v.get("weights_rejected").is_some_and(|n| *n > 0.0), "{id} took every weights message: {v:?}");
            assert!(v.get("policy_version").is_some_and(|n| *n < 1e12), "{id} acts with the impostor's policy: {v:?}");
        }
    }
    let version = learner_stat(&s, "policy_version");
    assert!(version > version_at_start + 2.0, "training stalled under attack: v{version_at_start} -> v{version}");
    // Versions keep rising after the attack too.
    std::thread::sleep(Duration::from_secs(5));
    assert!(learner_stat(&status(&endpoint), "policy_version") > version, "no update after the attack");
    drop(_impostor);
    runtime.block_on(async { session.close().await }).unwrap();

    // kill -9 a random actor, again and again: each time train starts it
    // again within 10 s and a new policy version follows within one
    // rollout time + 15 s (the bound).
    let kills = count(3, 10);
    // Actors in turn from a random one: train gives up on an actor that dies
    // 3 times in a row within 20 s of starting (a crash loop), so none is
    // killed again that soon.
    let offset = std::process::id() as usize;
    let mut started: BTreeMap<String, Instant> = BTreeMap::new();
    for k in 0..kills {
        let victim = format!("actor-{}", (offset + k) % 3);
        if let Some(t) = started.get(&victim) {
            std::thread::sleep(Duration::from_secs(21).saturating_sub(t.elapsed()));
        }
        let before = status(&endpoint);
        let version_before = learner_stat(&before, "policy_version");
        let killed = std::process::Command::new("pkill")
            .args(["-9", "-f", &format!("{}.*--id {victim}( |$)", run_dir.display())])
            .status();
        let killed_at = Instant::now();
        assert!(killed.unwrap().success(), "no {victim} process to kill");
        let (mut gone, mut back, mut trained) = (false, None, None);
        while back.is_none() || trained.is_none() {
            let s = status(&endpoint);
            let listed = |s: &BTreeMap<(String, String), BTreeMap<String, f64>>| {
                s.get(&("actor".to_string(), victim.clone())).map(|v| v.get("steps").copied().unwrap_or(0.0))
            };
            // Back: live again (its liveliness token) after it was gone, or
            // with a fresh process's step count.
            gone |= listed(&s).is_none();
            let fresh = listed(&s).is_some_and(|n| listed(&before).is_none_or(|b| n < b));
            if back.is_none() && listed(&s).is_some() && (gone || fresh) {
                back = Some(killed_at.elapsed());
            }
            if trained.is_none() && learner_stat(&s, "policy_version") > version_before {
                trained = Some(killed_at.elapsed());
            }
            assert!(
                killed_at.elapsed() < Duration::from_secs(60),
                "kill {k} of {victim}: back {back:?}, new version {trained:?}: {s:?}\n{}",
                train_log()
            );
            std::thread::sleep(Duration::from_millis(250));
        }
        let (back, trained) = (back.unwrap(), trained.unwrap());
        started.insert(victim.clone(), killed_at + back);
        eprintln!(
            "kill -9 {} of {kills} ({victim}): back after {:.1} s, a new version after {:.1} s",
            k + 1,
            back.as_secs_f64(),
            trained.as_secs_f64()
        );
        assert!(back < Duration::from_secs(10), "{victim} back only after {back:?}");
        assert!(trained < Duration::from_secs(30), "no new version within a rollout + 15 s: {trained:?}");
    }

    // Ctrl-C: the run stops with a checkpoint of finite weights.
    let _ = std::process::Command::new("kill").args(["-INT", &train.0.id().to_string()]).status();
    let code = train.0.wait().unwrap();
    assert!(code.success(), "train: {code:?}\n{}", train_log());
    let (policy, _, state) = segdoom_learner::checkpoint::load(&run_dir, tch::Device::Cpu).unwrap();
    assert!(policy.is_finite(), "the checkpoint holds non-finite weights");
    assert!(state.version as f64 >= version);
}

/// A learner killed with SIGKILL under two live sync actors, restarted with
/// `--resume` over a router: the actors take its new epoch's weights and the
/// run trains on, with nothing else done.
#[test]
fn a_learner_restarted_under_live_actors_takes_over() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = free_endpoint();
    let run = "restart";
    let preset = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/cartpole.toml")).unwrap();
    let config = dir.path().join("run.toml");
    std::fs::write(&config, preset.replace("checkpoint_every = 100", "checkpoint_every = 5")).unwrap();
    let run_dir = dir.path().join("run");
    let bus = ["--mode", "client", "--connect", &endpoint, "--no-multicast-scouting"];
    let role = |args: &[&str], log: &str| {
        let log = std::fs::File::create(dir.path().join(log)).unwrap();
        Reap(
            bin()
                .args(args)
                .args(["--config", config.to_str().unwrap(), "--run", run])
                .args(bus)
                .stdout(std::process::Stdio::null())
                .stderr(log)
                .spawn()
                .unwrap(),
        )
    };
    let logs = || {
        ["learner.log", "learner2.log", "learner3.log", "learner4.log", "learner5.log", "learner6.log", "actor-0.log"]
            .map(|f| format!("--- {f}\n{}", std::fs::read_to_string(dir.path().join(f)).unwrap_or_default()))
            .join("\n")
    };
    let _router = router(&endpoint);
    let rd = run_dir.to_str().unwrap();
    let mut learner = role(&["learner", "--run-dir", rd], "learner.log");
    let _a0 = role(&["actor", "--id", "actor-0"], "actor-0.log");
    let _a1 = role(&["actor", "--id", "actor-1"], "actor-1.log");
    let stats = |key: &str| {
        let out = bin()
            .args(["status", "--run", run, "--mode", "peer", "--connect", &endpoint, "--no-multicast-scouting"])
            .arg("--json")
            .output()
            .unwrap();
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        let roles = v["roles"].as_array().cloned().unwrap_or_default();
        roles
            .iter()
            .map(|r| (r["kind"].as_str().unwrap_or("").to_string(), r["stats"][key].as_f64()))
            .collect::<Vec<_>>()
    };
    let wait = |what: &str, ok: &dyn Fn() -> bool| {
        let t = Instant::now();
        while !ok() {
            assert!(t.elapsed() < Duration::from_secs(90), "{what}\n{}", logs());
            std::thread::sleep(Duration::from_millis(500));
        }
        t.elapsed()
    };
    // Past two checkpoints, then SIGKILL: no shutdown, no last checkpoint;
    // then --resume, and again.
    let restarts = count(1, 5);
    let mut saved_updates = 0;
    for r in 0..restarts {
        let want = saved_updates as f64 + 10.0;
        wait("10 updates", &|| stats("updates").iter().any(|(k, u)| k == "learner" && u.is_some_and(|u| u >= want)));
        let _ = learner.0.kill();
        let _ = learner.0.wait();
        let (_, _, saved) = segdoom_learner::checkpoint::load(&run_dir, tch::Device::Cpu).unwrap();
        assert_eq!(saved.epoch, r as u64 + 1);
        saved_updates = saved.updates;
        learner = role(&["learner", "--run-dir", rd, "--resume"], &format!("learner{}.log", r + 2));
        let epoch = (r + 2) as f64;
        let took = wait("the actors acting with the new epoch's weights", &|| {
            let epochs = stats("epoch");
            epochs.iter().filter(|(k, e)| k == "actor" && *e == Some(epoch)).count() == 2
                && epochs.iter().any(|(k, e)| k == "learner" && *e == Some(epoch))
        });
        eprintln!("restart {} of {restarts}: both actors on epoch {epoch} {:.1} s after it", r + 1, took.as_secs_f64());
        assert!(took < Duration::from_secs(60), "new weights reached the actors only after {took:?}");
        let after = saved.updates as f64 + 5.0;
        wait("five updates after the restart", &|| {
            stats("updates").iter().any(|(k, u)| k == "learner" && u.is_some_and(|u| u >= after))
        });
    }
}

/// How many of a fault to inject: the lean count in CI, the full
/// count under `scripts/faults` (`SEGDOOM_FAULTS_FULL=1`).
fn count(lean: usize, full: usize) -> usize {
    if std::env::var_os("SEGDOOM_FAULTS_FULL").is_some() { full } else { lean }
}

/// A real learner process exits (as a crash would) at failpoint N of its
/// checkpoint save, for a first save and for a save over two earlier ones:
/// every time, the run directory then loads a complete checkpoint, the old
/// one or the new one (told apart by the epoch each start raises), and
/// never the new one's parts with the old one's.
#[test]
fn a_learner_killed_inside_save_leaves_a_complete_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    // The steps of one save (see learner/src/checkpoint.rs): 4 files of 3
    // quarter-writes + an fsync each, the staging directory's fsync, the
    // previous checkpoint's removal, two renames and the run directory's
    // fsync: at most 21. CI tries every seventh; scripts/faults every one.
    let every = count(7, 1);
    let learner = |run_dir: &Path, resume: bool, failpoint: Option<usize>| {
        let log = dir.path().join("learner.log");
        let mut c = bin();
        c.args(["learner", "--preset", "cartpole", "--run", "failpoints", "--run-dir"])
            .arg(run_dir)
            .args(["--listen", &free_endpoint()])
            .stdout(std::process::Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap());
        if resume {
            c.arg("--resume");
        }
        if let Some(n) = failpoint {
            c.env("SEGDOOM_CHECKPOINT_FAILPOINT", n.to_string());
        }
        let mut child = Reap(c.spawn().unwrap());
        let deadline = Instant::now() + Duration::from_secs(60);
        while !std::fs::read_to_string(&log).unwrap_or_default().contains("learner starting") {
            assert!(Instant::now() < deadline, "{}", std::fs::read_to_string(&log).unwrap_or_default());
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = std::process::Command::new("kill").args(["-INT", &child.0.id().to_string()]).status();
        let code = child.0.wait().unwrap().code();
        (code, std::fs::read_to_string(&log).unwrap_or_default())
    };
    let epoch = |run_dir: &Path| segdoom_learner::checkpoint::load(run_dir, tch::Device::Cpu).map(|(_, _, s)| s.epoch);
    let mut tried = 0;
    // A first save (nothing to fall back on: nothing or the new one), a
    // second (over checkpoint/) and a third (over checkpoint/ and
    // checkpoint.prev/).
    for earlier in 0..3u64 {
        let base = dir.path().join(format!("base-{earlier}"));
        for i in 0..earlier {
            assert_eq!(learner(&base, i > 0, None).0, Some(0));
        }
        for n in (1..=21).step_by(every) {
            let run_dir = dir.path().join(format!("save{earlier}-{n}"));
            if earlier > 0 {
                let copied = std::process::Command::new("cp").arg("-a").arg(&base).arg(&run_dir).status().unwrap();
                assert!(copied.success());
            }
            let (code, log) = learner(&run_dir, earlier > 0, Some(n));
            if code == Some(0) {
                assert_eq!(epoch(&run_dir).unwrap(), earlier + 1, "past the last failpoint");
                break;
            }
            assert_eq!(code, Some(86), "failpoint {n}: {log}");
            tried += 1;
            match epoch(&run_dir) {
                Ok(e) => assert!(e == earlier || e == earlier + 1, "failpoint {n} of save {}: epoch {e}", earlier + 1),
                Err(e) => assert_eq!(earlier, 0, "failpoint {n}: no complete checkpoint after {earlier} saves: {e}"),
            }
            if earlier > 0 && every == 1 {
                // And the run resumes from it.
                assert_eq!(learner(&run_dir, true, None).0, Some(0), "resume after failpoint {n}");
            }
        }
    }
    eprintln!("{tried} learner processes killed inside save; every one left a complete checkpoint");
    assert!(tried >= 45 / every, "only {tried} failpoints reached");
}

/// Rollout `k` of a recorded CartPole stream (one env, `n` steps, the end
/// of a rollout), acted on by `(epoch, version)`: the same bytes whenever
/// it is sent, but for those two fields.
fn recorded_rollout(k: u64, n: u32, (epoch, version): (u64, u64)) -> Vec<u8> {
    let mut x = k.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut unit = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 40) as f32 / (1u64 << 24) as f32
    };
    let steps = (0..n)
        .map(|t| Step {
            vector_obs: (0..4).map(|_| unit() * 2.0 - 1.0).collect(),
            action: u32::from(unit() < 0.5),
            reward: 1.0,
            log_prob: -0.69,
            value: unit() - 0.5,
            terminated: t == n / 2,
            episode_start: t == 0 || t == n / 2 + 1,
            policy_version: version,
            ..Step::default()
        })
        .collect();
    RolloutChunk {
        actor_id: "scripted".into(),
        run_id: "exact".into(),
        sequence: k,
        policy_version: version,
        envs: vec![EnvSteps { env_index: 0, steps, last_value: 0.25, ..EnvSteps::default() }],
        rollout_end: true,
        epoch,
    }
    .encode_to_vec()
}

/// A scripted actor: live on the run, it answers every new weights version
/// `v` with recorded rollout `v - 1` until `learner` exits.
fn feed_recorded(endpoint: &str, n: u32, learner: &mut Reap) {
    use segdoom_common::keys::{self, ComponentId, ComponentKind, RunId};
    use segdoom_proto::v1::PolicyWeights;
    let config = BusArgs::loopback(vec![], vec![endpoint.to_string()]).zenoh_config().unwrap();
    let session = zenoh::open(config).wait().unwrap();
    let (run, id) = (RunId::new("exact".to_string()).unwrap(), ComponentId::new("scripted").unwrap());
    let _token = session.liveliness().declare_token(keys::alive(&run, ComponentKind::Actor, &id).unwrap()).wait();
    let weights = session.declare_subscriber(keys::weights(&run).unwrap()).wait().unwrap();
    let key = keys::rollout(&run, &id).unwrap();
    let mut answered = std::collections::BTreeSet::new();
    let started = Instant::now();
    let mut asked = Instant::now() - Duration::from_secs(10);
    while learner.0.try_wait().unwrap().is_none() {
        assert!(started.elapsed() < Duration::from_secs(120), "the learner never finished");
        let mut offered: Vec<Vec<u8>> = Vec::new();
        if let Ok(Some(s)) = weights.recv_timeout(Duration::from_millis(100)) {
            offered.push(s.payload().to_bytes().into_owned());
        }
        // Also ask: the first weights may come before the subscription.
        if asked.elapsed() > Duration::from_secs(1) {
            asked = Instant::now();
            if let Ok(replies) = session.get(keys::weights_latest(&run).unwrap()).wait() {
                while let Ok(Some(r)) = replies.recv_timeout(Duration::from_millis(500)) {
                    if let Ok(s) = r.result() {
                        offered.push(s.payload().to_bytes().into_owned());
                    }
                }
            }
        }
        for bytes in offered {
            let w: PolicyWeights = segdoom_proto::decode(&bytes).unwrap();
            if answered.insert((w.epoch, w.version)) {
                let chunk = recorded_rollout(w.version - 1, n, (w.epoch, w.version));
                let put = session.put(key.clone(), chunk);
                put.congestion_control(zenoh::qos::CongestionControl::Block).wait().unwrap();
            }
        }
    }
    let _ = session.close().wait();
}

/// Issue 16, item 5, through real processes: `segdoom learner` fed the same
/// recorded chunk stream by a scripted actor over a router gives
/// bit-identical weights for N updates, a stop, `--resume` and N more, and
/// for 2N updates in one go (an MLP on the CPU; the checkpoint carries the
/// RNG state and the optimiser).
#[test]
fn a_resumed_learner_process_trains_bit_for_bit_as_an_uninterrupted_one() {
    const N: u64 = 3;
    const N_STEPS: u32 = 64;
    let dir = tempfile::tempdir().unwrap();
    let endpoint = free_endpoint();
    let preset = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/cartpole.toml")).unwrap();
    // Constant schedules: a linear one depends on total_steps, which the
    // stopped run has as N updates.
    let config = [
        ("envs = 8", "envs = 1"),
        ("n_steps = 32", "n_steps = 64"),
        ("batch_size = 256", "batch_size = 32"),
        ("n_epochs = 20", "n_epochs = 3"),
        ("linear_lr = true", "linear_lr = false"),
        ("linear_clip = true", "linear_clip = false"),
    ]
    .iter()
    .fold(preset, |c, (from, to)| {
        assert!(c.contains(from), "the cartpole preset has no {from:?}");
        c.replace(from, to)
    });
    let config_path = dir.path().join("run.toml");
    std::fs::write(&config_path, config).unwrap();
    let _router = router(&endpoint);
    let learn = |run_dir: &Path, updates: u64, resume: bool, log: &str| {
        let log = std::fs::File::create(dir.path().join(log)).unwrap();
        let mut c = bin();
        c.args(["learner", "--config", config_path.to_str().unwrap(), "--run", "exact"])
            .args([
                "--run-dir",
                run_dir.to_str().unwrap(),
                "--total-steps",
                &(updates * u64::from(N_STEPS)).to_string(),
            ])
            .args(["--mode", "client", "--connect", &endpoint, "--no-multicast-scouting"])
            .stdout(std::process::Stdio::null())
            .stderr(log);
        if resume {
            c.arg("--resume");
        }
        let mut learner = Reap(c.spawn().unwrap());
        feed_recorded(&endpoint, N_STEPS, &mut learner);
        let code = learner.0.wait().unwrap();
        assert!(code.success(), "learner: {code:?}");
    };
    let (whole, split) = (dir.path().join("whole"), dir.path().join("split"));
    learn(&whole, 2 * N, false, "whole.log");
    learn(&split, N, false, "first.log");
    learn(&split, 2 * N, true, "second.log");
    let (a, _, sa) = segdoom_learner::checkpoint::load(&whole, tch::Device::Cpu).unwrap();
    let (b, _, sb) = segdoom_learner::checkpoint::load(&split, tch::Device::Cpu).unwrap();
    let log = |f: &str| std::fs::read_to_string(dir.path().join(f)).unwrap_or_default();
    assert_eq!(
        (sa.updates, sa.steps, sa.version),
        (sb.updates, sb.steps, sb.version),
        "{}\n{}\n{}",
        log("whole.log"),
        log("first.log"),
        log("second.log")
    );
    assert_eq!(sa.updates, 2 * N);
    assert_eq!((sa.epoch, sb.epoch), (1, 2), "the resumed run is a second learner start");
    let theirs = a.var_store().variables();
    let mut compared = 0;
    for (k, v) in b.var_store().variables() {
        assert!(v.equal(&theirs[&k]), "{k} differs between the resumed and the uninterrupted learner");
        compared += 1;
    }
    eprintln!("{compared} tensors equal bit for bit after {} updates, {} steps", sa.updates, sa.steps);
    assert!(compared > 0);
}
