//! One recurrent PPO update against sb3-contrib's `RecurrentPPO.train()` on
//! the same rollout and the same initial weights (`python/checks/rppo_sb3.py`,
//! issue 19): the advantages, and every tensor after the update (weights and
//! batch-norm running statistics), agree within float tolerance, as
//! `sb3_update.rs` checks the feed-forward update. The behaviour data comes
//! from stepping the policy itself one step at a time through the rollout;
//! the learner rebuilds the per-step LSTM states by replaying it from the
//! chunk-start states. Several minibatches per epoch, the last one partial,
//! sequences cut by the minibatch borders and by episode starts, and the
//! random split of every epoch pinned on both sides.
//!
//! Measured (2-core dev machine): the vector case agrees to ~6e-8 after 8
//! steps. The image case agrees to ~5e-8 after 1 step (one epoch, one
//! padded minibatch of the whole rollout) and ~6e-7 after 4 (one epoch of
//! batch 10), and grows to ~3e-5 in the conv weights after 8: float rounding,
//! amplified step after step by batch norm over small padded minibatches and
//! Adam (eps 1e-5) on near-zero gradients, within the tolerance of
//! `sb3_update.rs`. `RPPO_DIAG=1` prints every tensor's difference,
//! `RPPO_EPOCHS` and `RPPO_BATCH` vary the case.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

mod common;

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use segdoom_learner::buffer::{Carry, KnownState, Rollout};
use segdoom_learner::ppo::PpoConfig;
use segdoom_learner::update::{Decoding, update_recurrent};
use segdoom_policy::net::LstmState;
use segdoom_policy::{NetworkSpec, Policy, Representation, SplitMix64};
use segdoom_proto::v1::Step;
use segdoom_torchkit::adam::Adam;
use tch::{Device, Kind, Tensor};

use common::{feeds_batch_norm, same_training_outputs, streams};

fn rows(t: &Tensor) -> Vec<f32> {
    Vec::try_from(t.flatten(0, -1)).unwrap()
}

fn check(spec: NetworkSpec, config: PpoConfig, splits: &[usize], dir: &Path, name: &str) {
    let (n_envs, n_steps) = (2usize, 16usize);
    let hidden = spec.lstm_hidden as i64;
    let n = n_envs * n_steps;
    let mut rng = SplitMix64(42);
    let policy = Policy::new(spec.clone(), Device::Cpu, 7).unwrap();
    tch::manual_seed(3);
    // Random biases and batch-norm affine terms: fresh ones are 0 and 1.
    tch::no_grad(|| {
        // By name: the same draws for the same variables in every run.
        let mut vars: Vec<(String, Tensor)> = policy.var_store().variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (k, mut v) in vars {
            if k.ends_with("bias") || (k.ends_with("weight") && v.dim() == 1) {
                let _ = v.g_add_(&(Tensor::randn(v.size(), (Kind::Float, Device::Cpu)) * 0.1));
            }
        }
    });
    let weights = dir.join(format!("{name}-w.safetensors"));
    policy.save(&weights).unwrap();
    let mut steps = streams(&spec, n_envs, n_steps, 1, &mut rng);
    let mut probe = Rollout::new(spec.clone());
    for s in &steps {
        probe.add_stream(s, 0.0, &mut Carry::default(), config.gamma, config.gae_lambda).unwrap();
    }
    let all: Vec<usize> = (0..n).collect();
    // Env-major, as the rollout holds them.
    let obs = probe.minibatch(&all, Device::Cpu, Kind::Float).unwrap().obs;
    let starts_of = |t: usize, steps: &[Vec<Step>]| {
        Tensor::from_slice(&steps.iter().map(|s| f32::from(u8::from(s[t].episode_start))).collect::<Vec<_>>())
    };
    // Behaviour data as an actor records it: the policy stepping both envs
    // together from random entering states, sampling its actions.
    let h0 = Tensor::randn([n_envs as i64, hidden], (Kind::Float, Device::Cpu)) * 0.5;
    let c0 = Tensor::randn([n_envs as i64, hidden], (Kind::Float, Device::Cpu)) * 0.5;
    let mut state = LstmState { h: h0.copy(), c: c0.copy() };
    let (mut hs, mut cs) = (Vec::new(), Vec::new());
    let mut picked: Vec<(i64, f32, f32)> = vec![(0, 0.0, 0.0); n];
    for t in 0..n_steps {
        hs.push(state.h.copy());
        cs.push(state.c.copy());
        let idx = Tensor::from_slice(&(0..n_envs).map(|e| (e * n_steps + t) as i64).collect::<Vec<_>>());
        let o = obs.index_select(0, &idx);
        let (out, next) =
            tch::no_grad(|| policy.forward_seq_t(&o, n_envs as i64, &state, &starts_of(t, &steps), false));
        let log_p = out.logits.log_softmax(-1, Kind::Float);
        let actions = log_p.exp().multinomial(1, true).squeeze_dim(-1);
        let lp = log_p.gather(-1, &actions.unsqueeze(-1), false).squeeze_dim(-1);
        let (a, lp, v): (Vec<i64>, Vec<f32>, Vec<f32>) =
            (Vec::try_from(&actions).unwrap(), Vec::try_from(&lp).unwrap(), Vec::try_from(&out.values).unwrap());
        for e in 0..n_envs {
            picked[e * n_steps + t] = (a[e], lp[e], v[e]);
        }
        state = next;
    }
    for (i, s) in steps.iter_mut().flatten().enumerate() {
        (s.action, s.log_prob, s.value) = (picked[i].0 as u32, picked[i].1, picked[i].2);
    }
    // [n_steps, n_envs, H]: the state before each step.
    let (hs, cs) = (Tensor::stack(&hs, 0), Tensor::stack(&cs, 0));
    let last_values = [0.37f32, -0.21];
    let mut rollout = Rollout::new(spec.clone());
    // Chunks of 8 steps: the wire carries the state at steps 0 and 8.
    for (e, (s, lv)) in steps.iter().zip(last_values).enumerate() {
        let known: Vec<KnownState> = [0usize, 8]
            .iter()
            .map(|&at| KnownState {
                at,
                h: rows(&hs.get(at as i64).get(e as i64)),
                c: rows(&cs.get(at as i64).get(e as i64)),
            })
            .collect();
        rollout.add_recurrent_stream(s, lv, &mut Carry::default(), config.gamma, config.gae_lambda, &known).unwrap();
    }
    rollout.replay_states(&|v| (v == 1).then_some(&policy), Device::Cpu).unwrap();
    let (rh, rc) = rollout.lstm_states().unwrap();
    let env_major = |t: &Tensor| rows(&t.transpose(0, 1).contiguous());
    let replay_diff = rh
        .iter()
        .zip(env_major(&hs))
        .chain(rc.iter().zip(env_major(&cs)))
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(replay_diff <= 1e-6, "{name}: replayed states differ from stepped ones by {replay_diff}");
    assert!(rollout.replay_error() <= 1e-6, "{name}: replay against carried states: {}", rollout.replay_error());

    let by_step = |v: &[f32]| Tensor::from_slice(v).view([n_envs as i64, n_steps as i64]).transpose(0, 1).contiguous();
    let flat = |f: &dyn Fn(&Step) -> f32| steps.iter().flatten().map(f).collect::<Vec<f32>>();
    let mut obs_shape = vec![n_envs as i64, n_steps as i64];
    obs_shape.extend_from_slice(&obs.size()[1..]);
    let mut perm = vec![1i64, 0];
    perm.extend((2..obs_shape.len() as i64).collect::<Vec<_>>());
    let tensors = [
        ("obs", obs.view(obs_shape.as_slice()).permute(perm.as_slice()).contiguous()),
        ("actions", by_step(&flat(&|s| s.action as f32))),
        ("rewards", by_step(&flat(&|s| s.reward))),
        ("episode_starts", by_step(&flat(&|s| f32::from(u8::from(s.episode_start))))),
        ("values", by_step(&flat(&|s| s.value))),
        ("log_probs", by_step(&flat(&|s| s.log_prob))),
        ("hidden", hs.contiguous()),
        ("cell", cs.contiguous()),
        ("last_values", Tensor::from_slice(&last_values)),
        ("dones", Tensor::from_slice(&[0f32, 0.0])),
    ];
    let rollout_file = dir.join(format!("{name}-rollout.safetensors"));
    let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, t)| (*k, t)).collect();
    Tensor::write_safetensors(&refs, &rollout_file).unwrap();
    let output = dir.join(format!("{name}-out.safetensors"));
    let case = serde_json::json!({
        "weights": weights, "rollout": rollout_file, "output": output, "n_envs": n_envs, "n_steps": n_steps,
        "batch_size": config.batch_size, "split_indices": splits,
        "hyper": {
            "n_epochs": config.n_epochs, "learning_rate": config.learning_rate, "gamma": config.gamma,
            "gae_lambda": config.gae_lambda, "clip_range": config.clip_range, "clip_range_vf": config.clip_range_vf,
            "ent_coef": config.ent_coef, "vf_coef": config.vf_coef, "max_grad_norm": config.max_grad_norm,
            "normalize_advantage": config.normalize_advantage,
        }
    });
    let case_file = dir.join(format!("{name}.json"));
    std::fs::write(&case_file, case.to_string()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../python/checks/rppo_sb3.py");
    let out = Command::new(env!("SEGDOOM_PYTHON_EXE")).arg(&script).arg(&case_file).output().expect("python");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let theirs: HashMap<String, Tensor> = Tensor::read_safetensors(&output).unwrap().into_iter().collect();
    let adv = by_step(&rollout.advantages);
    let ret = by_step(&rollout.returns);
    let d_adv = f64::try_from((&adv - theirs["sb3.advantages"].to_kind(Kind::Float)).abs().max()).unwrap();
    assert!(
        adv.allclose(&theirs["sb3.advantages"].to_kind(Kind::Float), 1e-5, 1e-5, false),
        "{name}: GAE differs from sb3-contrib by {d_adv}"
    );
    assert!(ret.allclose(&theirs["sb3.returns"].to_kind(Kind::Float), 1e-5, 1e-5, false), "{name}: returns differ");

    let before: HashMap<String, Tensor> =
        policy.var_store().variables().into_iter().map(|(k, v)| (k, v.detach().copy())).collect();
    let mut adam = Adam::new(config.learning_rate);
    let stats =
        update_recurrent(&policy, &mut adam, &rollout, &config, 0, splits, Device::Cpu, Decoding::Inline).unwrap();
    let per_epoch = n.div_ceil(config.batch_size as usize) as u32;
    assert_eq!(stats.gradient_steps, config.n_epochs * per_epoch, "{name}: every minibatch, the partial one too");
    let vars = policy.var_store().variables();
    let mut worst = 0f64;
    let mut noise = HashMap::new();
    for (k, ours) in &vars {
        let t = theirs.get(k).unwrap_or_else(|| panic!("{name}: sb3-contrib has no {k}"));
        let moved = f64::try_from((ours - &before[k]).abs().max()).unwrap();
        let diff = f64::try_from((ours - t).abs().max()).unwrap();
        if feeds_batch_norm(k, &vars) {
            let bound = 1.01 * config.learning_rate * stats.gradient_steps as f64;
            let theirs_moved = f64::try_from((t - &before[k]).abs().max()).unwrap();
            assert!(moved <= bound && theirs_moved <= bound, "{name}: {k} moved {moved} (sb3-contrib {theirs_moved})");
            noise.insert(k.clone(), t.copy());
            continue;
        }
        worst = worst.max(diff);
        let scale = f64::try_from(t.abs().max()).unwrap();
        if std::env::var_os("RPPO_DIAG").is_some() {
            eprintln!("{name}: {k}: diff {diff:e} moved {moved:e} max {scale:e}");
        }
        assert!(
            std::env::var_os("RPPO_DIAG").is_some() || diff <= 2e-5 + 1e-4 * scale,
            "{name}: {k} differs by {diff} (moved {moved})"
        );
        if ours.requires_grad() {
            assert!(moved > 0.0 || k.contains("bias"), "{name}: {k} did not train");
        }
    }
    if !noise.is_empty() {
        same_training_outputs(&policy, &theirs, &noise, &obs, name, "sb3-contrib");
    }
    eprintln!(
        "{name}: replay {replay_diff:e}, GAE {d_adv:e}, largest difference to sb3-contrib after {} gradient steps: {worst:e}",
        stats.gradient_steps
    );
}

#[test]
fn one_recurrent_update_matches_sb3_contrib_recurrent_ppo_train() {
    let dir = tempfile::tempdir().unwrap();
    // 32 samples in minibatches of 10: 10, 10, 10 and a partial 2 per epoch;
    // the splits cut sequences across minibatches and wrap env 1 into env 0.
    let env = |k: &str, d: usize| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
    let base = PpoConfig {
        n_epochs: env("RPPO_EPOCHS", 2) as u32,
        batch_size: env("RPPO_BATCH", 10) as u32,
        learning_rate: 1e-3,
        ..PpoConfig::default()
    };
    let splits = [5usize, 19][..base.n_epochs as usize].to_vec();
    let splits = splits.as_slice();
    let mlp = NetworkSpec::mlp(4, 2).with_lstm(16);
    if std::env::var_os("RPPO_SKIP_MLP").is_none() {
        check(mlp, PpoConfig { ent_coef: 0.01, ..base.clone() }, splits, dir.path(), "rppo-mlp");
    }
    let ss = NetworkSpec::thesis(Representation::Ss, 1).with_frame(44, 44).with_lstm(64);
    check(ss, PpoConfig { clip_range_vf: Some(0.2), ..base }, splits, dir.path(), "rppo-cnn-ss");
}
