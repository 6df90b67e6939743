use super::*;
use prost::Message;

fn weights(run: &str, version: u64, policy: &Policy) -> Vec<u8> {
    policy.to_weights_message(run, version, 1).unwrap()
}

#[test]
fn only_good_newer_weights_for_this_network_apply() {
    let spec = NetworkSpec::mlp(4, 2);
    let mut acting = Acting::new(PolicyKind::Network, &spec, "cpu", 1, true).unwrap();
    let obs = EnvObs { vector: vec![0.1, -0.2, 0.3, 0.0], ..EnvObs::default() };
    let before = acting.values(&[&obs]).unwrap();
    let trained = Policy::new(spec.clone(), Device::Cpu, 99).unwrap();
    let other = Policy::new(NetworkSpec::mlp(4, 3), Device::Cpu, 5).unwrap();

    assert!(matches!(acting.apply("r", b"\xff\xff garbage"), Err(Rejected::Decode(_))));
    assert!(matches!(acting.apply("r", &weights("other", 3, &trained)), Err(Rejected::OtherRun(_))));
    assert!(matches!(acting.apply("r", &weights("r", 0, &trained)), Err(Rejected::Old { .. })));
    assert!(matches!(acting.apply("r", &weights("r", 3, &other)), Err(Rejected::Spec(_))));
    let mut corrupt = PolicyWeights::decode(weights("r", 3, &trained).as_slice()).unwrap();
    corrupt.safetensors = corrupt.safetensors.slice(..100);
    assert!(matches!(acting.apply("r", &corrupt.encode_to_vec()), Err(Rejected::Weights(_))));
    let poisoned = Policy::new(spec.clone(), Device::Cpu, 98).unwrap();
    tch::no_grad(|| {
        let mut w = poisoned.var_store().variables().into_values().next().unwrap();
        let _ = w.fill_(f64::NAN);
    });
    assert!(!poisoned.is_finite());
    assert!(matches!(acting.apply("r", &weights("r", 3, &poisoned)), Err(Rejected::NonFinite(3))));
    assert_eq!(acting.version(), 0);
    assert_eq!(acting.values(&[&obs]).unwrap(), before, "rejected weights never touch the network");

    assert_eq!(acting.apply("r", &weights("r", 3, &trained)), Ok(3));
    assert_eq!(acting.version(), 3);
    let want = tch::no_grad(|| trained.forward_t(&Tensor::from_slice(&obs.vector).view([1, 4]), false).values);
    // The frozen copy acts: the same function, up to float32 rounding.
    let (got, want) = (acting.values(&[&obs]).unwrap(), Vec::<f32>::try_from(want).unwrap());
    assert!(got.len() == 1 && (got[0] - want[0]).abs() <= 1e-5 * want[0].abs().max(1e-3), "{got:?} {want:?}");
    assert!(matches!(acting.apply("r", &weights("r", 3, &trained)), Err(Rejected::Old { .. })), "replays");
    let rogue = weights("r", u64::MAX, &trained);
    let restarted = |version: u64, epoch: u64| trained.to_weights_message("r", version, epoch).unwrap();
    assert!(matches!(acting.apply("r", &rogue), Err(Rejected::Jump { .. })), "no lock-out by u64::MAX");
    assert_eq!(acting.apply("r", &weights("r", 3 + MAX_VERSION_JUMP, &trained)), Ok(3 + MAX_VERSION_JUMP));
    // A learner restarted from an older checkpoint: epoch 2, version 2.
    assert_eq!(acting.apply("r", &restarted(2, 2)), Ok(2));
    assert_eq!(acting.at(), (2, 2));
    assert!(matches!(acting.apply("r", &restarted(50, 1)), Err(Rejected::Old { .. })), "the dead learner's");
    assert!(matches!(acting.apply("r", &restarted(3, 4)), Err(Rejected::EpochJump { got: 4, current: 2 })));
    assert_eq!(acting.apply("r", &restarted(3, 2)), Ok(3));

    // Jumps are taken only once the followed learner has been silent for
    // LINEAGE_SILENCE: its weights, even ones not newer, count as heard.
    let t0 = Instant::now();
    let later = |s: u64| t0 + Duration::from_secs(s);
    assert!(matches!(acting.apply_at("r", &restarted(3, 2), later(20)), Err(Rejected::Old { .. })));
    let rogue = restarted(u64::MAX, 2);
    assert!(matches!(acting.apply_at("r", &rogue, later(75)), Err(Rejected::Jump { .. })), "heard at 20 s");
    assert!(matches!(acting.apply_at("r", &restarted(9, 4), later(79)), Err(Rejected::EpochJump { .. })));
    assert_eq!(acting.apply_at("r", &restarted(9, 4), later(81)), Ok(9), "silent since 20 s: follow epoch 4");
    assert_eq!(acting.at(), (4, 9));
    assert!(matches!(acting.apply_at("r", &restarted(10, 3), later(82)), Err(Rejected::Old { .. })));
    let far = trained.to_weights_message("r", 10 + MAX_VERSION_JUMP, 4).unwrap();
    assert!(matches!(acting.apply_at("r", &far, later(90)), Err(Rejected::Jump { .. })));
    assert_eq!(acting.apply_at("r", &far, later(142)), Ok(10 + MAX_VERSION_JUMP), "silent since 81 s");
}

#[test]
fn recurrent_acting_carries_each_envs_lstm_state() {
    let spec = NetworkSpec::mlp(4, 3).with_lstm(8);
    let mut acting = Acting::new(PolicyKind::Network, &spec, "cpu", 7, false).unwrap();
    assert!(acting.is_recurrent());
    assert_eq!(acting.lstm_state(5), Some(LstmRows { h: vec![0.0; 8], c: vec![0.0; 8] }), "zero at first");
    // The same seeded network stepped by hand, one env at a time.
    let policy = Policy::new(spec.clone(), Device::Cpu, 7).unwrap();
    let mut by_hand: Vec<LstmState> = (0..2).map(|_| LstmState::zeros(1, 8, Device::Cpu)).collect();
    let obs = |env: usize, t: usize| EnvObs {
        vector: (0..4).map(|k| ((env * 7 + t * 3 + k) as f32 * 0.37).sin()).collect(),
        ..EnvObs::default()
    };
    let rows = |s: &LstmState| {
        let (h, c) = s.to_rows().unwrap();
        LstmRows { h, c }
    };
    // (ready envs, episode starts): env 1 starts an episode at step 3,
    // and acts alone at step 4.
    let plan: [(&[usize], &[bool]); 6] = [
        (&[0, 1], &[true, true]),
        (&[0, 1], &[false, false]),
        (&[0, 1], &[false, false]),
        (&[0, 1], &[false, true]),
        (&[1], &[false]),
        (&[0, 1], &[false, false]),
    ];
    for (t, (envs, starts)) in plan.into_iter().enumerate() {
        let o: Vec<EnvObs> = envs.iter().map(|&e| obs(e, t)).collect();
        let refs: Vec<&EnvObs> = o.iter().collect();
        let choices = acting.act(envs, &refs, starts).unwrap();
        for (k, &env) in envs.iter().enumerate() {
            let x = Tensor::from_slice(&o[k].vector).view([1, 4]);
            let flag = Tensor::from_slice(&[if starts[k] { 1.0f32 } else { 0.0 }]);
            let (out, next) = tch::no_grad(|| policy.forward_seq_t(&x, 1, &by_hand[env], &flag, false));
            let log_p = Vec::<f32>::try_from(out.logits.log_softmax(-1, Kind::Float).flatten(0, -1)).unwrap();
            let value = f32::try_from(out.values.flatten(0, -1).get(0)).unwrap();
            let c = choices[k];
            assert!((c.log_prob - log_p[c.action]).abs() < 1e-5, "step {t} env {env}: {c:?} vs {log_p:?}");
            assert!((c.value - value).abs() < 1e-5, "step {t} env {env}");
            by_hand[env] = next;
            let (got, want) = (acting.lstm_state(env).unwrap(), rows(&by_hand[env]));
            for (a, b) in got.h.iter().chain(&got.c).zip(want.h.iter().chain(&want.c)) {
                assert!((a - b).abs() < 1e-5, "step {t} env {env}: state {got:?} vs {want:?}");
            }
        }
        if t == 3 {
            // Env 1's first step of an episode equals a fresh start;
            // env 0 kept its memory.
            let fresh = tch::no_grad(|| policy.forward_t(&Tensor::from_slice(&o[1].vector).view([1, 4]), false));
            assert!((choices[1].value - f32::try_from(fresh.values.get(0)).unwrap()).abs() < 1e-5);
            let fresh0 = tch::no_grad(|| policy.forward_t(&Tensor::from_slice(&o[0].vector).view([1, 4]), false));
            assert!((choices[0].value - f32::try_from(fresh0.values.get(0)).unwrap()).abs() > 1e-6);
        }
    }
    // Values from an env's state leave it as it was.
    let before = acting.lstm_state(0).unwrap();
    let next = obs(0, 9);
    let x = Tensor::from_slice(&next.vector).view([1, 4]);
    for start in [false, true] {
        let flag = Tensor::from_slice(&[if start { 1.0f32 } else { 0.0 }]);
        let want = tch::no_grad(|| policy.forward_seq_t(&x, 1, &by_hand[0], &flag, false).0.values);
        let got = acting.values_at(&[0], &[&next], &[start]).unwrap();
        assert!((got[0] - f32::try_from(want.get(0)).unwrap()).abs() < 1e-5, "start {start}");
    }
    assert_eq!(acting.lstm_state(0).unwrap(), before);
    // New weights keep the states (sb3-contrib keeps _last_lstm_states).
    let trained = Policy::new(spec.clone(), Device::Cpu, 99).unwrap();
    assert_eq!(acting.apply("r", &weights("r", 1, &trained)), Ok(1));
    assert_eq!(acting.lstm_state(0).unwrap(), before);
    // A feed-forward policy has no state.
    let ff = Acting::new(PolicyKind::Network, &NetworkSpec::mlp(4, 3), "cpu", 7, false).unwrap();
    assert!(!ff.is_recurrent() && ff.lstm_state(0).is_none());
    assert!(acting.act(&[0], &[&next], &[]).is_err(), "one start flag per observation");
}

#[test]
fn batched_choices_and_the_random_policy() {
    let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 40);
    let mut acting = Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap();
    let obs: Vec<EnvObs> = (0..3).map(|i| EnvObs { input: vec![i as u8; 36 * 40], ..EnvObs::default() }).collect();
    let refs: Vec<&EnvObs> = obs.iter().collect();
    let choices = acting.act(&[0, 1, 2], &refs, &[false; 3]).unwrap();
    assert_eq!(choices.len(), 3);
    assert!(choices.iter().all(|c| c.action < 18 && c.log_prob < 0.0 && c.log_prob > -10.0));
    let bad = EnvObs { input: vec![0; 10], ..EnvObs::default() };
    assert!(acting.act(&[0], &[&bad], &[false]).is_err(), "a wrong-sized observation is an error");
    // An env samples the same actions whoever shares its batch.
    let mut a = Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap();
    let mut b = Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap();
    let alone: Vec<usize> = (0..20).map(|_| a.act(&[1], &refs[1..2], &[false]).unwrap()[0].action).collect();
    let shared: Vec<usize> = (0..20).map(|_| b.act(&[0, 1], &refs[..2], &[false; 2]).unwrap()[1].action).collect();
    assert_eq!(alone, shared);
    // Sampling follows the probabilities: 0.1 / 0.9.
    let mut rng = SplitMix64(5);
    let ones = (0..10_000).filter(|_| sample(&[0.1f32.ln(), 0.9f32.ln()], &mut rng) == 1).count();
    assert!((8800..9200).contains(&ones), "{ones}");
    let mut random = Acting::new(PolicyKind::Random, &spec, "cpu", 3, false).unwrap();
    let mut seen = [false; 18];
    for _ in 0..200 {
        let c = random.act(&[0, 1, 2], &refs, &[true; 3]).unwrap();
        for c in c {
            seen[c.action] = true;
            assert!((c.log_prob - (1.0f32 / 18.0).ln()).abs() < 1e-6);
        }
    }
    assert!(seen.iter().all(|&s| s), "every action comes up");
    assert!(Acting::new(PolicyKind::Network, &spec, "tpu", 0, false).is_err());
}

#[test]
fn int8_acting_stays_int8_across_new_weights() {
    let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 40);
    let (mut f32_acting, mut int8) = (
        Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap(),
        Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap(),
    );
    int8.set_precision(ActPrecision::Int8).unwrap();
    let obs: Vec<EnvObs> = (0..4)
        .map(|i| EnvObs { input: (0..36 * 40).map(|j| ((j / 7 + i * 40) % 256) as u8).collect(), ..EnvObs::default() })
        .collect();
    let refs: Vec<&EnvObs> = obs.iter().collect();
    // The values differ by the rounding of the feature layer only: by
    // less than 5 % of their size.
    let differ = |a: &Acting, b: &Acting| {
        let (x, y) = (a.values(&refs).unwrap(), b.values(&refs).unwrap());
        let size = x.iter().fold(0f32, |m, v| m.max(v.abs()));
        x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max) / size
    };
    let d0 = differ(&f32_acting, &int8);
    assert!(d0 > 0.0 && d0 < 0.05, "int8 acts: {d0}");
    // New weights keep the precision acting.
    let trained = Policy::new(spec.clone(), Device::Cpu, 9).unwrap();
    let message = weights("r", 1, &trained);
    assert_eq!(f32_acting.apply("r", &message), Ok(1));
    assert_eq!(int8.apply("r", &message), Ok(1));
    let d1 = differ(&f32_acting, &int8);
    assert!(d1 > 0.0 && d1 < 0.05 && d1 != d0, "still int8, on the new weights: {d1} (was {d0})");
    int8.set_precision(ActPrecision::Float32).unwrap();
    assert_eq!(differ(&f32_acting, &int8), 0.0, "float32 again: the same network");
    // A random policy has no network to set.
    let mut random = Acting::new(PolicyKind::Random, &spec, "cpu", 3, false).unwrap();
    assert!(random.set_precision(ActPrecision::Int8).is_ok());
}

/// The batch is what `preprocess` makes of the observations' bytes,
/// float for float.
#[test]
fn batches_scale_the_bytes_as_preprocess() {
    for repr in [Representation::Ss, Representation::RgbSs, Representation::SsStack] {
        let spec = NetworkSpec::thesis(repr, 4).with_frame(36, 40);
        let acting = Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap();
        let Acting::Network { policy, scales, .. } = &acting else { unreachable!() };
        let c = spec.channels() as usize;
        let obs: Vec<EnvObs> = (0..3)
            .map(|i| EnvObs {
                input: (0..c * 36 * 40).map(|j| ((j * 7 + i) % 256) as u8).collect(),
                ..EnvObs::default()
            })
            .collect();
        let refs: Vec<&EnvObs> = obs.iter().collect();
        let got = Acting::batch(policy, scales, &refs).unwrap();
        let bytes: Vec<u8> = obs.iter().flat_map(|o| o.input.iter().copied()).collect();
        let want = preprocess(&spec, &Tensor::from_slice(&bytes).view([3, c as i64, 36, 40]));
        assert!(got.equal(&want), "{repr:?}");
    }
}

/// Where an acting step's time goes at the thesis frame, 2 envs:
/// `cargo test --release -p segdoom-actor --lib profile_act -- --ignored
/// --nocapture`. "cold": after writing 64 MiB, as the engine's frames
/// push the weights out of the caches between two steps.
#[test]
#[ignore = "a timing profile, not a check"]
fn profile_act() {
    let mut evict = Tensor::zeros([16 << 20], (Kind::Float, Device::Cpu));
    for repr in [Representation::Ss, Representation::RgbSs] {
        let spec = NetworkSpec::thesis(repr, 1);
        let mut acting = Acting::new(PolicyKind::Network, &spec, "cpu", 3, false).unwrap();
        let pixels = (spec.channels() * spec.height * spec.width) as usize;
        let obs: Vec<EnvObs> =
            (0..2).map(|i| EnvObs { input: vec![i as u8 + 1; pixels], ..EnvObs::default() }).collect();
        let refs: Vec<&EnvObs> = obs.iter().collect();
        let Acting::Network { policy, scales, .. } = &acting else { unreachable!() };
        let (x, frozen) = (Acting::batch(policy, scales, &refs).unwrap(), policy.inference().unwrap());
        let mut time = |cold: bool, f: &mut dyn FnMut()| {
            let mut t = Vec::new();
            for _ in 0..60 {
                if cold {
                    let _ = evict.fill_(1.0);
                }
                let start = Instant::now();
                f();
                t.push(start.elapsed().as_secs_f64() * 1e3);
            }
            t.sort_by(f64::total_cmp);
            t[30]
        };
        let (batch_warm, fwd_warm, fwd_cold) = {
            let Acting::Network { policy, scales, .. } = &acting else { unreachable!() };
            (
                time(false, &mut || drop(Acting::batch(policy, scales, &refs).unwrap())),
                time(false, &mut || drop(frozen.forward(&x))),
                time(true, &mut || drop(frozen.forward(&x))),
            )
        };
        let act_warm = time(false, &mut || drop(acting.act(&[0, 1], &refs, &[false; 2]).unwrap()));
        let act_cold = time(true, &mut || drop(acting.act(&[0, 1], &refs, &[false; 2]).unwrap()));
        println!(
            "{repr:?} threads {}: batch {batch_warm:.3} ms; forward warm {fwd_warm:.3} cold {fwd_cold:.3} ms; \
             act warm {act_warm:.3} cold {act_cold:.3} ms",
            tch::get_num_threads()
        );
    }
}
