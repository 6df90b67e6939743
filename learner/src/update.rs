//! One PPO update over a rollout: `n_epochs` passes of shuffled minibatches
//! (the last one partial, as SB3's `RolloutBuffer.get`), observations
//! decoded per minibatch, metrics averaged the way SB3 logs them.

use std::time::Instant;

use segdoom_policy::{Policy, SplitMix64};
use tch::Device;

use crate::Result;
use crate::adam::Adam;
use crate::buffer::Rollout;
use crate::gae::explained_variance;
use crate::ppo::{PpoConfig, StepStats, step, trainable};

/// What an update did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct UpdateStats {
    /// Means over every minibatch (SB3's train/* values).
    pub mean: StepStats,
    /// Gradient steps taken.
    pub gradient_steps: u32,
    /// Explained variance of the behaviour values for the returns.
    pub explained_variance: f64,
    /// The learning rate used.
    pub learning_rate: f64,
    /// The clip range used.
    pub clip_range: f64,
    /// Seconds spent decoding observations.
    pub decode_seconds: f64,
    /// Seconds of the whole update.
    pub seconds: f64,
}

/// Fisher-Yates with our generator (SB3 uses numpy's permutation; with one
/// minibatch per epoch the order cannot matter, which the SB3 test uses).
pub fn permutation(n: usize, rng: &mut SplitMix64) -> Vec<usize> {
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        v.swap(i, j);
    }
    v
}

/// Runs PPO's epochs on `rollout` after `steps_done` environment steps.
pub fn update(
    policy: &Policy,
    adam: &mut Adam,
    rollout: &Rollout,
    config: &PpoConfig,
    steps_done: u64,
    rng: &mut SplitMix64,
    device: Device,
) -> Result<UpdateStats> {
    let started = Instant::now();
    let (lr, clip) = config.schedules(steps_done);
    adam.lr = lr;
    let params = trainable(policy);
    let n = rollout.len();
    let batch = (config.batch_size as usize).clamp(1, n.max(1));
    let mut sum = StepStats::default();
    let mut count = 0u32;
    let mut decode = 0.0;
    'epochs: for _ in 0..config.n_epochs {
        for idx in permutation(n, rng).chunks(batch) {
            let t = Instant::now();
            let mb = rollout.minibatch(idx, device, policy.input_kind())?;
            decode += t.elapsed().as_secs_f64();
            let Some(s) = step(policy, adam, &params, &mb, config, clip) else { break 'epochs };
            sum.policy_gradient_loss += s.policy_gradient_loss;
            sum.value_loss += s.value_loss;
            sum.entropy_loss += s.entropy_loss;
            sum.approx_kl += s.approx_kl;
            sum.clip_fraction += s.clip_fraction;
            sum.loss = s.loss;
            count += 1;
        }
    }
    let k = f64::from(count.max(1));
    let mean = StepStats {
        policy_gradient_loss: sum.policy_gradient_loss / k,
        value_loss: sum.value_loss / k,
        entropy_loss: sum.entropy_loss / k,
        approx_kl: sum.approx_kl / k,
        clip_fraction: sum.clip_fraction / k,
        loss: sum.loss,
    };
    Ok(UpdateStats {
        mean,
        gradient_steps: count,
        explained_variance: explained_variance(&rollout.values, &rollout.returns),
        learning_rate: lr,
        clip_range: clip,
        decode_seconds: decode,
        seconds: started.elapsed().as_secs_f64(),
    })
}
