//! PPO's update with Stable-Baselines3's semantics (`PPO.train`, SB3 2.x):
//! clipped surrogate (Schulman et al. 2017, eq. 7), value loss optionally
//! clipped around the old values, entropy bonus, per-minibatch advantage
//! normalisation, global gradient-norm clipping and Adam, with batch norm in
//! train mode.

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use segdoom_policy::Policy;
use segdoom_policy::net::{LstmState, entropy, log_prob};

use crate::Result;
use segdoom_torchkit::adam::{Adam, grad_norm_scale};

/// PPO hyperparameters. Defaults are the thesis' (SB3's where the thesis
/// kept them), DESIGN.md section 5.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Steps per environment in each rollout (thesis: 4096, with 4 envs).
    pub n_steps: u32,
    /// Minibatch size (thesis: 32; 64 for SS(4)).
    pub batch_size: u32,
    /// Passes over the rollout per update (thesis: 3).
    pub n_epochs: u32,
    /// Adam learning rate (thesis: 1e-3 for SS and RGB+SS, 9e-4 for RGB).
    pub learning_rate: f64,
    /// Decay the learning rate linearly to 0 over `total_steps` (SB3 zoo
    /// style; thesis: constant).
    pub linear_lr: bool,
    /// Discount (thesis: 0.99).
    pub gamma: f32,
    /// GAE lambda (thesis: 0.95).
    pub gae_lambda: f32,
    /// Surrogate clip range (thesis: 0.2).
    pub clip_range: f64,
    /// Decay the clip range linearly to 0 as well (thesis: constant).
    pub linear_clip: bool,
    /// Value clip range around the old values (thesis: none).
    pub clip_range_vf: Option<f64>,
    /// Entropy coefficient (thesis: 0).
    pub ent_coef: f64,
    /// Value loss coefficient (thesis: 0.5).
    pub vf_coef: f64,
    /// Gradient-norm clip (thesis: 0.5).
    pub max_grad_norm: f64,
    /// Normalise advantages per minibatch (thesis: true).
    pub normalize_advantage: bool,
    /// Stop an update's epochs early when approx KL exceeds 1.5x this (thesis: none).
    pub target_kl: Option<f64>,
    /// Environment steps to train for (thesis: 4,000,000).
    pub total_steps: u64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            n_steps: 4096,
            batch_size: 32,
            n_epochs: 3,
            learning_rate: 1e-3,
            linear_lr: false,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            linear_clip: false,
            clip_range_vf: None,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            normalize_advantage: true,
            target_kl: None,
            total_steps: 4_000_000,
        }
    }
}

impl PpoConfig {
    /// SB3's `progress_remaining`: 1 at the start, 0 at `total_steps`.
    pub fn progress_remaining(&self, steps: u64) -> f64 {
        1.0 - (steps as f64 / self.total_steps.max(1) as f64).min(1.0)
    }

    /// The learning rate and clip range at `steps`.
    pub fn schedules(&self, steps: u64) -> (f64, f64) {
        let p = self.progress_remaining(steps);
        let lr = if self.linear_lr { self.learning_rate * p } else { self.learning_rate };
        let clip = if self.linear_clip { self.clip_range * p } else { self.clip_range };
        (lr, clip)
    }
}

/// One minibatch, on the policy's device.
#[derive(Debug)]
pub struct Minibatch {
    /// Preprocessed observations.
    pub obs: Tensor,
    /// Actions, int64 `[N]`.
    pub actions: Tensor,
    /// Behaviour log-probabilities `[N]`.
    pub old_log_prob: Tensor,
    /// Behaviour values `[N]`.
    pub old_values: Tensor,
    /// Advantages `[N]`.
    pub advantages: Tensor,
    /// Returns `[N]`.
    pub returns: Tensor,
}

/// A padded sequence minibatch of a recurrent policy, on its device
/// (sb3-contrib's `RecurrentRolloutBufferSamples`): `n_seq` sequences of
/// equal padded length, flattened sequence by sequence.
#[derive(Debug)]
pub struct SeqMinibatch {
    /// The padded samples (padding rows are zeros).
    pub mb: Minibatch,
    /// True on the real rows, bool `[n_seq * max_len]`.
    pub mask: Tensor,
    /// Sequences.
    pub n_seq: i64,
    /// Real rows.
    pub real: usize,
    /// The state entering each sequence's first step, `[n_seq, H]`.
    pub state: LstmState,
    /// 1.0 where a step begins an episode, `[n_seq * max_len]`.
    pub episode_starts: Tensor,
}

/// What one gradient step measured (SB3's train/* metrics).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepStats {
    /// Clipped surrogate loss.
    pub policy_gradient_loss: f64,
    /// Value loss (MSE).
    pub value_loss: f64,
    /// `-mean(entropy)`.
    pub entropy_loss: f64,
    /// `mean((ratio - 1) - log ratio)`.
    pub approx_kl: f64,
    /// Share of samples whose ratio left the clip range.
    pub clip_fraction: f64,
    /// The total loss.
    pub loss: f64,
}

fn scalar(t: &Tensor) -> f64 {
    f64::try_from(t).unwrap_or(f64::NAN)
}

/// The PPO losses of a minibatch under the current network (train mode).
pub fn losses(policy: &Policy, mb: &Minibatch, config: &PpoConfig, clip_range: f64) -> (Tensor, StepStats) {
    let out = policy.forward_t(&mb.obs, true);
    let lp = log_prob(&out.logits, &mb.actions);
    let ent = entropy(&out.logits);
    let mut adv = mb.advantages.shallow_clone();
    if config.normalize_advantage && adv.size()[0] > 1 {
        // torch's std is the unbiased one, as SB3 uses.
        adv = (&adv - adv.mean(Kind::Float)) / (adv.std(true) + 1e-8);
    }
    let ratio = (&lp - &mb.old_log_prob).exp();
    let l1 = &adv * &ratio;
    let l2 = &adv * ratio.clamp(1.0 - clip_range, 1.0 + clip_range);
    let policy_loss = -l1.minimum(&l2).mean(Kind::Float);
    let values_pred = match config.clip_range_vf {
        None => out.values.shallow_clone(),
        Some(c) => &mb.old_values + (&out.values - &mb.old_values).clamp(-c, c),
    };
    let value_loss = (&mb.returns - values_pred).square().mean(Kind::Float);
    let entropy_loss = -ent.mean(Kind::Float);
    let loss = &policy_loss + &entropy_loss * config.ent_coef + &value_loss * config.vf_coef;
    let stats = tch::no_grad(|| {
        let log_ratio = &lp - &mb.old_log_prob;
        StepStats {
            policy_gradient_loss: scalar(&policy_loss),
            value_loss: scalar(&value_loss),
            entropy_loss: scalar(&entropy_loss),
            approx_kl: scalar(&((log_ratio.exp() - 1.0) - &log_ratio).mean(Kind::Float)),
            clip_fraction: scalar(&(&ratio - 1.0).abs().gt(clip_range).to_kind(Kind::Float).mean(Kind::Float)),
            loss: scalar(&loss),
        }
    });
    (loss, stats)
}

/// The PPO losses of a sequence minibatch under the current recurrent
/// network (train mode), as sb3-contrib's `RecurrentPPO.train`: every mean
/// over the real rows only, advantages normalised over them.
pub fn sequence_losses(
    policy: &Policy,
    smb: &SeqMinibatch,
    config: &PpoConfig,
    clip_range: f64,
) -> (Tensor, StepStats) {
    let mb = &smb.mb;
    let (out, _) = policy.forward_seq_t(&mb.obs, smb.n_seq, &smb.state, &smb.episode_starts, true);
    let m = &smb.mask;
    let lp = log_prob(&out.logits, &mb.actions);
    let ent = entropy(&out.logits);
    let mut adv = mb.advantages.shallow_clone();
    if config.normalize_advantage && smb.real > 1 {
        let real = adv.masked_select(m);
        adv = (&adv - real.mean(Kind::Float)) / (real.std(true) + 1e-8);
    }
    let ratio = (&lp - &mb.old_log_prob).exp();
    let l1 = &adv * &ratio;
    let l2 = &adv * ratio.clamp(1.0 - clip_range, 1.0 + clip_range);
    let policy_loss = -l1.minimum(&l2).masked_select(m).mean(Kind::Float);
    let values_pred = match config.clip_range_vf {
        None => out.values.shallow_clone(),
        Some(c) => &mb.old_values + (&out.values - &mb.old_values).clamp(-c, c),
    };
    let value_loss = (&mb.returns - values_pred).square().masked_select(m).mean(Kind::Float);
    let entropy_loss = -ent.masked_select(m).mean(Kind::Float);
    let loss = &policy_loss + &entropy_loss * config.ent_coef + &value_loss * config.vf_coef;
    let stats = tch::no_grad(|| {
        let log_ratio = &lp - &mb.old_log_prob;
        let clipped = (&ratio - 1.0).abs().gt(clip_range).to_kind(Kind::Float);
        StepStats {
            policy_gradient_loss: scalar(&policy_loss),
            value_loss: scalar(&value_loss),
            entropy_loss: scalar(&entropy_loss),
            approx_kl: scalar(&((log_ratio.exp() - 1.0) - &log_ratio).masked_select(m).mean(Kind::Float)),
            clip_fraction: scalar(&clipped.masked_select(m).mean(Kind::Float)),
            loss: scalar(&loss),
        }
    });
    (loss, stats)
}

/// The trainable parameters by name (what the optimiser updates).
pub fn trainable(policy: &Policy) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> =
        policy.var_store().variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// What one gradient step did.
#[derive(Debug, Clone, PartialEq)]
pub enum Stepped {
    /// The step was taken.
    Took(StepStats),
    /// The loss or the gradient was not finite: no step (counted by the
    /// caller), so nothing non-finite reaches the weights or Adam's moments.
    NonFinite,
    /// `target_kl` stops the update.
    KlStop,
}

/// One gradient step on a minibatch.
///
/// The gradients come back from autograd as fresh tensors instead of
/// accumulating into each parameter's `.grad` (torch's `autograd.grad`):
/// no zeroing pass and no add into the zeros, the same values for every
/// parameter the loss reaches (one it does not reach is skipped, as torch's
/// `zero_grad(set_to_none=True)` leaves it; the PPO loss reaches them all).
pub fn step(
    policy: &Policy,
    adam: &mut Adam,
    params: &[(String, Tensor)],
    mb: &Minibatch,
    config: &PpoConfig,
    clip_range: f64,
) -> Result<Stepped> {
    let (loss, stats) = losses(policy, mb, config, clip_range);
    apply(policy, adam, params, &loss, stats, config)
}

/// [`step`] on a sequence minibatch of a recurrent policy
/// ([`sequence_losses`]); the same non-finite, KL-stop, clipping and Adam.
pub fn step_sequences(
    policy: &Policy,
    adam: &mut Adam,
    params: &[(String, Tensor)],
    smb: &SeqMinibatch,
    config: &PpoConfig,
    clip_range: f64,
) -> Result<Stepped> {
    let (loss, stats) = sequence_losses(policy, smb, config, clip_range);
    apply(policy, adam, params, &loss, stats, config)
}

fn apply(
    policy: &Policy,
    adam: &mut Adam,
    params: &[(String, Tensor)],
    loss: &Tensor,
    stats: StepStats,
    config: &PpoConfig,
) -> Result<Stepped> {
    if !stats.loss.is_finite() {
        return Ok(Stepped::NonFinite);
    }
    if config.target_kl.is_some_and(|t| stats.approx_kl > 1.5 * t) {
        return Ok(Stepped::KlStop);
    }
    let grads = Tensor::f_run_backward(&[loss], &policy.gradient_inputs(params), false, false)?;
    // The norm is computed for clipping anyway: checking it costs nothing.
    let (norm, scale) = grad_norm_scale(&grads, config.max_grad_norm);
    if !norm.is_finite() {
        return Ok(Stepped::NonFinite);
    }
    adam.step_with(params, &grads, scale, policy.low_precision_copies());
    Ok(Stepped::Took(stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use segdoom_policy::NetworkSpec;
    use tch::Device;

    #[test]
    fn losses_by_hand() {
        let policy = Policy::new(NetworkSpec::mlp(2, 2), Device::Cpu, 0).unwrap();
        let obs = Tensor::from_slice(&[0.1f32, 0.2, -0.3, 0.4]).view([2, 2]);
        let out = tch::no_grad(|| policy.forward_t(&obs, true));
        let lp: Vec<f32> = Vec::try_from(out.logits.log_softmax(-1, Kind::Float).flatten(0, -1)).unwrap();
        let v: Vec<f32> = Vec::try_from(&out.values).unwrap();
        // Actions 0 and 1; old log-probs chosen so the ratios are e^0.5 and e^-0.1.
        let new_lp = [lp[0], lp[3]];
        let old = [new_lp[0] - 0.5, new_lp[1] + 0.1];
        let mb = Minibatch {
            obs,
            actions: Tensor::from_slice(&[0i64, 1]),
            old_log_prob: Tensor::from_slice(&old),
            old_values: Tensor::from_slice(&v),
            advantages: Tensor::from_slice(&[1.0f32, -1.0]),
            returns: Tensor::from_slice(&[v[0] + 1.0, v[1] - 2.0]),
        };
        let config = PpoConfig { normalize_advantage: false, ent_coef: 0.01, ..PpoConfig::default() };
        let (_, s) = losses(&policy, &mb, &config, 0.2);
        // Sample 0: A=1, ratio 1.6487 -> min(1.6487, 1.2) = 1.2.
        // Sample 1: A=-1, ratio 0.9048 -> min(-0.9048, -0.9048) = -0.9048.
        let (r0, r1) = (0.5f64.exp(), (-0.1f64).exp());
        let want = -(1.2 + -r1) / 2.0;
        assert!((s.policy_gradient_loss - want).abs() < 1e-5, "{s:?}");
        assert!((s.value_loss - (1.0 + 4.0) / 2.0).abs() < 1e-5);
        assert!((s.clip_fraction - 0.5).abs() < 1e-9, "one of two ratios is outside [0.8, 1.2]");
        let kl = ((r0 - 1.0 - 0.5) + (r1 - 1.0 + 0.1)) / 2.0;
        assert!((s.approx_kl - kl).abs() < 1e-5);
        // Entropy of two near-uniform actions is close to ln 2.
        assert!((s.entropy_loss + 2f64.ln()).abs() < 1e-3);
        assert!((s.loss - (want + 0.01 * s.entropy_loss + 0.5 * 2.5)).abs() < 1e-5);
        // Value clipping: predictions move at most 0.1 from the old values.
        let clipped = PpoConfig { clip_range_vf: Some(0.1), ..config };
        let (_, s) = losses(&policy, &mb, &clipped, 0.2);
        assert!((s.value_loss - 2.5).abs() < 1e-5, "predictions equal the old values here");
    }

    #[test]
    fn schedules() {
        let c = PpoConfig { total_steps: 100, linear_lr: true, ..PpoConfig::default() };
        assert_eq!(c.schedules(0), (1e-3, 0.2));
        assert!((c.schedules(50).0 - 5e-4).abs() < 1e-12);
        assert_eq!(c.schedules(50).1, 0.2, "the clip range stays unless linear_clip");
        assert_eq!(c.schedules(200).0, 0.0);
    }
}
