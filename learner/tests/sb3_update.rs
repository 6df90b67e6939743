//! One full PPO update against Stable-Baselines3's `PPO.train()` on the same
//! rollout and the same initial weights (`python/checks/ppo_sb3.py`): the
//! advantages, and every tensor after the update (weights and batch-norm
//! running statistics), agree within float tolerance. One minibatch covers
//! the rollout, so shuffling order cannot differ. The biases that feed a
//! batch norm have no true gradient and are compared by their effect on the
//! network's outputs instead (`same_training_outputs`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

mod common;

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use segdoom_learner::buffer::{Carry, Rollout};
use segdoom_learner::ppo::PpoConfig;
use segdoom_learner::update::{Decoding, update};
use segdoom_policy::{NetworkSpec, Policy, Representation, SplitMix64};
use segdoom_proto::v1::Step;
use segdoom_torchkit::adam::Adam;
use tch::{Device, Kind, Tensor};

use common::{feeds_batch_norm, same_training_outputs, streams};

fn check(spec: NetworkSpec, config: PpoConfig, dir: &Path, name: &str) {
    let (n_envs, n_steps) = (2usize, 16usize);
    let n = n_envs * n_steps;
    let mut rng = SplitMix64(42);
    let policy = Policy::new(spec.clone(), Device::Cpu, 7).unwrap();
    // Random biases and batch-norm affine terms: fresh ones are 0 and 1.
    tch::no_grad(|| {
        for (k, mut v) in policy.var_store().variables() {
            if k.ends_with("bias") || (k.ends_with("weight") && v.dim() == 1) {
                let _ = v.g_add_(&(Tensor::randn(v.size(), (Kind::Float, Device::Cpu)) * 0.1));
            }
        }
    });
    let weights = dir.join(format!("{name}-w.safetensors"));
    policy.save(&weights).unwrap();
    let mut steps = streams(&spec, n_envs, n_steps, 0, &mut rng);
    // Behaviour data as an actor would record it: the policy's own choices.
    let mut probe = Rollout::new(spec.clone());
    for s in &steps {
        probe.add_stream(s, 0.0, &mut Carry::default(), config.gamma, config.gae_lambda).unwrap();
    }
    let all: Vec<usize> = (0..n).collect();
    let obs = probe.minibatch(&all, Device::Cpu, tch::Kind::Float).unwrap().obs;
    let (actions, log_probs, values) = policy.act(&obs, false);
    let (actions, log_probs, values): (Vec<i64>, Vec<f32>, Vec<f32>) =
        (Vec::try_from(&actions).unwrap(), Vec::try_from(&log_probs).unwrap(), Vec::try_from(&values).unwrap());
    for (i, s) in steps.iter_mut().flatten().enumerate() {
        (s.action, s.log_prob, s.value) = (actions[i] as u32, log_probs[i], values[i]);
    }
    let last_values = [0.37f32, -0.21];
    let mut rollout = Rollout::new(spec.clone());
    for (s, lv) in steps.iter().zip(last_values) {
        rollout.add_stream(s, lv, &mut Carry::default(), config.gamma, config.gae_lambda).unwrap();
    }

    // SB3's buffer is [n_steps, n_envs]; ours is env after env.
    let by_step = |v: &[f32]| Tensor::from_slice(v).view([n_envs as i64, n_steps as i64]).transpose(0, 1).contiguous();
    let flat = |f: &dyn Fn(&Step) -> f32| steps.iter().flatten().map(f).collect::<Vec<f32>>();
    let mut obs_shape = vec![n_envs as i64, n_steps as i64];
    obs_shape.extend_from_slice(&obs.size()[1..]);
    let mut perm = vec![1i64, 0];
    perm.extend((2..obs_shape.len() as i64).collect::<Vec<_>>());
    let tensors = [
        ("obs", obs.view(obs_shape.as_slice()).permute(perm.as_slice()).contiguous()),
        ("actions", by_step(&actions.iter().map(|&a| a as f32).collect::<Vec<_>>())),
        ("rewards", by_step(&flat(&|s| s.reward))),
        ("episode_starts", by_step(&flat(&|s| f32::from(u8::from(s.episode_start))))),
        ("values", by_step(&values)),
        ("log_probs", by_step(&log_probs)),
        ("last_values", Tensor::from_slice(&last_values)),
        ("dones", Tensor::from_slice(&[0f32, 0.0])),
    ];
    let rollout_file = dir.join(format!("{name}-rollout.safetensors"));
    let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, t)| (*k, t)).collect();
    Tensor::write_safetensors(&refs, &rollout_file).unwrap();
    let output = dir.join(format!("{name}-out.safetensors"));
    let case = serde_json::json!({
        "weights": weights, "rollout": rollout_file, "output": output, "n_envs": n_envs, "n_steps": n_steps,
        "hyper": {
            "n_epochs": config.n_epochs, "learning_rate": config.learning_rate, "gamma": config.gamma,
            "gae_lambda": config.gae_lambda, "clip_range": config.clip_range, "clip_range_vf": config.clip_range_vf,
            "ent_coef": config.ent_coef, "vf_coef": config.vf_coef, "max_grad_norm": config.max_grad_norm,
        }
    });
    let case_file = dir.join(format!("{name}.json"));
    std::fs::write(&case_file, case.to_string()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../python/checks/ppo_sb3.py");
    let out = Command::new(env!("SEGDOOM_PYTHON_EXE")).arg(&script).arg(&case_file).output().expect("python");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let theirs: HashMap<String, Tensor> = Tensor::read_safetensors(&output).unwrap().into_iter().collect();
    let adv = by_step(&rollout.advantages);
    let ret = by_step(&rollout.returns);
    assert!(
        adv.allclose(&theirs["sb3.advantages"].to_kind(Kind::Float), 1e-5, 1e-5, false),
        "{name}: GAE differs from SB3"
    );
    assert!(ret.allclose(&theirs["sb3.returns"].to_kind(Kind::Float), 1e-5, 1e-5, false), "{name}: returns differ");

    let before: HashMap<String, Tensor> =
        policy.var_store().variables().into_iter().map(|(k, v)| (k, v.detach().copy())).collect();
    let mut adam = Adam::new(config.learning_rate);
    let stats =
        update(&policy, &mut adam, &rollout, &config, 0, &mut SplitMix64(1), Device::Cpu, Decoding::Inline).unwrap();
    assert_eq!(stats.gradient_steps, config.n_epochs, "one minibatch per epoch");
    let vars = policy.var_store().variables();
    let mut worst = 0f64;
    let mut noise = HashMap::new();
    for (k, ours) in &vars {
        let t = theirs.get(k).unwrap_or_else(|| panic!("{name}: SB3 has no {k}"));
        let moved = f64::try_from((ours - &before[k]).abs().max()).unwrap();
        let diff = f64::try_from((ours - t).abs().max()).unwrap();
        if feeds_batch_norm(k, &vars) {
            // Adam moves a parameter by at most about the learning rate per
            // step (m/sqrt(v) <= 1.001 over the first steps), noise or not.
            let bound = 1.01 * config.learning_rate * stats.gradient_steps as f64;
            let theirs_moved = f64::try_from((t - &before[k]).abs().max()).unwrap();
            assert!(moved <= bound && theirs_moved <= bound, "{name}: {k} moved {moved} (SB3 {theirs_moved})");
            noise.insert(k.clone(), t.copy());
            continue;
        }
        worst = worst.max(diff);
        assert!(
            diff <= 2e-5 + 1e-4 * f64::try_from(t.abs().max()).unwrap(),
            "{name}: {k} differs by {diff} (moved {moved})"
        );
        if ours.requires_grad() {
            assert!(moved > 0.0 || k.contains("bias"), "{name}: {k} did not train");
        }
    }
    if !noise.is_empty() {
        same_training_outputs(&policy, &theirs, &noise, &obs, name, "SB3");
    }
    eprintln!("{name}: largest difference to SB3 after {} gradient steps: {worst:e}", stats.gradient_steps);
}

#[test]
fn one_update_matches_sb3_ppo_train() {
    let dir = tempfile::tempdir().unwrap();
    let base = PpoConfig { n_epochs: 3, learning_rate: 1e-3, ..PpoConfig::default() };
    check(NetworkSpec::mlp(4, 2), PpoConfig { ent_coef: 0.01, ..base.clone() }, dir.path(), "mlp");
    let ss = NetworkSpec::thesis(Representation::Ss, 1).with_frame(48, 64);
    check(ss, PpoConfig { clip_range_vf: Some(0.2), ..base }, dir.path(), "cnn-ss");
}
