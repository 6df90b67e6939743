//! What the update tests against SB3 and sb3-contrib share: the synthetic
//! rollout and the comparison of outputs where batch-norm-fed biases differ.

#![allow(clippy::unwrap_used)]

use std::collections::HashMap;

use segdoom_codec::{MaskCodec, MaskShape, encode_mask};
use segdoom_policy::{NetworkSpec, Policy, Representation, SplitMix64};
use segdoom_proto::v1::Step;
use tch::{Device, Tensor};

pub fn unit(rng: &mut SplitMix64) -> f32 {
    (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32
}

/// `n_envs` streams of `n_steps`, acted by `policy_version`; env e's
/// episode ends after step 5 + 4e.
pub fn streams(
    spec: &NetworkSpec,
    n_envs: usize,
    n_steps: usize,
    policy_version: u64,
    rng: &mut SplitMix64,
) -> Vec<Vec<Step>> {
    (0..n_envs)
        .map(|e| {
            (0..n_steps)
                .map(|t| {
                    let mut s = Step {
                        reward: unit(rng) * 2.0 - 0.5,
                        terminated: t == 5 + 4 * e,
                        episode_start: t == 0 || t == 6 + 4 * e,
                        policy_version,
                        ..Step::default()
                    };
                    if spec.representation == Representation::Vector {
                        s.vector_obs = (0..spec.obs_dim).map(|_| unit(rng) * 2.0 - 1.0).collect();
                    } else {
                        let (h, w) = (spec.height, spec.width);
                        // Blocky masks, like real ones, with every class.
                        let mask: Vec<u8> = (0..h * w)
                            .map(|p| (((p / w) / 6 * 7 + (p % w) / 8 + (t as u32) * 3 + e as u32) % 13) as u8)
                            .collect();
                        s.frames = vec![encode_mask(MaskCodec::Segv1, &mask, MaskShape::new(h, w), 13).unwrap()];
                    }
                    s
                })
                .collect()
        })
        .collect()
}

/// Compares the batch-norm-fed biases by their effect. SB3's updated network
/// gives the same train-mode outputs (the mode the loss is defined in) with
/// our values of those biases as with its own: they do not matter, so
/// excluding them hides nothing. And our network's outputs equal SB3's. Eval
/// mode is left out on purpose: there the running means hold the momentum-
/// weighted bias noise of each side (values differed up to 0.3 of the
/// tolerance in 20 runs, the noise itself up to 0.8).
pub fn same_training_outputs(
    policy: &Policy,
    theirs: &HashMap<String, Tensor>,
    noise: &HashMap<String, Tensor>,
    obs: &Tensor,
    name: &str,
    reference: &str,
) {
    let network = |biases: Option<&Policy>| {
        let net = Policy::new(policy.spec().clone(), Device::Cpu, 7).unwrap();
        let ours = policy.var_store().variables();
        tch::no_grad(|| {
            for (k, mut v) in net.var_store().variables() {
                let from = if biases.is_some() && noise.contains_key(&k) { &ours[&k] } else { &theirs[&k] };
                v.copy_(from);
            }
        });
        net
    };
    // forward_t(.., true) moves running statistics: run each network once.
    let out = |p: &Policy| tch::no_grad(|| p.forward_t(obs, true));
    let (sb3, mixed, ours) = (out(&network(None)), out(&network(Some(policy))), out(policy));
    let diff = |x: &Tensor, y: &Tensor| f64::try_from((x - y).abs().max()).unwrap();
    let scale = |y: &Tensor| f64::try_from(y.abs().max()).unwrap();
    for (what, a, b, c) in
        [("logits", &sb3.logits, &mixed.logits, &ours.logits), ("values", &sb3.values, &mixed.values, &ours.values)]
    {
        // Only float rounding separates the first pair.
        assert!(diff(a, b) <= 1e-6 * (1.0 + scale(a)), "{name}: the batch-norm-fed biases change the {what}");
        let d = diff(a, c);
        // 2e-4 relative: on an AVX-512 CPU (AMD EPYC, avx512_bf16) oneDNN's
        // kernels round differently enough that eight Adam steps leave the
        // recurrent CNN's values 1.29e-4 apart at scale 0.87 (1.5e-4
        // relative; its logits 7e-6), over the 1e-4 that held elsewhere.
        assert!(d <= 2e-5 + 2e-4 * scale(a), "{name}: train-mode {what} differ from {reference}'s by {d}");
    }
}

/// A bias whose true gradient is zero: that of a layer feeding a batch norm
/// (`P.N.bias` where `P.(N+1).running_mean` exists). In train mode the norm
/// subtracts the batch mean, bias included, so the loss does not depend on it;
/// its computed gradient is summation noise that Adam (eps 1e-5 in SB3's PPO)
/// turns into steps of up to the learning rate, different in every
/// implementation.
pub fn feeds_batch_norm(k: &str, vars: &HashMap<String, Tensor>) -> bool {
    let Some((parent, index)) = k.strip_suffix(".bias").and_then(|layer| layer.rsplit_once('.')) else {
        return false;
    };
    index.parse::<usize>().is_ok_and(|i| vars.contains_key(&format!("{parent}.{}.running_mean", i + 1)))
}
