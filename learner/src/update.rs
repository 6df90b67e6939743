//! One PPO update over a rollout: `n_epochs` passes of shuffled minibatches
//! (the last one partial, as SB3's `RolloutBuffer.get`), observations
//! decoded per minibatch, metrics averaged the way SB3 logs them.
//!
//! With a GPU, decoding runs one minibatch ahead on its own thread
//! ([`Decoding::Ahead`]), so the host decodes while the device steps. On the
//! CPU the step already uses every core: overlapping measured no faster on
//! the 2-core dev machine (the decoding thread took twice as long, and the
//! steps as much longer), so there it decodes in line.

use std::time::Instant;

use segdoom_common::batches::minibatches;
use segdoom_policy::{Policy, SplitMix64};
use segdoom_torchkit::rng::permutation;
use tch::Device;

use crate::Result;
use crate::buffer::Rollout;
use crate::gae::explained_variance;
use crate::ppo::{Minibatch, PpoConfig, SeqMinibatch, StepStats, Stepped, step, step_sequences, trainable};
use segdoom_torchkit::adam::Adam;

/// What an update did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct UpdateStats {
    /// Means over every minibatch (SB3's train/* values).
    pub mean: StepStats,
    /// Gradient steps taken.
    pub gradient_steps: u32,
    /// Gradient steps skipped for a non-finite loss or gradient.
    pub skipped_non_finite: u32,
    /// Explained variance of the behaviour values for the returns.
    pub explained_variance: f64,
    /// The learning rate used.
    pub learning_rate: f64,
    /// The clip range used.
    pub clip_range: f64,
    /// Seconds the gradient steps waited for decoded minibatches (the
    /// decoding on the update's critical path).
    pub decode_seconds: f64,
    /// Seconds the decoding thread spent decoding (mostly overlapped with
    /// the gradient steps).
    pub decode_busy_seconds: f64,
    /// Seconds of the whole update.
    pub seconds: f64,
}

/// When minibatches are decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decoding {
    /// Right before each gradient step, on the stepping thread.
    Inline,
    /// One minibatch ahead, on a thread of its own.
    Ahead,
}

impl Decoding {
    /// [`Decoding::Ahead`] when the steps run on a GPU, else inline.
    pub fn for_device(device: Device) -> Self {
        if device.is_cuda() { Self::Ahead } else { Self::Inline }
    }
}

/// Runs PPO's epochs on `rollout` after `steps_done` environment steps,
/// decoding minibatches as `decoding` says ([`Decoding::for_device`] is the
/// right choice for `device`).
///
/// A recurrent rollout trains on sequence minibatches, as sb3-contrib's
/// `RecurrentPPO`: each epoch's split index is drawn from `rng` up front
/// ([`update_recurrent`] takes them given).
#[allow(clippy::too_many_arguments)]
pub fn update(
    policy: &Policy,
    adam: &mut Adam,
    rollout: &Rollout,
    config: &PpoConfig,
    steps_done: u64,
    rng: &mut SplitMix64,
    device: Device,
    decoding: Decoding,
) -> Result<UpdateStats> {
    let n = rollout.len();
    if rollout.is_recurrent() {
        let splits: Vec<usize> = (0..config.n_epochs).map(|_| (rng.next_u64() % n.max(1) as u64) as usize).collect();
        return update_recurrent(policy, adam, rollout, config, steps_done, &splits, device, decoding);
    }
    // Every epoch's order is drawn up front, so the generator advances the
    // same way whatever the decoding thread's timing (also when target_kl
    // ends the update early: deterministic, if not what a lazy draw gives).
    let orders: Vec<Vec<usize>> = (0..config.n_epochs).map(|_| permutation(n, rng)).collect();
    epochs(policy, adam, rollout, config, steps_done, &orders, device, decoding)
}

/// The recurrent update with each epoch's split index given (sb3-contrib's
/// `np.random.randint(N)` in `RecurrentRolloutBuffer.get`): epoch e visits
/// samples `splits[e]..N` then `0..splits[e]` (env-major, as the rollout
/// holds them) in consecutive minibatches of `batch_size`, the last one
/// partial, each cut into padded sequences ([`Rollout::sequence_minibatch`]).
/// `splits` holds one index per epoch, each below the rollout's length.
#[allow(clippy::too_many_arguments)]
pub fn update_recurrent(
    policy: &Policy,
    adam: &mut Adam,
    rollout: &Rollout,
    config: &PpoConfig,
    steps_done: u64,
    splits: &[usize],
    device: Device,
    decoding: Decoding,
) -> Result<UpdateStats> {
    let n = rollout.len();
    if !rollout.is_recurrent() || !policy.is_recurrent() {
        return Err(crate::Error::Rollout("a recurrent update needs a recurrent network and rollout".into()));
    }
    if splits.len() != config.n_epochs as usize || splits.iter().any(|&s| s >= n.max(1)) {
        return Err(crate::Error::Rollout(format!(
            "split indices {splits:?} for {} epochs over {n} samples",
            config.n_epochs
        )));
    }
    let orders: Vec<Vec<usize>> = splits.iter().map(|&s| (s..n).chain(0..s).collect()).collect();
    epochs(policy, adam, rollout, config, steps_done, &orders, device, decoding)
}

/// A decoded minibatch of either kind.
enum Batch {
    Flat(Minibatch),
    Seq(Box<SeqMinibatch>),
}

/// The epochs over `orders` (one per epoch).
#[allow(clippy::too_many_arguments)]
fn epochs(
    policy: &Policy,
    adam: &mut Adam,
    rollout: &Rollout,
    config: &PpoConfig,
    steps_done: u64,
    orders: &[Vec<usize>],
    device: Device,
    decoding: Decoding,
) -> Result<UpdateStats> {
    let started = Instant::now();
    let (lr, clip) = config.schedules(steps_done);
    adam.lr = lr;
    let params = trainable(policy);
    let n = rollout.len();
    let batch = (config.batch_size as usize).clamp(1, n.max(1));
    // A lone last sample would poison the extractor's batch norm (SB3's
    // Python module raises on it instead); it is left out of that epoch.
    let batch_norm = policy.has_batch_norm();
    let batches: Vec<&[usize]> = orders.iter().flat_map(|o| minibatches(o, batch, batch_norm)).collect();
    if batches.is_empty() && n > 0 && config.n_epochs > 0 {
        return Err(crate::Error::Rollout(format!(
            "no minibatch to train on: {n} samples at batch_size {}, and this network's batch norm needs at \
             least 2 samples per minibatch (thesis: 32)",
            config.batch_size
        )));
    }
    let recurrent = rollout.is_recurrent();
    let kind = policy.input_kind();
    let mut sum = StepStats::default();
    let (mut count, mut skipped) = (0u32, 0u32);
    let (mut waited, mut busy) = (0.0, 0.0);
    let decode = |idx: &[usize]| {
        let t = Instant::now();
        let b = if recurrent {
            rollout.sequence_minibatch(idx, device, kind).map(|b| Batch::Seq(Box::new(b)))
        } else {
            rollout.minibatch(idx, device, kind).map(Batch::Flat)
        };
        (b, t.elapsed().as_secs_f64())
    };
    std::thread::scope(|s| -> Result<()> {
        let mut decoded: Box<dyn Iterator<Item = _>> = match decoding {
            Decoding::Inline => Box::new(batches.into_iter().map(decode)),
            Decoding::Ahead => {
                // One decoded minibatch queued while the next decodes: three
                // batches live at most (stepping, queued, waiting to queue).
                // The decoder stops when the steps stop listening.
                let (tx, rx) = std::sync::mpsc::sync_channel(1);
                s.spawn(move || batches.into_iter().map(decode).try_for_each(|d| tx.send(d)));
                Box::new(rx.into_iter())
            }
        };
        loop {
            let t = Instant::now();
            let Some((mb, took)) = decoded.next() else { return Ok(()) };
            waited += t.elapsed().as_secs_f64();
            busy += took;
            let stepped = match mb? {
                Batch::Flat(mb) => step(policy, adam, &params, &mb, config, clip)?,
                Batch::Seq(smb) => step_sequences(policy, adam, &params, &smb, config, clip)?,
            };
            let s = match stepped {
                Stepped::Took(s) => s,
                Stepped::NonFinite => {
                    skipped += 1;
                    continue;
                }
                Stepped::KlStop => return Ok(()),
            };
            sum.policy_gradient_loss += s.policy_gradient_loss;
            sum.value_loss += s.value_loss;
            sum.entropy_loss += s.entropy_loss;
            sum.approx_kl += s.approx_kl;
            sum.clip_fraction += s.clip_fraction;
            sum.loss = s.loss;
            count += 1;
        }
    })?;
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
        skipped_non_finite: skipped,
        explained_variance: explained_variance(&rollout.values, &rollout.returns),
        learning_rate: lr,
        clip_range: clip,
        decode_seconds: waited,
        decode_busy_seconds: busy,
        seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::buffer::Carry;
    use segdoom_codec::{MaskCodec, MaskShape, encode_mask};
    use segdoom_policy::{NetworkSpec, Precision, Representation};
    use segdoom_proto::v1::Step;
    use tch::Tensor;

    /// 40 steps of 36x36 masks, with rewards, actions and behaviour values.
    fn rollout() -> Rollout {
        let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 36);
        let mut r = Rollout::new(spec);
        r.add_stream(&rollout_steps(), 0.0, &mut Carry::default(), 0.99, 0.95).unwrap();
        r
    }

    fn rollout_steps() -> Vec<Step> {
        (0..40u32)
            .map(|i| {
                let m: Vec<u8> = (0..36 * 36u32).map(|p| ((p / 36 + p % 36 + i) / 7 % 13) as u8).collect();
                Step {
                    frames: vec![encode_mask(MaskCodec::Segv1, &m, MaskShape::new(36, 36), 13).unwrap()],
                    action: i % 5,
                    reward: if i % 9 == 0 { 1.0 } else { 0.0 },
                    log_prob: -2.9,
                    value: 0.1 * (i % 4) as f32,
                    episode_start: i == 0,
                    ..Step::default()
                }
            })
            .collect()
    }

    fn run(r: &Rollout, decoding: Decoding) -> Result<(UpdateStats, Vec<(String, Tensor)>)> {
        run_at(r, decoding, Precision::F32)
    }

    fn run_at(r: &Rollout, decoding: Decoding, precision: Precision) -> Result<(UpdateStats, Vec<(String, Tensor)>)> {
        let mut policy = Policy::new(r.spec()?.clone(), Device::Cpu, 3).unwrap();
        policy.set_precision(precision);
        let config = PpoConfig { batch_size: 8, n_epochs: 2, ..PpoConfig::default() };
        let mut adam = Adam::new(1e-3);
        let stats = update(&policy, &mut adam, r, &config, 0, &mut SplitMix64(5), Device::Cpu, decoding)?;
        Ok((stats, trainable(&policy)))
    }

    #[test]
    fn decoding_ahead_trains_exactly_as_inline() {
        let r = rollout();
        let (inline, w_inline) = run(&r, Decoding::Inline).unwrap();
        let (ahead, w_ahead) = run(&r, Decoding::Ahead).unwrap();
        assert_eq!(inline.gradient_steps, 10, "2 epochs of 5 minibatches");
        assert_eq!((inline.gradient_steps, inline.mean), (ahead.gradient_steps, ahead.mean));
        let initial = trainable(&Policy::new(r.spec().unwrap().clone(), Device::Cpu, 3).unwrap());
        let mut moved = false;
        for (((name, a), (_, b)), (_, w0)) in w_inline.iter().zip(&w_ahead).zip(&initial) {
            assert!(a.equal(b), "{name} differs between inline and ahead decoding");
            moved |= !a.equal(w0);
        }
        assert!(moved, "the update must change the weights");
        assert!(ahead.decode_busy_seconds > 0.0 && inline.decode_seconds > 0.0);
        // A bf16 extractor gets bf16 minibatches and trains the float32 weights
        // close to, but not exactly as, float32.
        let (low, w_low) = run_at(&r, Decoding::Ahead, Precision::Bf16).unwrap();
        assert_eq!(low.gradient_steps, 10);
        for (name, w) in &w_low {
            assert_eq!(w.kind(), tch::Kind::Float, "{name}");
        }
        let differ = w_low.iter().zip(&w_inline).any(|((_, a), (_, b))| !a.equal(b));
        assert!(differ, "bf16 must not be the float32 path");
        assert!((low.mean.value_loss - inline.mean.value_loss).abs() < 0.05 * inline.mean.value_loss.abs().max(1e-3));
    }

    /// 40 samples at batch 13: the 40th alone would turn the extractor's
    /// running variances into NaN, so each epoch takes 3 steps, not 4.
    #[test]
    fn a_lone_last_sample_is_no_minibatch_of_its_own() {
        let r = rollout();
        let policy = Policy::new(r.spec().unwrap().clone(), Device::Cpu, 3).unwrap();
        assert!(policy.has_batch_norm());
        let config = PpoConfig { batch_size: 13, n_epochs: 2, ..PpoConfig::default() };
        let mut adam = Adam::new(1e-3);
        let stats =
            update(&policy, &mut adam, &r, &config, 0, &mut SplitMix64(5), Device::Cpu, Decoding::Inline).unwrap();
        assert_eq!(stats.gradient_steps, 6);
        for (name, t) in policy.var_store().variables() {
            assert!(bool::try_from(t.isfinite().all()).unwrap(), "{name} is not finite");
        }
        // Batch size 1 leaves no minibatch at all: an error, not an update that trains nothing.
        let one = PpoConfig { batch_size: 1, ..config };
        let err = update(&policy, &mut adam, &r, &one, 0, &mut SplitMix64(5), Device::Cpu, Decoding::Inline);
        assert!(err.unwrap_err().to_string().contains("at least 2 samples"));
    }

    /// A recurrent rollout trains on sequence minibatches, its splits drawn
    /// from the generator: the same either way of decoding, and given splits
    /// are checked.
    #[test]
    fn recurrent_updates_decode_ahead_as_inline_and_check_their_splits() {
        let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 36).with_lstm(8);
        let mut r = Rollout::new(spec.clone());
        let mut steps: Vec<Step> = rollout_steps().into_iter().map(|s| Step { policy_version: 1, ..s }).collect();
        steps[17].episode_start = true;
        r.add_stream(&steps[..25], 0.0, &mut Carry::default(), 0.99, 0.95).unwrap();
        r.add_stream(&steps[25..], 0.0, &mut Carry::default(), 0.99, 0.95).unwrap();
        let behaviour = Policy::new(spec.clone(), Device::Cpu, 3).unwrap();
        r.replay_states(&|_| Some(&behaviour), Device::Cpu).unwrap();
        let config = PpoConfig { batch_size: 8, n_epochs: 2, ..PpoConfig::default() };
        let train = |decoding| {
            let policy = Policy::new(spec.clone(), Device::Cpu, 3).unwrap();
            let mut adam = Adam::new(1e-3);
            let stats = update(&policy, &mut adam, &r, &config, 0, &mut SplitMix64(5), Device::Cpu, decoding).unwrap();
            (stats, trainable(&policy))
        };
        let ((inline, a), (ahead, b)) = (train(Decoding::Inline), train(Decoding::Ahead));
        assert_eq!(inline.gradient_steps, 10, "2 epochs of 5 minibatches");
        assert_eq!(inline.mean, ahead.mean);
        assert!(a.iter().zip(&b).all(|((_, x), (_, y))| x.equal(y)));
        let policy = Policy::new(spec, Device::Cpu, 3).unwrap();
        let mut adam = Adam::new(1e-3);
        for bad in [&[1usize][..], &[1, 40]] {
            let e = update_recurrent(&policy, &mut adam, &r, &config, 0, bad, Device::Cpu, Decoding::Inline);
            assert!(e.is_err(), "{bad:?}");
        }
    }

    #[test]
    fn a_damaged_frame_fails_the_update_either_way() {
        let mut r = rollout();
        let f = &mut r.frames_mut()[17];
        f.data = f.data.slice(..f.data.len() / 2);
        for decoding in [Decoding::Inline, Decoding::Ahead] {
            assert!(run(&r, decoding).is_err(), "{decoding:?}");
        }
    }
}
