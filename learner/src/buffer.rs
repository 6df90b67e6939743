//! The compressed rollout buffer: observations stay in their wire encoding
//! (segv1 masks, lz4-planar RGB) until a minibatch needs them, and decode straight
//! into the batch. Each frame is kept once; SS(k) stacks are rebuilt at
//! sample time from the last k masks of the episode (the first mask repeated
//! at an episode start, as the actor's stack does).

use std::collections::VecDeque;

use segdoom_policy::net::LstmState;
use segdoom_policy::obs::{MaskDecode, decode_batch_as};
use segdoom_policy::{NetworkSpec, Policy, Representation};
use segdoom_proto::v1::{EncodedFrame, Step};
use tch::{Device, Kind, Tensor};

use crate::gae::{Stream, bootstrapped_reward, gae};
use crate::ppo::{Minibatch, SeqMinibatch};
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

/// An LSTM state a stream's steps are known to enter with: `h` and `c` of
/// `lstm_hidden` floats each, before step `at` of the stream (not yet reset
/// by that step's `episode_start`, as sb3-contrib stores it). The state at
/// step 0 starts the stream's replay; later ones (what the wire carried at
/// each chunk start) check it and replace the replayed state.
#[derive(Debug, Clone, PartialEq)]
pub struct KnownState {
    /// The step of the stream the state enters.
    pub at: usize,
    /// The hidden state.
    pub h: Vec<f32>,
    /// The cell state.
    pub c: Vec<f32>,
}

/// The recurrent part of a rollout, per sample.
#[derive(Debug, Default)]
struct Recurrent {
    hidden: usize,
    /// The step begins an episode (the state entering it is zeroed).
    episode_starts: Vec<bool>,
    /// The step is its stream's first: a sequence starts there.
    stream_starts: Vec<bool>,
    /// The behaviour policy version of each step.
    versions: Vec<u64>,
    /// The state before each step, `hidden` floats per sample each.
    h: Vec<f32>,
    c: Vec<f32>,
    /// Which samples' states are known from the wire.
    known: Vec<bool>,
    /// Streams (first sample, length) whose states still need replaying.
    pending: Vec<(usize, usize)>,
    /// Largest |replayed - carried| over every state the wire carried.
    replay_error: f32,
}

/// One rollout, ready for PPO epochs.
#[derive(Debug, Default)]
pub struct Rollout {
    recurrent: Option<Recurrent>,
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
        let recurrent =
            spec.is_recurrent().then(|| Recurrent { hidden: spec.lstm_hidden as usize, ..Recurrent::default() });
        Self { spec: Some(spec), frames_per_obs, recurrent, ..Self::default() }
    }

    /// Whether the rollout holds LSTM states (a recurrent spec).
    pub fn is_recurrent(&self) -> bool {
        self.recurrent.is_some()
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
    ///
    /// A recurrent rollout takes the stream as entering its first step with
    /// the zero state ([`Rollout::add_recurrent_stream`] takes known states).
    pub fn add_stream(
        &mut self,
        steps: &[Step],
        last_value: f32,
        carry: &mut Carry,
        gamma: f32,
        lambda: f32,
    ) -> Result<()> {
        match &self.recurrent {
            None => self.add_steps(steps, last_value, carry, gamma, lambda),
            Some(r) => {
                let zero = vec![0.0; r.hidden];
                let known = [KnownState { at: 0, h: zero.clone(), c: zero }];
                self.add_recurrent_stream(steps, last_value, carry, gamma, lambda, &known)
            }
        }
    }

    /// [`Rollout::add_stream`] for a recurrent spec: `known` holds the state
    /// entering the stream's first step (`at` 0, required) and any later
    /// ones known (each chunk start's, from the wire), in order. The other
    /// steps' states are rebuilt by [`Rollout::replay_states`], which must
    /// run before the rollout trains.
    pub fn add_recurrent_stream(
        &mut self,
        steps: &[Step],
        last_value: f32,
        carry: &mut Carry,
        gamma: f32,
        lambda: f32,
        known: &[KnownState],
    ) -> Result<()> {
        let Some(hidden) = self.recurrent.as_ref().map(|r| r.hidden) else {
            return Err(Error::Rollout("LSTM states for a feed-forward network".into()));
        };
        if !steps.is_empty() && known.first().is_none_or(|k| k.at != 0) {
            return Err(Error::Rollout("a recurrent stream without the state entering its first step".into()));
        }
        for (i, k) in known.iter().enumerate() {
            if k.h.len() != hidden || k.c.len() != hidden {
                return Err(Error::Rollout(format!(
                    "an LSTM state of {} and {} floats, the network's LSTM has {hidden}",
                    k.h.len(),
                    k.c.len()
                )));
            }
            if k.at >= steps.len().max(1) || (i > 0 && k.at <= known[i - 1].at) {
                return Err(Error::Rollout(format!(
                    "a known LSTM state at step {} of a stream of {}",
                    k.at,
                    steps.len()
                )));
            }
        }
        let start = self.len();
        self.add_steps(steps, last_value, carry, gamma, lambda)?;
        let Some(r) = self.recurrent.as_mut() else { return Ok(()) };
        r.episode_starts.extend(steps.iter().map(|s| s.episode_start));
        r.stream_starts.extend((0..steps.len()).map(|t| t == 0));
        r.versions.extend(steps.iter().map(|s| s.policy_version));
        r.h.resize((start + steps.len()) * hidden, 0.0);
        r.c.resize((start + steps.len()) * hidden, 0.0);
        r.known.resize(start + steps.len(), false);
        for k in known.iter().filter(|k| k.at < steps.len()) {
            let i = start + k.at;
            r.h[i * hidden..(i + 1) * hidden].copy_from_slice(&k.h);
            r.c[i * hidden..(i + 1) * hidden].copy_from_slice(&k.c);
            r.known[i] = true;
        }
        if steps.len() > 1 {
            r.pending.push((start, steps.len()));
        }
        Ok(())
    }

    /// Rebuilds the LSTM state before every step of the streams added since
    /// the last call, by replaying the behaviour policy as the actor acted:
    /// `state[t + 1] = LSTM(features(obs[t]), state[t] * (1 - episode_start[t]))`
    /// under `behaviour(policy_version of step t)` in eval mode (batch norm
    /// on its running statistics), without gradients. Streams step together,
    /// one batched forward per time step and version, as the actor's batch.
    /// A state the wire carried replaces the replayed one; their largest
    /// difference is kept ([`Rollout::replay_error`]). Behaviour policies
    /// should act in float32, as actors do. A feed-forward rollout has
    /// nothing to replay.
    pub fn replay_states<'p>(&mut self, behaviour: &dyn Fn(u64) -> Option<&'p Policy>, device: Device) -> Result<()> {
        let Some(r) = self.recurrent.as_mut() else { return Ok(()) };
        let pending = std::mem::take(&mut r.pending);
        match self.replay(&pending, behaviour, device) {
            Ok(error) => {
                if let Some(r) = self.recurrent.as_mut() {
                    r.replay_error = r.replay_error.max(if error.is_nan() { f32::INFINITY } else { error });
                }
                Ok(())
            }
            Err(e) => {
                // Still to replay: the rollout must not train on partial states.
                if let Some(r) = self.recurrent.as_mut() {
                    r.pending = pending;
                }
                Err(e)
            }
        }
    }

    fn replay<'p>(
        &mut self,
        pending: &[(usize, usize)],
        behaviour: &dyn Fn(u64) -> Option<&'p Policy>,
        device: Device,
    ) -> Result<f32> {
        let Some(hidden) = self.recurrent.as_ref().map(|r| r.hidden) else { return Ok(0.0) };
        let longest = pending.iter().map(|&(_, n)| n).max().unwrap_or(0);
        let mut error = 0f32;
        for t in 0..longest.saturating_sub(1) {
            // Streams with a step t + 1 whose state step t makes, by version.
            let mut groups: std::collections::BTreeMap<u64, Vec<usize>> = std::collections::BTreeMap::new();
            let Some(r) = self.recurrent.as_ref() else { return Ok(error) };
            for &(start, n) in pending {
                if t + 1 < n {
                    groups.entry(r.versions[start + t]).or_default().push(start + t);
                }
            }
            for (version, idx) in groups {
                let policy = behaviour(version).ok_or_else(|| {
                    Error::Rollout(format!("no behaviour weights of version {version} to replay LSTM states with"))
                })?;
                let obs = self.minibatch(&idx, device, Kind::Float)?.obs;
                let Some(r) = self.recurrent.as_ref() else { return Ok(error) };
                let rows = |v: &[f32]| {
                    idx.iter().flat_map(|&i| v[i * hidden..(i + 1) * hidden].iter().copied()).collect::<Vec<_>>()
                };
                let state = LstmState::from_rows(&rows(&r.h), &rows(&r.c), hidden, device)
                    .map_err(|e| Error::Rollout(e.to_string()))?;
                let starts: Vec<f32> = idx.iter().map(|&i| f32::from(u8::from(r.episode_starts[i]))).collect();
                let starts = Tensor::from_slice(&starts).to_device(device);
                let n = idx.len() as i64;
                let (h, c) = tch::no_grad(|| {
                    let (_, next) = policy.forward_seq_t(&obs, n, &state, &starts, false);
                    next.to_rows()
                })
                .map_err(|e| Error::Rollout(e.to_string()))?;
                let Some(r) = self.recurrent.as_mut() else { return Ok(error) };
                for (j, &i) in idx.iter().enumerate() {
                    let (new_h, new_c) = (&h[j * hidden..(j + 1) * hidden], &c[j * hidden..(j + 1) * hidden]);
                    let next = (i + 1) * hidden..(i + 2) * hidden;
                    if r.known[i + 1] {
                        for (a, b) in new_h.iter().zip(&r.h[next.clone()]).chain(new_c.iter().zip(&r.c[next.clone()])) {
                            let d = (a - b).abs();
                            error = if d.is_nan() { f32::INFINITY } else { error.max(d) };
                        }
                    } else {
                        r.h[next.clone()].copy_from_slice(new_h);
                        r.c[next].copy_from_slice(new_c);
                    }
                }
            }
        }
        Ok(error)
    }

    /// The largest difference between a replayed LSTM state and the one the
    /// wire carried for the same step (0 when none was carried).
    pub fn replay_error(&self) -> f32 {
        self.recurrent.as_ref().map_or(0.0, |r| r.replay_error)
    }

    /// The LSTM states before every step (h and c, `lstm_hidden` floats per
    /// sample each), once replayed; `None` for a feed-forward rollout.
    pub fn lstm_states(&self) -> Option<(&[f32], &[f32])> {
        self.recurrent.as_ref().map(|r| (r.h.as_slice(), r.c.as_slice()))
    }

    fn add_steps(&mut self, steps: &[Step], last_value: f32, carry: &mut Carry, gamma: f32, lambda: f32) -> Result<()> {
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

    /// The sequence minibatch of samples `idx` (in this order), as
    /// sb3-contrib's `RecurrentRolloutBuffer._get_samples` builds it: a
    /// sequence starts at position 0, at every episode start and at every
    /// stream start; each is padded with zeros to the longest, row
    /// `seq * max_len + k`; the mask marks the real rows, and each sequence
    /// enters with the state stored at its first sample.
    pub fn sequence_minibatch(&self, idx: &[usize], device: Device, kind: Kind) -> Result<SeqMinibatch> {
        let Some(r) = &self.recurrent else {
            return Err(Error::Rollout("sequence minibatches need a recurrent network".into()));
        };
        if !r.pending.is_empty() {
            return Err(Error::Rollout("the rollout's LSTM states were not replayed".into()));
        }
        let h = r.hidden;
        let firsts: Vec<usize> =
            (0..idx.len()).filter(|&p| p == 0 || r.episode_starts[idx[p]] || r.stream_starts[idx[p]]).collect();
        let lens: Vec<usize> =
            firsts.iter().enumerate().map(|(j, &p)| firsts.get(j + 1).unwrap_or(&idx.len()) - p).collect();
        let max_len = lens.iter().copied().max().unwrap_or(0);
        // The padded row of every real sample.
        let rows: Vec<i64> = firsts
            .iter()
            .zip(&lens)
            .enumerate()
            .flat_map(|(j, (_, &len))| (0..len).map(move |k| (j * max_len + k) as i64))
            .collect();
        let padded = firsts.len() * max_len;
        let real = self.minibatch(idx, device, kind)?;
        let rows_t = Tensor::from_slice(&rows).to_device(device);
        let pad = |t: &Tensor| {
            let mut shape = t.size();
            shape[0] = padded as i64;
            Tensor::f_zeros(shape.as_slice(), (t.kind(), device)).and_then(|z| z.f_index_copy(0, &rows_t, t))
        };
        let mb = Minibatch {
            obs: pad(&real.obs)?,
            actions: pad(&real.actions)?,
            old_log_prob: pad(&real.old_log_prob)?,
            old_values: pad(&real.old_values)?,
            advantages: pad(&real.advantages)?,
            returns: pad(&real.returns)?,
        };
        let mut starts = vec![0f32; padded];
        let mut mask = vec![false; padded];
        for (&row, &i) in rows.iter().zip(idx) {
            starts[row as usize] = f32::from(u8::from(r.episode_starts[i]));
            mask[row as usize] = true;
        }
        let state_rows = |v: &[f32]| {
            firsts.iter().flat_map(|&p| v[idx[p] * h..(idx[p] + 1) * h].iter().copied()).collect::<Vec<_>>()
        };
        let state = LstmState::from_rows(&state_rows(&r.h), &state_rows(&r.c), h, device)
            .map_err(|e| Error::Rollout(e.to_string()))?;
        Ok(SeqMinibatch {
            mb,
            mask: Tensor::from_slice(&mask).to_device(device),
            n_seq: firsts.len() as i64,
            real: idx.len(),
            state,
            episode_starts: Tensor::from_slice(&starts).to_device(device),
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
        // Recurrent: the states (h and c) and three flags and a version per sample.
        let lstm = self.recurrent.as_ref().map_or(0, |r| (r.h.len() + r.c.len()) * 4 + r.known.len() * 11);
        let bytes = frames + self.obs_frames.len() * 4 + self.vectors.len() * 4 + scalars + lstm;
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

    /// Two streams stepped one env at a time, each step with its own
    /// version's weights (async: stream 0 moves to version 2 at step 4,
    /// stream 1 at step 7): the replay from the first states (and stream 1's
    /// carried chunk-start state) rebuilds every state stepping produced.
    #[test]
    fn replay_rebuilds_the_stepped_states_across_a_version_change() {
        use segdoom_policy::SplitMix64;
        let spec = NetworkSpec::mlp(4, 2).with_lstm(8);
        let policies =
            [Policy::new(spec.clone(), Device::Cpu, 1).unwrap(), Policy::new(spec.clone(), Device::Cpu, 2).unwrap()];
        let mut rng = SplitMix64(9);
        let mut unit = move || (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
        let switch = [4usize, 7];
        let mut streams: Vec<Vec<Step>> = Vec::new();
        let mut stepped: Vec<Vec<(Vec<f32>, Vec<f32>)>> = Vec::new();
        for (e, &at) in switch.iter().enumerate() {
            let (mut h, mut c): (Vec<f32>, Vec<f32>) =
                ((0..8).map(|_| unit()).collect(), (0..8).map(|_| unit()).collect());
            let (mut steps, mut states) = (Vec::new(), Vec::new());
            for t in 0..10 {
                let s = Step {
                    vector_obs: (0..4).map(|_| unit() * 2.0).collect(),
                    episode_start: t == 5 && e == 0,
                    policy_version: if t < at { 1 } else { 2 },
                    ..Step::default()
                };
                states.push((h.clone(), c.clone()));
                let p = &policies[(s.policy_version - 1) as usize];
                let obs = Tensor::from_slice(&s.vector_obs).view([1, 4]);
                let state = LstmState::from_rows(&h, &c, 8, Device::Cpu).unwrap();
                let starts = Tensor::from_slice(&[f32::from(u8::from(s.episode_start))]);
                let (_, next) = tch::no_grad(|| p.forward_seq_t(&obs, 1, &state, &starts, false));
                (h, c) = next.to_rows().unwrap();
                steps.push(s);
            }
            streams.push(steps);
            stepped.push(states);
        }
        let behaviour = |v: u64| policies.get((v as usize).wrapping_sub(1));
        let known = |e: usize, at: &[usize]| -> Vec<KnownState> {
            at.iter().map(|&t| KnownState { at: t, h: stepped[e][t].0.clone(), c: stepped[e][t].1.clone() }).collect()
        };
        let build = |k1: Vec<KnownState>| {
            let mut r = Rollout::new(spec.clone());
            r.add_recurrent_stream(&streams[0], 0.0, &mut Carry::default(), 0.99, 0.95, &known(0, &[0])).unwrap();
            r.add_recurrent_stream(&streams[1], 0.0, &mut Carry::default(), 0.99, 0.95, &k1).unwrap();
            r
        };
        let mut r = build(known(1, &[0, 6]));
        assert!(r.sequence_minibatch(&[0, 1], Device::Cpu, Kind::Float).is_err(), "states not replayed yet");
        r.replay_states(&behaviour, Device::Cpu).unwrap();
        let (h, c) = r.lstm_states().unwrap();
        let mut worst = 0f32;
        for (i, (sh, sc)) in stepped.iter().flatten().enumerate() {
            for (a, b) in h[i * 8..(i + 1) * 8].iter().zip(sh).chain(c[i * 8..(i + 1) * 8].iter().zip(sc)) {
                worst = worst.max((a - b).abs());
            }
        }
        assert!(worst <= 1e-6, "replayed states differ from stepped ones by {worst}");
        assert!(r.replay_error() <= 1e-6, "{}", r.replay_error());
        // The version change matters: replaying with version 1 throughout differs.
        let mut one = build(known(1, &[0]));
        one.replay_states(&|_| policies.first(), Device::Cpu).unwrap();
        let h1 = one.lstm_states().unwrap().0;
        assert!(h1.iter().zip(h).any(|(a, b)| (a - b).abs() > 1e-4));
        // A wrong carried state replaces the replayed one and is reported.
        let mut wrong = known(1, &[0, 6]);
        wrong[1].h[0] += 0.5;
        let mut w = build(wrong);
        w.replay_states(&behaviour, Device::Cpu).unwrap();
        assert!((w.replay_error() - 0.5).abs() < 1e-5, "{}", w.replay_error());
        assert_eq!(w.lstm_states().unwrap().0[16 * 8], stepped[1][6].0[0] + 0.5);
        // A version without weights fails the replay; the rollout stays unreplayed.
        let mut missing = build(known(1, &[0]));
        assert!(missing.replay_states(&|v| (v == 1).then(|| &policies[0]), Device::Cpu).is_err());
        assert!(missing.sequence_minibatch(&[0, 1], Device::Cpu, Kind::Float).is_err());
        // Sequences: samples 3..=12 cut at stream 0's episode start (5) and stream 1's start (10).
        let smb = r.sequence_minibatch(&(3..13).collect::<Vec<_>>(), Device::Cpu, Kind::Float).unwrap();
        assert_eq!((smb.n_seq, smb.real), (3, 10));
        let mask: Vec<bool> = Vec::try_from(&smb.mask).unwrap();
        assert_eq!(mask, [[true; 2].as_slice(), &[false; 3], &[true; 5], &[true; 3], &[false; 2]].concat());
        let first_h: Vec<f32> = Vec::try_from(smb.state.h.get(2)).unwrap();
        assert_eq!(first_h, stepped[1][0].0, "a sequence enters with its first sample's state");
        // A feed-forward rollout takes no LSTM states.
        let ff = NetworkSpec::mlp(4, 2);
        assert!(
            Rollout::new(ff)
                .add_recurrent_stream(&streams[0], 0.0, &mut Carry::default(), 0.99, 0.95, &known(0, &[0]))
                .is_err()
        );
    }
}
