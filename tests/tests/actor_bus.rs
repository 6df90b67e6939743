//! The actor on a real loopback zenoh bus with real engines: a subscriber
//! decodes its chunks and episode summaries and checks shapes, class ids,
//! actions, sequence numbers, policy versions, and that the rewards follow
//! the game variables; weights arrive by query and by publication, and bad
//! ones are ignored.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prost::Message;
use segdoom_actor::config::ActorConfig;
use segdoom_actor::env::{DoomEnvConfig, EnvConfig};
use segdoom_actor::game::GameConfig;
use segdoom_actor::gym::GymConfig;
use segdoom_actor::service::{self, ActorReport};
use segdoom_codec::decode_frame;
use segdoom_common::bus::BusArgs;
use segdoom_common::keys::{self, ComponentKind, RunId};
use segdoom_common::shutdown::Shutdown;
use segdoom_policy::{NetworkSpec, Policy, Representation};
use segdoom_proto::v1::{EpisodeSummary, GameVariables, RolloutChunk};
use zenoh::Wait;

fn maps() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/maps/segdoom")
}

/// Two peers on loopback: (the actor's, the test's).
fn sessions() -> (zenoh::Session, zenoh::Session) {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let test = zenoh::open(BusArgs::loopback(vec![ep.clone()], vec![]).zenoh_config().unwrap()).wait().unwrap();
    let actor = zenoh::open(BusArgs::loopback(vec![], vec![ep]).zenoh_config().unwrap()).wait().unwrap();
    // Connected once each sees the other (not after a guessed pause).
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while test.info().peers_zid().wait().next().is_none() || actor.info().peers_zid().wait().next().is_none() {
        assert!(std::time::Instant::now() < deadline, "the two loopback peers never connected");
        std::thread::sleep(Duration::from_millis(10));
    }
    (actor, test)
}

/// Collects decoded messages of one key expression.
fn collect<M: Message + Default + Send + 'static>(
    session: &zenoh::Session,
    key: zenoh::key_expr::KeyExpr<'static>,
) -> (Arc<Mutex<Vec<M>>>, zenoh::pubsub::Subscriber<()>) {
    let got = Arc::new(Mutex::new(Vec::new()));
    let g = got.clone();
    let sub = session
        .declare_subscriber(key)
        .callback(move |s| g.lock().unwrap().push(M::decode(&*s.payload().to_bytes()).expect("decodes")))
        .wait()
        .unwrap();
    (got, sub)
}

fn weights(run: &str, version: u64, policy: &Policy) -> Vec<u8> {
    policy.to_weights_message(run, version, 1).unwrap()
}

/// The fixed-mode thesis reward of a step, from the game variables before
/// and after it (as they travelled, in f32).
fn reward(before: &GameVariables, after: &GameVariables) -> f64 {
    let signed = |d: f64, up: f64, down: f64| if d >= 0.0 { up * d } else { down * -d };
    let f = |x: f32| f64::from(x);
    let ammo: f64 = [2, 3, 5, 6].iter().map(|&i| signed(f(after.ammo[i]) - f(before.ammo[i]), 0.02, -0.01)).sum();
    let d = (f(after.position_x) - f(before.position_x)).hypot(f(after.position_y) - f(before.position_y));
    (f(after.frags) - f(before.frags)) - (f(after.deaths) - f(before.deaths))
        + signed(f(after.health.max(0.0)) - f(before.health.max(0.0)), 0.02, -0.01)
        + ammo
        + 0.01 * (f(after.damage_count) - f(before.damage_count))
        + if d > 3.0 { 0.00005 } else { -0.0025 }
}

fn run_actor(config: ActorConfig, session: zenoh::Session, steps: u64) -> std::thread::JoinHandle<ActorReport> {
    std::thread::spawn(move || {
        let (_trigger, shutdown) = Shutdown::new();
        service::run(&config, &session, Some(steps), &shutdown).expect("actor runs")
    })
}

#[test]
fn map1_rollouts_summaries_and_weights_over_zenoh() {
    let run = RunId::new("t-map1").unwrap();
    let (actor_session, test) = sessions();
    let (chunks, _c) = collect::<RolloutChunk>(&test, keys::rollout_all(&run).unwrap());
    let (summaries, _s) = collect::<EpisodeSummary>(&test, keys::episode_all(&run).unwrap());

    // A learner that already has version 5: the actor must start with it.
    let spec = NetworkSpec::thesis(Representation::Ss, 1);
    let v5 = weights("t-map1", 5, &Policy::new(spec.clone(), tch::Device::Cpu, 5).unwrap());
    let _latest = test
        .declare_queryable(keys::weights_latest(&run).unwrap())
        .callback(move |q| {
            let _ = q.reply(q.key_expr().clone(), v5.clone()).wait();
        })
        .wait()
        .unwrap();

    // 100 steps per episode (400 tics at frame skip 4), 2 envs, chunks of 50.
    let game = GameConfig { episode_timeout: 400, ..GameConfig::thesis_map(&maps(), "bots_deathmatch_map1.wad") };
    let config = ActorConfig {
        run: run.to_string(),
        id: Some("a0".into()),
        envs: 2,
        chunk_steps: 50,
        seed: 3,
        stats_interval_s: 1.0,
        env: EnvConfig::Doom(DoomEnvConfig { game, ..DoomEnvConfig::default() }),
        ..ActorConfig::default()
    };
    let actor = run_actor(config, actor_session, 430);

    // Once chunk n is out, the test does its n-th thing: check the
    // liveliness token, publish garbage, weights of another network, and a
    // good version 7 (one per chunk, so keep-newest cannot merge them).
    let wait_for = |n: usize| {
        let deadline = std::time::Instant::now() + Duration::from_secs(120);
        while chunks.lock().unwrap().len() < n {
            assert!(std::time::Instant::now() < deadline, "chunk {n} not within 120 s");
            std::thread::sleep(Duration::from_millis(10));
        }
    };
    wait_for(1);
    let tokens: Vec<String> = test
        .liveliness()
        .get(keys::alive_all(&run, ComponentKind::Actor).unwrap())
        .wait()
        .unwrap()
        .iter()
        .filter_map(|r| r.result().ok().map(|s| s.key_expr().to_string()))
        .collect();
    assert_eq!(tokens, ["segdoom/t-map1/alive/actor/a0"]);
    // Blocking, not dropping, when the machine is too busy to send at once.
    let publisher = test
        .declare_publisher(keys::weights(&run).unwrap())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .unwrap();
    wait_for(2);
    // The actor keeps only the newest weights it has not yet read, so each
    // message must be read before the next is sent: two chunks after a put
    // (the next one may already be on its way) the actor has stepped with it.
    publisher.put(b"not protobuf".to_vec()).wait().unwrap();
    wait_for(4);
    let other = Policy::new(NetworkSpec::thesis(Representation::Rgb, 1), tch::Device::Cpu, 1).unwrap();
    publisher.put(weights("t-map1", 6, &other)).wait().unwrap();
    wait_for(6);
    let v7 = Policy::new(spec, tch::Device::Cpu, 7).unwrap();
    publisher.put(weights("t-map1", 7, &v7)).wait().unwrap();

    let report = actor.join().expect("actor thread");
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(report.steps_per_env, 430);
    assert_eq!(report.weights_rejected, 2, "garbage and the wrong network are ignored");
    assert_eq!(report.policy_version, 7);

    let chunks = chunks.lock().unwrap();
    // 8 full chunks and the 30-step remainder.
    assert_eq!(chunks.iter().map(|c| c.sequence).collect::<Vec<_>>(), (0..9).collect::<Vec<u64>>());
    assert_eq!(chunks.len() as u64, report.chunks);
    assert!(chunks.iter().all(|c| c.actor_id == "a0" && c.run_id == "t-map1" && c.envs.len() == 2));
    let (mut checked_rewards, mut classes) = (0, std::collections::BTreeSet::new());
    let mut mask = vec![0u8; 144 * 256];
    for env in 0..2 {
        let steps: Vec<_> = chunks.iter().flat_map(|c| c.envs[env].steps.iter()).collect();
        assert_eq!(steps.len(), 430);
        for c in chunks.iter() {
            let last = &c.envs[env].last_frames;
            assert_eq!(last.len(), 1, "the observation after the chunk travels with it");
        }
        let mut prev: Option<&segdoom_proto::v1::Step> = None;
        let mut versions = Vec::new();
        for (t, s) in steps.iter().enumerate() {
            assert!(s.action < 18);
            assert!(s.log_prob < 0.0 && s.value.is_finite());
            // Episodes follow each other: the step after a timeout starts the
            // next (timeouts truncate in fixed mode, they are not terminal).
            assert_eq!(s.episode_start, prev.is_none_or(|p| p.truncated), "step {t}");
            assert!(!s.terminated);
            assert_eq!(s.frames.len(), 1);
            let f = &s.frames[0];
            assert_eq!((f.height, f.width, f.channels, f.num_classes), (144, 256, 1, 13));
            decode_frame(f, &mut mask).expect("a valid mask");
            assert!(mask.iter().all(|&c| c < 13));
            assert!(mask[120 * 256..].iter().all(|&c| c == 0), "status bar rows are class 0");
            classes.extend(mask.iter().copied());
            versions.push(s.policy_version);
            let vars = s.game_variables.as_ref().expect("game variables");
            assert_eq!(vars.ammo.len(), 10);
            if let Some(p) = prev {
                let pv = p.game_variables.as_ref().unwrap();
                if !s.episode_start && !pv.dead {
                    let want = reward(pv, vars);
                    assert!((f64::from(s.reward) - want).abs() < 1e-3, "step {t}: {} vs {want}", s.reward);
                    checked_rewards += 1;
                }
            }
            prev = Some(s);
        }
        assert_eq!(versions[0], 5, "caught up through weights/latest before the first step");
        assert!(versions.windows(2).all(|w| w[0] <= w[1]), "versions never go back");
        assert_eq!(*versions.last().unwrap(), 7);
        assert!(versions.iter().all(|v| [5, 7].contains(v)), "rejected versions never act");
    }
    assert!(checked_rewards > 800, "{checked_rewards}");
    assert!(classes.contains(&1) && classes.contains(&12), "walls and the agent's own weapon: {classes:?}");
    let summaries = summaries.lock().unwrap();
    let mut finished = 0;
    for env in 0..2u32 {
        // Episodes as the flags delimit them; deaths cost tics (respawning),
        // so a 400-tic episode has at most 100 steps, usually fewer.
        let steps: Vec<_> = chunks.iter().flat_map(|c| c.envs[env as usize].steps.iter()).collect();
        let mut episodes: Vec<Vec<&segdoom_proto::v1::Step>> = Vec::new();
        for s in steps {
            if s.episode_start {
                episodes.push(Vec::new());
            }
            episodes.last_mut().unwrap().push(s);
        }
        let complete: Vec<_> = episodes.iter().filter(|e| e.last().unwrap().truncated).collect();
        assert!(complete.len() >= 4, "430 steps hold at least four episodes: {}", complete.len());
        finished += complete.len();
        for (k, ep) in complete.iter().enumerate() {
            let s = summaries.iter().find(|s| s.env_index == env && s.episode == k as u64).expect("a summary");
            assert!(ep.len() <= 100 && ep.len() > 50, "{}", ep.len());
            assert_eq!(s.length as usize, ep.len());
            assert!(s.steps_per_second > 0.0);
            let share: f32 = s.weapons.iter().map(|w| w.share).sum();
            assert!((share - 1.0).abs() < 1e-4, "{:?}", s.weapons);
            assert!(s.weapons.iter().any(|w| w.weapon == 2), "the pistol is held: {:?}", s.weapons);
            // The summary's return is the sum of its steps' rewards.
            let total: f32 = ep.iter().map(|x| x.reward).sum();
            assert!((total - s.total_reward).abs() < 1e-2, "{total} vs {}", s.total_reward);
            let (first, last) =
                (ep[0].game_variables.as_ref().unwrap(), ep.last().unwrap().game_variables.as_ref().unwrap());
            // Counted from the reset, so at most the first step's own change apart.
            assert!((s.deaths - (last.deaths - first.deaths)).abs() <= 1.0, "{s:?}");
            assert!((s.frags - (last.frags - first.frags)).abs() <= 1.0, "{s:?}");
        }
    }
    assert_eq!(summaries.len(), finished, "one summary per finished episode");
}
#[test]
fn cartpole_through_the_actor_bootstraps_truncations() {
    let run = RunId::new("t-cartpole").unwrap();
    let (actor_session, test) = sessions();
    let (chunks, _c) = collect::<RolloutChunk>(&test, keys::rollout_all(&run).unwrap());
    let config = ActorConfig {
        run: run.to_string(),
        id: Some("cp".into()),
        envs: 2,
        chunk_steps: 64,
        weights_query_ms: 100,
        env: EnvConfig::Gym(GymConfig { max_episode_steps: Some(10), ..GymConfig::new("CartPole-v1") }),
        ..ActorConfig::default()
    };
    let report = run_actor(config, actor_session, 128).join().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(report.chunks, 2);
    assert!(report.episodes >= 2 * 12, "10-step episodes: {}", report.episodes);
    let chunks = chunks.lock().unwrap();
    assert_eq!(chunks.len(), 2);
    let steps: Vec<_> = chunks.iter().flat_map(|c| c.envs[0].steps.iter()).collect();
    assert!(steps.iter().all(|s| s.vector_obs.len() == 4 && s.frames.is_empty() && s.action < 2));
    assert!(steps.iter().all(|s| s.reward == 1.0 && s.game_variables.is_none()));
    let truncated: Vec<_> = steps.iter().filter(|s| s.truncated).collect();
    assert!(!truncated.is_empty());
    // The bootstrap value is the network's value of the real final
    // observation: set, and not just the value of the observation acted on.
    assert!(truncated.iter().all(|s| s.bootstrap_value != 0.0 && s.bootstrap_value != s.value));
    assert!(chunks.iter().all(|c| c.envs.iter().all(|e| e.last_vector_obs.len() == 4)));
    assert!(
        chunks.iter().all(|c| c.envs.iter().all(|e| e.lstm_hidden.is_empty() && e.lstm_cell.is_empty())),
        "a feed-forward run's chunks carry no LSTM state"
    );
}

/// A recurrent actor on CartPole's positions (`obs_indices = [0, 2]`): each
/// chunk carries, per env, the LSTM state before its first step there (un-
/// reset), and replaying the acting weights from it through the steps'
/// episode starts gives every step's log-prob and value, the next chunk's
/// state, and the chunk's last value: what the learner rebuilds.
#[test]
fn recurrent_cartpole_chunks_carry_each_envs_start_state() {
    use segdoom_policy::LstmState;
    use tch::{Device, Kind, Tensor};
    const H: usize = 8;
    let run = RunId::new("t-cartpole-lstm").unwrap();
    let (actor_session, test) = sessions();
    let (chunks, _c) = collect::<RolloutChunk>(&test, keys::rollout_all(&run).unwrap());
    let gym = GymConfig { max_episode_steps: Some(12), obs_indices: Some(vec![0, 2]), ..GymConfig::new("CartPole-v1") };
    let config = ActorConfig {
        run: run.to_string(),
        id: Some("cp".into()),
        envs: 2,
        chunk_steps: 16,
        weights_query_ms: 100,
        seed: 5,
        lstm_hidden: H as u32,
        env: EnvConfig::Gym(gym),
        ..ActorConfig::default()
    };
    let spec = config.spec().unwrap();
    assert_eq!(spec, NetworkSpec::mlp(2, 2).with_lstm(H as u32), "obs_indices sets obs_dim");
    let report = run_actor(config, actor_session, 80).join().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let chunks = chunks.lock().unwrap();
    assert_eq!(chunks.len() as u64, report.chunks);
    assert!(chunks.len() >= 5, "{} chunks", chunks.len());
    let limits = segdoom_codec::check::Limits {
        run: run.to_string(),
        spec: spec.to_wire(),
        max_classes: 256,
        max_envs: 64,
        max_steps: 1 << 16,
        max_bytes: 1 << 24,
    };
    for c in chunks.iter() {
        segdoom_codec::check::check_chunk(&c.encode_to_vec(), "cp", &limits, &mut Vec::new()).expect("a valid chunk");
    }
    let ff = segdoom_codec::check::Limits { spec: NetworkSpec::mlp(2, 2).to_wire(), ..limits.clone() };
    assert!(segdoom_codec::check::check_chunk(&chunks[0].encode_to_vec(), "cp", &ff, &mut Vec::new()).is_err());
    assert!(
        chunks[0].envs.iter().all(|e| e.lstm_hidden.iter().chain(&e.lstm_cell).all(|&v| v == 0.0)),
        "zero at first"
    );
    assert!(
        chunks[1..].iter().any(|c| c.envs.iter().any(|e| e.lstm_hidden.iter().any(|&v| v != 0.0))),
        "later chunks start from the state the env reached"
    );
    // The actor acted with its seeded network throughout (no learner).
    let policy = Policy::new(spec, Device::Cpu, 5).unwrap();
    let step = |x: &[f32], state: &LstmState, start: bool| {
        let x = Tensor::from_slice(x).view([1, 2]);
        let flag = Tensor::from_slice(&[if start { 1.0f32 } else { 0.0 }]);
        tch::no_grad(|| policy.forward_seq_t(&x, 1, state, &flag, false))
    };
    let close = |a: f32, b: f32| (a - b).abs() < 1e-4;
    let (mut starts, mut replayed) = (0, 0);
    for (k, c) in chunks.iter().enumerate() {
        for e in &c.envs {
            let mut state = LstmState::from_rows(&e.lstm_hidden, &e.lstm_cell, H, Device::Cpu).unwrap();
            for s in &e.steps {
                assert_eq!(s.vector_obs.len(), 2, "two positions kept");
                starts += usize::from(s.episode_start);
                let (out, next) = step(&s.vector_obs, &state, s.episode_start);
                let log_p = Vec::<f32>::try_from(out.logits.log_softmax(-1, Kind::Float).flatten(0, -1)).unwrap();
                let value = f32::try_from(out.values.flatten(0, -1).get(0)).unwrap();
                assert!(close(log_p[s.action as usize], s.log_prob), "chunk {k} env {}: log-prob", e.env_index);
                assert!(close(value, s.value), "chunk {k} env {}: value", e.env_index);
                state = next;
                replayed += 1;
            }
            let Some(n) = chunks.get(k + 1).map(|n| &n.envs[e.env_index as usize]) else { continue };
            let (h, c) = state.to_rows().unwrap();
            assert!(
                h.iter().zip(&n.lstm_hidden).chain(c.iter().zip(&n.lstm_cell)).all(|(&a, &b)| close(a, b)),
                "chunk {k} env {}: the next chunk starts where this one ended",
                e.env_index
            );
            if let Some(first) = n.steps.first() {
                let v = f32::try_from(step(&e.last_vector_obs, &state, first.episode_start).0.values.get(0)).unwrap();
                assert!(close(v, e.last_value), "chunk {k} env {}: last value", e.env_index);
                assert!(close(first.value, e.last_value));
            }
        }
    }
    assert_eq!(replayed, report.steps as usize);
    assert!(starts >= 2 * 6, "12-step episodes start inside chunks: {starts}");
    // The bytes the state adds on the wire (H = 8 here; the presets' 64:
    // segdoom-actor's `lstm_state_wire_bytes`).
    let with: usize = chunks.iter().map(|c| c.encoded_len()).sum();
    let without: usize = chunks
        .iter()
        .map(|c| {
            let mut c = c.clone();
            for e in &mut c.envs {
                e.lstm_hidden.clear();
                e.lstm_cell.clear();
            }
            c.encoded_len()
        })
        .sum();
    println!(
        "cartpole, lstm {H}, chunk_steps 16: {:.1} B/step with the state, {:.1} without",
        with as f64 / replayed as f64,
        without as f64 / replayed as f64
    );
}
