//! Validation of `RolloutChunk`s from the bus, before anything trusts them.
//!
//! The learner accepts a chunk only if every field fits the run: the run id,
//! the actor id of the key it came on, the number of environments and steps,
//! every frame against the network's input (count, kind, size, class count,
//! and a full decode of its data), every vector, every action below the
//! network's action count, and every scalar finite and in range. A chunk that
//! passes cannot fail, poison or panic the buffer and minibatch decode after
//! it. This module needs no tch, so the fuzz test drives it fast.

use std::collections::BTreeSet;

use segdoom_proto::v1::{self, EncodedFrame, RolloutChunk, Step};

use crate::checked_frame_bytes;
use crate::frame::{FrameKind, decode_frame};

/// Why a message was refused. [`Reason::as_str`] names its counter in the
/// receiver's `ComponentStats` (`rejected_<reason>`), which `segdoom status`
/// shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Reason {
    /// Not a message of the expected type.
    Malformed,
    /// Above the run's byte limit for one message.
    TooLarge,
    /// Of another run.
    OtherRun,
    /// Its payload names another actor than its key.
    WrongActor,
    /// Too many environments, or one listed twice.
    Envs,
    /// Too many steps.
    Steps,
    /// A frame that does not fit the network's input, or does not decode.
    Frames,
    /// A vector observation (or a recurrent policy's LSTM state) of the
    /// wrong length.
    Vector,
    /// An action the network does not have.
    Action,
    /// A NaN, an infinity, or a number beyond the bounds of [`Limits`].
    NonFinite,
    /// Weights of another network or run, or a version or epoch the
    /// receiver refuses.
    Weights,
    /// From a role that is not live on the run (no liveliness token).
    NotLive,
}

impl Reason {
    /// Every reason, in counter order.
    pub const ALL: [Reason; 12] = [
        Self::Malformed,
        Self::TooLarge,
        Self::OtherRun,
        Self::WrongActor,
        Self::Envs,
        Self::Steps,
        Self::Frames,
        Self::Vector,
        Self::Action,
        Self::NonFinite,
        Self::Weights,
        Self::NotLive,
    ];

    /// The counter's name.
    pub const fn as_str(self) -> &'static str {
        match self {
            Self::Malformed => "malformed",
            Self::TooLarge => "too_large",
            Self::OtherRun => "other_run",
            Self::WrongActor => "wrong_actor",
            Self::Envs => "envs",
            Self::Steps => "steps",
            Self::Frames => "frames",
            Self::Vector => "vector",
            Self::Action => "action",
            Self::NonFinite => "non_finite",
            Self::Weights => "weights",
            Self::NotLive => "not_live",
        }
    }
}

/// A refused message: the reason it is counted under and what was wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejection {
    /// The counter.
    pub reason: Reason,
    /// For the log line.
    pub detail: String,
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.reason.as_str(), self.detail)
    }
}

fn reject<T>(reason: Reason, detail: impl Into<String>) -> Result<T, Rejection> {
    Err(Rejection { reason, detail: detail.into() })
}

/// Largest magnitude accepted for rewards, values and vector observations.
/// The thesis' rewards are within ±2 per step (DESIGN.md §4); a finite but
/// huge number (1e30) would overflow the squared value loss to infinity.
pub const MAX_SCALAR: f32 = 1e6;

/// Smallest behaviour log-probability accepted. The PPO ratio is
/// `exp(new - old)`: below -80 it overflows float32 for any action the new
/// policy still takes (e^88 is float32's limit), and a sampled action that
/// improbable does not occur.
pub const MIN_LOG_PROB: f32 = -80.0;

/// What one run's chunks may hold.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// The run id chunks must carry.
    pub run: String,
    /// The network's input and action count.
    pub spec: v1::NetworkSpec,
    /// Class count a mask may declare at most.
    pub max_classes: u32,
    /// Environments per chunk.
    pub max_envs: u32,
    /// Steps per chunk, over all its environments.
    pub max_steps: usize,
    /// Encoded bytes per chunk.
    pub max_bytes: usize,
}

/// The frames one step carries for `spec`, in channel order (`true`: a
/// mask). SS(k) steps carry only their newest mask; the learner rebuilds the
/// stack.
pub fn step_frames(spec: &v1::NetworkSpec) -> Result<&'static [bool], Rejection> {
    use v1::Representation as R;
    match R::try_from(spec.representation) {
        Ok(R::Rgb) => Ok(&[false]),
        Ok(R::Ss | R::SsStack) => Ok(&[true]),
        Ok(R::RgbSs) => Ok(&[false, true]),
        Ok(R::Vector) => Ok(&[]),
        _ => reject(Reason::Frames, format!("the run's network has representation {}", spec.representation)),
    }
}

/// The most bytes one step of `spec` can take on the wire: every frame
/// stored raw (what no codec exceeds by more than its small header), the
/// vector, and the scalars and game variables.
pub fn max_step_bytes(spec: &v1::NetworkSpec) -> usize {
    let pixels = spec.height as usize * spec.width as usize;
    let frames: usize = step_frames(spec).unwrap_or(&[]).iter().map(|&m| if m { pixels } else { 3 * pixels }).sum();
    // Worst codecs: RLE's three arrays take up to ~3 bytes a pixel for noise,
    // LZ4 of random bytes 1/255 over raw; 4x raw covers both with headers.
    4 * frames + 5 * spec.obs_dim as usize + 512
}

/// Decodes `bytes` as a `RolloutChunk` from actor `actor` (the id in the key
/// it came on) and checks it completely against `limits`. `scratch` is
/// reused between calls to decode frames into.
pub fn check_chunk(
    bytes: &[u8],
    actor: &str,
    limits: &Limits,
    scratch: &mut Vec<u8>,
) -> Result<RolloutChunk, Rejection> {
    check_chunk_bytes(segdoom_proto::Bytes::copy_from_slice(bytes), actor, limits, scratch)
}

/// [`check_chunk`] on a payload the chunk may keep: its frames' data are
/// slices of `bytes`, not copies (what the learner's queue hands over).
pub fn check_chunk_bytes(
    bytes: segdoom_proto::Bytes,
    actor: &str,
    limits: &Limits,
    scratch: &mut Vec<u8>,
) -> Result<RolloutChunk, Rejection> {
    if bytes.len() > limits.max_bytes {
        return reject(Reason::TooLarge, format!("{} bytes, the run takes at most {}", bytes.len(), limits.max_bytes));
    }
    let mut chunk = match segdoom_proto::decode_shared::<RolloutChunk>(bytes) {
        Ok(c) => c,
        Err(e) => return reject(Reason::Malformed, e.to_string()),
    };
    if chunk.run_id != limits.run {
        return reject(Reason::OtherRun, format!("run {:?}", chunk.run_id));
    }
    // The key is what access control vouches for; the payload may only agree.
    if !chunk.actor_id.is_empty() && chunk.actor_id != actor {
        return reject(Reason::WrongActor, format!("{:?} on the key of {actor:?}", chunk.actor_id));
    }
    chunk.actor_id = actor.to_string();
    if chunk.envs.len() > limits.max_envs as usize {
        return reject(Reason::Envs, format!("{} environments, at most {}", chunk.envs.len(), limits.max_envs));
    }
    let mut seen = BTreeSet::new();
    let mut steps = 0usize;
    let layout = step_frames(&limits.spec)?;
    for env in &chunk.envs {
        if env.env_index >= limits.max_envs || !seen.insert(env.env_index) {
            return reject(
                Reason::Envs,
                format!("environment {} (twice, or at most {})", env.env_index, limits.max_envs),
            );
        }
        steps += env.steps.len();
        if steps > limits.max_steps {
            return reject(Reason::Steps, format!("more than {} steps", limits.max_steps));
        }
        check_scalar("last_value", env.last_value)?;
        check_lstm_state(env, &limits.spec)?;
        for s in &env.steps {
            check_step(s, layout, limits, scratch)?;
        }
    }
    Ok(chunk)
}

/// A recurrent network's chunk carries each env's starting LSTM state, h and
/// c of `lstm_hidden` floats; a feed-forward network's carries none.
fn check_lstm_state(env: &v1::EnvSteps, spec: &v1::NetworkSpec) -> Result<(), Rejection> {
    let want = spec.lstm_hidden as usize;
    if env.lstm_hidden.len() != want || env.lstm_cell.len() != want {
        return reject(
            Reason::Vector,
            format!(
                "an LSTM state of {} and {} floats for environment {}, the network's is {want}",
                env.lstm_hidden.len(),
                env.lstm_cell.len(),
                env.env_index
            ),
        );
    }
    for &v in env.lstm_hidden.iter().chain(&env.lstm_cell) {
        check_scalar("LSTM state", v)?;
    }
    Ok(())
}

fn check_scalar(what: &str, v: f32) -> Result<(), Rejection> {
    if v.is_finite() && v.abs() <= MAX_SCALAR { Ok(()) } else { reject(Reason::NonFinite, format!("{what} {v}")) }
}

fn check_step(s: &Step, layout: &[bool], limits: &Limits, scratch: &mut Vec<u8>) -> Result<(), Rejection> {
    let spec = &limits.spec;
    if s.action >= spec.num_actions {
        return reject(Reason::Action, format!("action {} of {}", s.action, spec.num_actions));
    }
    for (what, v) in [("reward", s.reward), ("value", s.value), ("bootstrap_value", s.bootstrap_value)] {
        check_scalar(what, v)?;
    }
    if !(s.log_prob.is_finite() && (MIN_LOG_PROB..=0.0).contains(&s.log_prob)) {
        return reject(Reason::NonFinite, format!("log_prob {} outside [{MIN_LOG_PROB}, 0]", s.log_prob));
    }
    if layout.is_empty() {
        if s.vector_obs.len() != spec.obs_dim as usize || !s.frames.is_empty() {
            return reject(
                Reason::Vector,
                format!(
                    "{} values and {} frames, the network takes {}",
                    s.vector_obs.len(),
                    s.frames.len(),
                    spec.obs_dim
                ),
            );
        }
        for &v in &s.vector_obs {
            check_scalar("vector_obs", v)?;
        }
        return Ok(());
    }
    if s.frames.len() != layout.len() || !s.vector_obs.is_empty() {
        return reject(Reason::Frames, format!("{} frames where the network takes {}", s.frames.len(), layout.len()));
    }
    for (f, &mask) in s.frames.iter().zip(layout) {
        check_frame(f, mask, limits, scratch)?;
    }
    Ok(())
}

/// Checks one frame's header against the network and decodes its data.
pub fn check_frame(f: &EncodedFrame, mask: bool, limits: &Limits, scratch: &mut Vec<u8>) -> Result<(), Rejection> {
    let spec = &limits.spec;
    let bad = |detail: String| reject(Reason::Frames, detail);
    if (f.height, f.width) != (spec.height, spec.width) {
        return bad(format!("a {}x{} frame for a {}x{} network", f.height, f.width, spec.height, spec.width));
    }
    let kind = match FrameKind::of(f) {
        Ok(k) => k,
        Err(e) => return bad(e.to_string()),
    };
    match kind {
        FrameKind::Mask(_) if !mask => return bad("a mask where the network takes an image".into()),
        FrameKind::Image(_) if mask => return bad("an image where the network takes a mask".into()),
        FrameKind::Mask(_) if f.num_classes > limits.max_classes => {
            return bad(format!("a mask of {} classes, at most {}", f.num_classes, limits.max_classes));
        }
        FrameKind::Image(_) if f.channels != 3 => return bad(format!("an image of {} channels, not 3", f.channels)),
        _ => {}
    }
    let n = match checked_frame_bytes(f.height, f.width, f.channels) {
        Ok(n) => n,
        Err(e) => return bad(e.to_string()),
    };
    scratch.resize(n, 0);
    match decode_frame(f, &mut scratch[..n]) {
        Ok(_) => Ok(()),
        Err(e) => bad(format!("data: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ImageCodec, MaskCodec, MaskShape, encode_image, encode_mask};
    use prost::Message;
    use segdoom_proto::v1::EnvSteps;

    fn limits(representation: v1::Representation) -> Limits {
        Limits {
            run: "r".into(),
            spec: v1::NetworkSpec {
                representation: representation as i32,
                height: 4,
                width: 6,
                num_actions: 3,
                obs_dim: 2,
                ..v1::NetworkSpec::default()
            },
            max_classes: 13,
            max_envs: 2,
            max_steps: 8,
            max_bytes: 1 << 16,
        }
    }

    fn step(frames: Vec<EncodedFrame>) -> Step {
        Step { frames, action: 2, reward: 0.5, log_prob: -1.0, value: 0.1, ..Step::default() }
    }

    fn chunk(steps: Vec<Step>) -> RolloutChunk {
        RolloutChunk {
            actor_id: "a".into(),
            run_id: "r".into(),
            envs: vec![EnvSteps { env_index: 1, steps, ..EnvSteps::default() }],
            ..RolloutChunk::default()
        }
    }

    fn reason(c: &RolloutChunk, l: &Limits) -> Option<Reason> {
        check_chunk(&c.encode_to_vec(), "a", l, &mut Vec::new()).err().map(|r| r.reason)
    }

    #[test]
    fn every_field_is_checked_against_the_run() {
        let l = limits(v1::Representation::RgbSs);
        let mask = encode_mask(MaskCodec::Segv1, &[3; 24], MaskShape::new(4, 6), 13).unwrap();
        let image = encode_image(ImageCodec::Lz4Planar, &[9; 72], 4, 6, 3).unwrap();
        let good = chunk(vec![step(vec![image.clone(), mask.clone()])]);
        assert_eq!(reason(&good, &l), None);
        let accepted = check_chunk(&good.encode_to_vec(), "a", &l, &mut Vec::new()).unwrap();
        assert_eq!(accepted, good);

        let edit = |f: &dyn Fn(&mut RolloutChunk)| {
            let mut c = good.clone();
            f(&mut c);
            reason(&c, &l)
        };
        let step_edit = |f: &dyn Fn(&mut Step)| edit(&|c| f(&mut c.envs[0].steps[0]));
        assert_eq!(edit(&|c| c.run_id = "x".into()), Some(Reason::OtherRun));
        assert_eq!(edit(&|c| c.actor_id = "b".into()), Some(Reason::WrongActor));
        assert_eq!(edit(&|c| c.envs[0].env_index = 2), Some(Reason::Envs));
        assert_eq!(edit(&|c| c.envs.push(c.envs[0].clone())), Some(Reason::Envs), "an environment twice");
        assert_eq!(edit(&|c| c.envs[0].steps = vec![c.envs[0].steps[0].clone(); 9]), Some(Reason::Steps));
        assert_eq!(step_edit(&|s| s.action = 3), Some(Reason::Action));
        assert_eq!(step_edit(&|s| s.reward = f32::NAN), Some(Reason::NonFinite));
        assert_eq!(step_edit(&|s| s.value = 1e30), Some(Reason::NonFinite));
        assert_eq!(step_edit(&|s| s.log_prob = 0.5), Some(Reason::NonFinite));
        assert_eq!(edit(&|c| c.envs[0].last_value = f32::INFINITY), Some(Reason::NonFinite));
        assert_eq!(step_edit(&|s| s.frames.reverse()), Some(Reason::Frames), "kinds out of order");
        assert_eq!(step_edit(&|s| drop(s.frames.pop())), Some(Reason::Frames));
        assert_eq!(step_edit(&|s| s.frames[1].num_classes = 14), Some(Reason::Frames));
        assert_eq!(step_edit(&|s| s.frames[0].width = 7), Some(Reason::Frames));
        assert_eq!(step_edit(&|s| s.frames[1].data.truncate(2)), Some(Reason::Frames), "data decodes");
        assert_eq!(step_edit(&|s| s.vector_obs = vec![0.0]), Some(Reason::Frames));

        let big = Limits { max_bytes: 10, ..l.clone() };
        assert_eq!(reason(&good, &big), Some(Reason::TooLarge));
        assert_eq!(check_chunk(b"\xff\xff garbage", "a", &l, &mut Vec::new()).unwrap_err().reason, Reason::Malformed);
        // An empty actor id takes the key's.
        let mut anonymous = good.clone();
        anonymous.actor_id.clear();
        assert_eq!(check_chunk(&anonymous.encode_to_vec(), "a", &l, &mut Vec::new()).unwrap().actor_id, "a");
    }

    #[test]
    fn vectors_have_the_network_length_and_finite_values() {
        let l = limits(v1::Representation::Vector);
        let vector = |v: Vec<f32>| chunk(vec![Step { vector_obs: v, ..step(vec![]) }]);
        assert_eq!(reason(&vector(vec![0.5, -0.5]), &l), None);
        assert_eq!(reason(&vector(vec![0.5]), &l), Some(Reason::Vector));
        assert_eq!(reason(&vector(vec![0.5, f32::NAN]), &l), Some(Reason::NonFinite));
        assert!(max_step_bytes(&l.spec) >= 2 * 4);
        // A recurrent network's chunks carry each env's starting LSTM state
        // of the network's width; a feed-forward one's none.
        let good = vector(vec![0.5, -0.5]);
        let mut recurrent = l.clone();
        recurrent.spec.lstm_hidden = 3;
        assert_eq!(reason(&good, &recurrent), Some(Reason::Vector), "no state");
        let with_state = |h: Vec<f32>, c: Vec<f32>| {
            let mut g = good.clone();
            g.envs[0].lstm_hidden = h;
            g.envs[0].lstm_cell = c;
            g
        };
        assert_eq!(reason(&with_state(vec![0.1; 3], vec![-2.0; 3]), &recurrent), None);
        assert_eq!(reason(&with_state(vec![0.1; 3], vec![-2.0; 2]), &recurrent), Some(Reason::Vector));
        assert_eq!(reason(&with_state(vec![0.1, f32::NAN, 0.0], vec![0.0; 3]), &recurrent), Some(Reason::NonFinite));
        assert_eq!(
            reason(&with_state(vec![0.1; 3], vec![0.0; 3]), &l),
            Some(Reason::Vector),
            "a state the network lacks"
        );
        let rgb = limits(v1::Representation::Rgb).spec;
        assert!(max_step_bytes(&rgb) >= 3 * 24, "a raw RGB frame fits");
    }
}
