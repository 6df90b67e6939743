//! The compressed rollout buffer: observations stay in their wire encoding
//! (segv1 masks, lz4-planar RGB) until a minibatch needs them, and decode straight
//! into the batch. Each frame is kept once; SS(k) stacks are rebuilt at
//! sample time from the last k masks of the episode (the first mask repeated
//! at an episode start, as the actor's stack does).

use std::collections::VecDeque;

use segdoom_policy::obs::{MaskDecode, decode_batch_as};
use segdoom_policy::{NetworkSpec, Representation};
use segdoom_proto::v1::{EncodedFrame, Step};
use tch::{Device, Kind, Tensor};

use crate::gae::{Stream, bootstrapped_reward, gae};
use crate::ppo::Minibatch;
use crate::{Error, Result};

/// What one stream leaves for the next rollout: its newest masks, so SS(k)
/// stacks continue across the rollout boundary.
#[derive(Debug, Clone, Default)]
pub struct Carry {
    masks: VecDeque<EncodedFrame>,
}

/// Memory of the buffer against the layouts it replaces (the thesis'
/// comparison).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Memory {
    /// Samples held.
    pub samples: usize,
    /// Bytes this buffer holds (encoded frames, vectors, per-sample scalars).
    pub bytes: usize,
    /// Raw uint8 observations for the same samples (C x H x W each).
    pub raw_uint8_bytes: usize,
    /// SB3's float32 observation buffer for the same samples.
    pub sb3_float32_bytes: usize,
}

/// One rollout, ready for PPO epochs.
#[derive(Debug, Default)]
pub struct Rollout {
    spec: Option<NetworkSpec>,
    frames: Vec<EncodedFrame>,
    /// Per sample, `frames_per_obs` indices into `frames`.
    obs_frames: Vec<u32>,
    frames_per_obs: usize,
    vectors: Vec<f32>,
    /// Actions.
    pub actions: Vec<i64>,
    /// Behaviour log-probabilities.
    pub log_probs: Vec<f32>,
    /// Behaviour values.
    pub values: Vec<f32>,
    /// GAE advantages.
    pub advantages: Vec<f32>,
    /// Returns (advantages + values).
    pub returns: Vec<f32>,
}

impl Rollout {
    /// An empty rollout for `spec`.
    pub fn new(spec: NetworkSpec) -> Self {
        let frames_per_obs = match spec.representation {
            Representation::Rgb | Representation::Ss => 1,
            Representation::RgbSs => 2,
            Representation::SsStack => spec.stack as usize,
            Representation::Vector => 0,
        };
        Self { spec: Some(spec), frames_per_obs, ..Self::default() }
    }

    /// The spec its observations decode for.
    pub(crate) fn spec(&self) -> Result<&NetworkSpec> {
        self.spec.as_ref().ok_or_else(|| Error::Rollout("a rollout without a network spec".into()))
    }

    /// The encoded frames (to damage them in tests).
    #[cfg(test)]
    pub(crate) fn frames_mut(&mut self) -> &mut [EncodedFrame] {
        &mut self.frames
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    fn push_frame(&mut self, f: EncodedFrame) -> u32 {
        self.frames.push(f);
        (self.frames.len() - 1) as u32
    }

    /// Adds one environment's consecutive steps (oldest first) and computes
    /// their advantages. `last_value` is the value of the observation after
    /// the last step; `carry` links this stream to its previous rollout.
    pub fn add_stream(
        &mut self,
        steps: &[Step],
        last_value: f32,
        carry: &mut Carry,
        gamma: f32,
        lambda: f32,
    ) -> Result<()> {
        let spec = self.spec()?.clone();
        let k = spec.stack.max(1) as usize;
        // Mask indices of the current episode, newest last (SS(k) only).
        let mut history: VecDeque<u32> = VecDeque::with_capacity(k);
        if spec.representation == Representation::SsStack && steps.first().is_some_and(|s| !s.episode_start) {
            for m in std::mem::take(&mut carry.masks) {
                let i = self.push_frame(m);
                history.push_back(i);
            }
        }
        let mut stream = Stream { last_value, ..Stream::default() };
        for (t, s) in steps.iter().enumerate() {
            self.push_obs(&spec, s, &mut history, k)?;
            let next_starts = steps.get(t + 1).is_some_and(|n| n.episode_start);
            // A step followed by a new trajectory without an end was cut off
            // (its episode was dropped): bootstrap it from its own value.
            let cut = next_starts && !s.terminated && !s.truncated;
            let reward = if cut {
                s.reward + gamma * s.value
            } else {
                bootstrapped_reward(s.reward, s.truncated, s.bootstrap_value, gamma)
            };
            stream.rewards.push(reward);
            stream.values.push(s.value);
            stream.dones.push(s.terminated || s.truncated || cut);
            self.actions.push(i64::from(s.action));
            self.log_probs.push(s.log_prob);
            self.values.push(s.value);
        }
        let (adv, ret) = gae(&stream, gamma, lambda);
        self.advantages.extend(adv);
        self.returns.extend(ret);
        if spec.representation == Representation::SsStack {
            carry.masks = history.iter().skip(1).map(|&i| self.frames[i as usize].clone()).collect();
        }
        Ok(())
    }

    fn push_obs(&mut self, spec: &NetworkSpec, s: &Step, history: &mut VecDeque<u32>, k: usize) -> Result<()> {
        match spec.representation {
            Representation::Vector => {
                if s.vector_obs.len() != spec.obs_dim as usize {
                    return Err(Error::Rollout(format!(
                        "a vector observation of {} values, the network takes {}",
                        s.vector_obs.len(),
                        spec.obs_dim
                    )));
                }
                self.vectors.extend_from_slice(&s.vector_obs);
            }
            Representation::SsStack => {
                let [mask] = s.frames.as_slice() else {
                    return Err(Error::Rollout(format!("an SS(k) step carries 1 mask, not {}", s.frames.len())));
                };
                let i = self.push_frame(mask.clone());
                if s.episode_start || history.is_empty() {
                    history.clear();
                    history.extend(std::iter::repeat_n(i, k));
                } else {
                    if history.len() == k {
                        history.pop_front();
                    }
                    history.push_back(i);
                    while history.len() < k {
                        let first = history[0];
                        history.push_front(first);
                    }
                }
                self.obs_frames.extend(history.iter().copied());
            }
            _ => {
                if s.frames.len() != self.frames_per_obs {
                    return Err(Error::Rollout(format!(
                        "a step with {} frames, {:?} needs {}",
                        s.frames.len(),
                        spec.representation,
                        self.frames_per_obs
                    )));
                }
                for f in &s.frames {
                    let i = self.push_frame(f.clone());
                    self.obs_frames.push(i);
                }
            }
        }
        Ok(())
    }

    /// The minibatch of samples `idx`, observations decoded into the batch
    /// as `kind` (float32, or bfloat16 for a bf16 extractor: [`segdoom_policy::Policy::input_kind`]).
    pub fn minibatch(&self, idx: &[usize], device: Device, kind: Kind) -> Result<Minibatch> {
        let spec = self.spec()?;
        let n = idx.len() as i64;
        let obs = if spec.representation == Representation::Vector {
            let d = spec.obs_dim as usize;
            let flat: Vec<f32> = idx.iter().flat_map(|&i| self.vectors[i * d..(i + 1) * d].iter().copied()).collect();
            Tensor::from_slice(&flat).view([n, d as i64]).to_device(device)
        } else {
            // Frames are shared buffers: the clones copy no pixel data.
            let batch: Vec<Vec<EncodedFrame>> = idx
                .iter()
                .map(|&i| {
                    let ids = &self.obs_frames[i * self.frames_per_obs..(i + 1) * self.frames_per_obs];
                    ids.iter().map(|&f| self.frames[f as usize].clone()).collect()
                })
                .collect();
            decode_batch_as(spec, &batch, device, MaskDecode::for_device(device), kind)
                .map_err(|e| Error::Rollout(e.to_string()))?
        };
        let pick_f = |v: &[f32]| Tensor::from_slice(&idx.iter().map(|&i| v[i]).collect::<Vec<_>>()).to_device(device);
        Ok(Minibatch {
            obs,
            actions: Tensor::from_slice(&idx.iter().map(|&i| self.actions[i]).collect::<Vec<_>>()).to_device(device),
            old_log_prob: pick_f(&self.log_probs),
            old_values: pick_f(&self.values),
            advantages: pick_f(&self.advantages),
            returns: pick_f(&self.returns),
        })
    }

    /// What the buffer holds against raw uint8 and SB3's float32 layouts.
    pub fn memory(&self) -> Memory {
        let Some(spec) = &self.spec else { return Memory::default() };
        let per_obs = if spec.representation == Representation::Vector {
            spec.obs_dim as usize
        } else {
            (spec.channels() * spec.height * spec.width) as usize
        };
        let scalars = self.len() * (8 + 4 * 4);
        let frames: usize = self.frames.iter().map(|f| f.data.len() + 16).sum();
        let bytes = frames + self.obs_frames.len() * 4 + self.vectors.len() * 4 + scalars;
        let raw = if spec.representation == Representation::Vector { 4 * per_obs } else { per_obs };
        Memory {
            samples: self.len(),
            bytes,
            raw_uint8_bytes: self.len() * raw,
            sb3_float32_bytes: self.len() * 4 * per_obs,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use segdoom_codec::{MaskCodec, MaskShape, encode_mask};
    use tch::Kind;

    /// A 33x33 mask filled with class `id`, as a wire frame.
    fn mask(id: u8) -> EncodedFrame {
        encode_mask(MaskCodec::Segv1, &[id; 33 * 33], MaskShape::new(33, 33), 13).unwrap()
    }

    fn step(id: u8, episode_start: bool) -> Step {
        Step { frames: vec![mask(id)], episode_start, ..Step::default() }
    }

    /// The class ids of sample i's channels.
    fn stack_ids(r: &Rollout, i: usize) -> Vec<u8> {
        let obs = r.minibatch(&[i], Device::Cpu, Kind::Float).unwrap().obs;
        // Channels hold id * 20 / 255; every pixel of a channel is the same.
        let firsts: Vec<f32> = Vec::try_from(obs.get(0).select(1, 0).select(1, 0).to_kind(Kind::Float)).unwrap();
        firsts.iter().map(|v| (v * 255.0 / 20.0).round() as u8).collect()
    }

    #[test]
    fn ss_stacks_are_rebuilt_within_episodes_and_across_rollouts() {
        let spec = NetworkSpec::thesis(Representation::SsStack, 3).with_frame(33, 33);
        let mut carry = Carry::default();
        // Masks 1..=5; a new episode starts at mask 4.
        let steps = [step(1, true), step(2, false), step(3, false), step(4, true), step(5, false)];
        let mut r = Rollout::new(spec.clone());
        r.add_stream(&steps, 0.0, &mut carry, 0.99, 0.95).unwrap();
        let stacks: Vec<Vec<u8>> = (0..5).map(|i| stack_ids(&r, i)).collect();
        assert_eq!(stacks, [vec![1, 1, 1], vec![1, 1, 2], vec![1, 2, 3], vec![4, 4, 4], vec![4, 4, 5]]);
        assert_eq!(r.frames.len(), 5, "each frame once, not k times");
        // The next rollout continues the episode: its first stack reaches back.
        let mut next = Rollout::new(spec.clone());
        next.add_stream(&[step(6, false), step(7, false)], 0.0, &mut carry, 0.99, 0.95).unwrap();
        assert_eq!(stack_ids(&next, 0), [4, 5, 6]);
        assert_eq!(stack_ids(&next, 1), [5, 6, 7]);
        // A stream of the wrong shape is an error, not a panic.
        let bad = Step { frames: vec![mask(1), mask(2)], ..Step::default() };
        assert!(Rollout::new(spec).add_stream(&[bad], 0.0, &mut Carry::default(), 0.99, 0.95).is_err());
    }

    #[test]
    fn memory_counts_encoded_bytes_against_raw_and_float32() {
        let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(33, 33);
        let mut r = Rollout::new(spec);
        let steps: Vec<Step> = (0..10).map(|i| step(i % 13, i == 0)).collect();
        r.add_stream(&steps, 0.0, &mut Carry::default(), 0.99, 0.95).unwrap();
        let m = r.memory();
        assert_eq!((m.samples, m.raw_uint8_bytes, m.sb3_float32_bytes), (10, 10 * 33 * 33, 4 * 10 * 33 * 33));
        assert!(m.bytes < m.raw_uint8_bytes / 5, "{m:?}");
    }
}
