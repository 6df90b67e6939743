//! The intake's tests: chunks checked, kept, dropped and counted; recurrent
//! streams; exact resuming.

use super::*;
use prost::Message;
use segdoom_proto::v1::{EnvSteps, RolloutChunk};

use crate::ppo::PpoConfig;

pub(crate) const KEY: &str = "segdoom/r/rollout/a";

pub(crate) fn chunk(actor: &str, sequence: u64, versions: &[u64], rollout_end: bool) -> Vec<u8> {
    let steps =
        versions.iter().map(|&v| Step { policy_version: v, vector_obs: vec![0.0; 4], ..Step::default() }).collect();
    RolloutChunk {
        actor_id: actor.into(),
        run_id: "r".into(),
        sequence,
        policy_version: versions.first().copied().unwrap_or(0),
        envs: vec![EnvSteps { env_index: 0, steps, ..EnvSteps::default() }],
        rollout_end,
        epoch: 1,
    }
    .encode_to_vec()
}

pub(crate) fn learner(config: &'static LearnerConfig, run_dir: &'static Path, state: &State) -> Learner<'static> {
    let spec: &'static NetworkSpec = Box::leak(Box::new(NetworkSpec::mlp(4, 2)));
    let run: &'static RunId = Box::leak(Box::new(RunId::new("r").unwrap()));
    let job = Job { config, config_toml: "", spec, run, run_dir, resume: false };
    Learner::new(&job, Policy::new(spec.clone(), tch::Device::Cpu, config.seed).unwrap(), state)
}

#[test]
fn stale_samples_gaps_and_garbage_are_dropped_and_counted() {
    let nowhere = Path::new("/nonexistent");
    let sync: &'static LearnerConfig = Box::leak(Box::default());
    let mut l = learner(sync, nowhere, &State::default());
    let live: BTreeSet<String> = ["a".to_string(), "b".to_string()].into();
    assert_eq!(
        l.accept(KEY, Bytes::from_static(b"\x0f garbage"), 3, &live),
        0,
        "malformed: nothing to count, nothing kept"
    );
    assert_eq!(l.counts.rejected[&Reason::Malformed], 1);
    // Version 3 acts now: in sync mode only its samples are kept.
    assert_eq!(l.accept(KEY, chunk("a", 0, &[3, 3, 2], false), 3, &live), 1);
    assert_eq!(l.streams[&("a".to_string(), 0)].steps.len(), 2);
    // Sequence 1 never arrives: the partial rollout goes, never spliced.
    assert_eq!(l.accept(KEY, chunk("a", 2, &[3], true), 3, &live), 2);
    assert_eq!((l.counts.dropped_stale, l.counts.dropped_gap), (1, 2));
    // Sequence 1 again (a replay): only it goes, the stream stays.
    assert_eq!(l.accept(KEY, chunk("a", 1, &[3, 3], false), 3, &live), 2);
    assert_eq!(l.counts.dropped_replayed, 2);
    assert_eq!(l.streams[&("a".to_string(), 0)].steps.len(), 1);
    assert_eq!(l.streams[&("a".to_string(), 0)].steps.len(), 1);
    assert!(l.done.contains("a"));
    // Another run's chunk, and a chunk naming another actor than its key,
    // are refused whole.
    let mut other = segdoom_proto::decode::<RolloutChunk>(&chunk("b", 0, &[3, 3], false)).unwrap();
    other.run_id = "x".into();
    assert_eq!(l.accept("segdoom/r/rollout/b", other.encode_to_vec(), 3, &live), 0);
    assert_eq!(l.accept(KEY, chunk("b", 0, &[3], false), 3, &live), 0, "b's chunk on a's key");
    assert_eq!(l.accept("segdoom/r/rollout", chunk("a", 3, &[3], false), 3, &live), 0, "no actor in the key");
    assert_eq!(l.counts.rejected[&Reason::OtherRun], 1);
    assert_eq!(l.counts.rejected[&Reason::WrongActor], 2);
    assert_eq!(l.accept("segdoom/r/rollout/c", chunk("c", 0, &[3], true), 3, &live), 0, "c is not live");
    assert_eq!(l.counts.rejected[&Reason::NotLive], 1);
    // Acted with another learner's weights: dropped, the stream untouched.
    let mut dead = segdoom_proto::decode::<RolloutChunk>(&chunk("a", 3, &[3, 3], true)).unwrap();
    dead.epoch = 0;
    assert_eq!(l.accept(KEY, dead.encode_to_vec(), 3, &live), 2);
    assert_eq!(l.counts.dropped_epoch, 2);
    // A poisoned step is refused with its chunk and counted.
    let mut nan = segdoom_proto::decode::<RolloutChunk>(&chunk("a", 3, &[3], false)).unwrap();
    nan.envs[0].steps[0].reward = f32::NAN;
    assert_eq!(l.accept(KEY, nan.encode_to_vec(), 3, &live), 0);
    assert_eq!(l.counts.rejected[&Reason::NonFinite], 1);
    let (rollout, samples, lag) = l.rollout(3).unwrap();
    assert_eq!((rollout.len(), samples, lag), (1, 1, 0.0));

    let lagged: &'static LearnerConfig =
        Box::leak(Box::new(LearnerConfig { mode: Mode::Async, max_policy_lag: 1, ..LearnerConfig::default() }));
    let mut l = learner(lagged, nowhere, &State::default());
    let live: BTreeSet<String> = ["a".to_string()].into();
    assert_eq!(
        l.accept(KEY, chunk("a", 0, &[5, 4, 3, 6], false), 5, &live),
        2,
        "too old (3) and not yet published (6)"
    );
    assert!(!l.async_ready(&live), "2 of n_steps samples");
    let (_, samples, lag) = l.rollout(5).unwrap();
    assert_eq!((samples, lag), (2, 0.5));
}

/// Recurrent, async: a dropped step takes the rest of its env's chunk
/// with it (their entering states are unknown), the stream resumes at
/// the next chunk with its carried state, and each part trains as a
/// stream of its own, replayed with its steps' own versions.
#[test]
fn recurrent_streams_resume_at_the_next_chunk_after_dropped_steps() {
    let config: &'static LearnerConfig =
        Box::leak(Box::new(LearnerConfig { mode: Mode::Async, max_policy_lag: 1, ..LearnerConfig::default() }));
    let spec: &'static NetworkSpec = Box::leak(Box::new(NetworkSpec::mlp(4, 2).with_lstm(3)));
    let run: &'static RunId = Box::leak(Box::new(RunId::new("r").unwrap()));
    let job = Job { config, config_toml: "", spec, run, run_dir: Path::new("/nonexistent"), resume: false };
    let state = State { version: 6, ..State::default() };
    let mut l = Learner::new(&job, Policy::new(spec.clone(), tch::Device::Cpu, 0).unwrap(), &state);
    assert_eq!(l.behaviour.iter().map(|(v, _)| *v).collect::<Vec<_>>(), [6]);
    let live: BTreeSet<String> = ["a".to_string()].into();
    let rchunk = |sequence: u64, versions: &[u64], h: f32| {
        let mut c = segdoom_proto::decode::<RolloutChunk>(&chunk("a", sequence, versions, false)).unwrap();
        for (i, s) in c.envs[0].steps.iter_mut().enumerate() {
            s.value = 10.0 * sequence as f32 + i as f32;
        }
        (c.envs[0].lstm_hidden, c.envs[0].lstm_cell) = (vec![h; 3], vec![-h; 3]);
        c.encode_to_vec()
    };
    assert_eq!(l.accept(KEY, rchunk(0, &[5, 6], 0.1), 6, &live), 0);
    // Version 7 is not published yet: it and the step after it go.
    assert_eq!(l.accept(KEY, rchunk(1, &[6, 7, 7], 0.2), 6, &live), 2);
    assert_eq!(l.accept(KEY, rchunk(2, &[6, 6], 0.3), 6, &live), 0);
    // Too old (4) at the chunk's start: the whole env's chunk goes.
    assert_eq!(l.accept(KEY, rchunk(3, &[4, 5], 0.4), 6, &live), 2);
    assert_eq!(l.counts.dropped_stale, 4);
    let buf = &l.streams[&("a".to_string(), 0)];
    assert_eq!(buf.steps.len(), 5);
    assert_eq!(buf.chunk_states.iter().map(|k| (k.at, k.h[0])).collect::<Vec<_>>(), [(0, 0.1), (2, 0.2), (3, 0.3)]);
    assert_eq!(buf.breaks, [(3, 11.0), (5, 30.0)], "the next kept step, and the value after the last kept one");
    // Version 5's weights are gone: its steps cannot be replayed.
    assert!(l.rollout(6).is_err());
    assert_eq!(l.accept(KEY, rchunk(4, &[5, 6], 0.5), 6, &live), 0);
    let old = Policy::new(spec.clone(), tch::Device::Cpu, 1).unwrap();
    l.behaviour.push_front((5, old));
    let (rollout, samples, _) = l.rollout(6).unwrap();
    assert_eq!((rollout.len(), samples), (2, 2));
    assert!(rollout.replay_error().is_finite());
    // Two parts of one stream: the second enters with its carried state.
    assert_eq!(l.accept(KEY, rchunk(5, &[6, 6, 7], 0.6), 6, &live), 1);
    assert_eq!(l.accept(KEY, rchunk(6, &[6, 6], 0.7), 6, &live), 0);
    let (mut rollout, _, _) = l.rollout(6).unwrap();
    assert_eq!(rollout.len(), 4);
    rollout.replay_states(&|_| None, tch::Device::Cpu).unwrap();
    let smb = rollout.sequence_minibatch(&[0, 1, 2, 3], tch::Device::Cpu, tch::Kind::Float).unwrap();
    assert_eq!(smb.n_seq, 2, "a sequence starts where steps were dropped");
    let h: Vec<f32> = Vec::try_from(smb.state.h.get(1)).unwrap();
    assert_eq!(h, [0.7; 3]);
    assert_eq!(rollout.returns.len(), 4);
    // The GAE of the first part bootstraps from the first dropped step's value (52).
    let want = 0.99 * 52.0;
    assert!((rollout.returns[1] - want).abs() < 1e-3, "{}", rollout.returns[1]);
    // Versions kept: the current one and max_policy_lag before it.
    l.keep_behaviour(7);
    l.keep_behaviour(8);
    assert_eq!(l.behaviour.iter().map(|(v, _)| *v).collect::<Vec<_>>(), [7, 8]);
}

/// The recorded stream of rollout `k` (acted on by version `k + 1`).
fn recorded(k: u64, n_steps: u32, epoch: u64) -> Vec<u8> {
    let mut rng = SplitMix64(k);
    let mut unit = move || (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
    let steps = (0..n_steps)
        .map(|t| Step {
            vector_obs: (0..4).map(|_| unit() * 2.0 - 1.0).collect(),
            action: u32::from(unit() < 0.5),
            reward: unit(),
            log_prob: -0.69,
            value: unit() - 0.5,
            terminated: t == n_steps / 2,
            episode_start: t == 0 || t == n_steps / 2 + 1,
            policy_version: k + 1,
            ..Step::default()
        })
        .collect();
    RolloutChunk {
        actor_id: "a".into(),
        run_id: "r".into(),
        sequence: k,
        policy_version: k + 1,
        envs: vec![EnvSteps { env_index: 0, steps, last_value: 0.25, ..EnvSteps::default() }],
        rollout_end: true,
        epoch,
    }
    .encode_to_vec()
}

fn progress_of(s: &State) -> Progress {
    Progress { version: s.version, steps: s.steps, updates: s.updates, episodes: s.episodes, ..Progress::default() }
}

/// N updates, a checkpoint, a new learner resuming from it and N more
/// updates give the weights of 2N updates in one go, bit for bit.
#[test]
fn a_resumed_learner_trains_bit_for_bit_as_an_uninterrupted_one() {
    let config: &'static LearnerConfig = Box::leak(Box::new(LearnerConfig {
        ppo: PpoConfig { n_steps: 32, batch_size: 8, n_epochs: 2, ..PpoConfig::default() },
        seed: 5,
        ..LearnerConfig::default()
    }));
    let n = 3;
    let dev = tch::Device::Cpu;
    let train = |l: &mut Learner<'_>, adam: &mut Adam, p: &mut Progress, rollouts: std::ops::Range<u64>| {
        for k in rollouts {
            let live = ["a".to_string()].into();
            assert_eq!(l.accept(KEY, recorded(k, config.ppo.n_steps, l.epoch), p.version, &live), 0);
            l.window.push(&EpisodeSummary { total_reward: k as f32, length: 9, ..EpisodeSummary::default() });
            assert!(l.train(adam, p, dev).unwrap());
        }
    };
    let first = State { version: 1, ..State::default() };
    let tmp = tempfile::tempdir().unwrap();
    let dir: &'static Path = Box::leak(tmp.path().to_path_buf().into_boxed_path());

    let mut whole = learner(config, dir, &first);
    let (mut adam, mut p) = (Adam::new(config.ppo.learning_rate), progress_of(&first));
    train(&mut whole, &mut adam, &mut p, 0..2 * n);

    let mut before = learner(config, dir, &first);
    let (mut adam, mut q) = (Adam::new(config.ppo.learning_rate), progress_of(&first));
    train(&mut before, &mut adam, &mut q, 0..n);
    before.save(&adam, &q).unwrap();
    let (policy, mut adam, state) = checkpoint::load(dir, dev).unwrap();
    let mut after = learner(config, dir, &state);
    assert_eq!((before.epoch, after.epoch), (1, 2), "every start is a new epoch");
    after.policy = policy;
    let mut q = progress_of(&state);
    train(&mut after, &mut adam, &mut q, n..2 * n);

    assert_eq!((q.version, q.updates, q.steps), (p.version, p.updates, p.steps));
    assert_eq!(after.window, whole.window, "the episode window survives");
    assert_eq!(after.rng.0, whole.rng.0);
    let theirs = whole.policy.var_store().variables();
    for (k, v) in after.policy.var_store().variables() {
        assert!(v.equal(&theirs[&k]), "{k} differs after resuming");
    }
}
