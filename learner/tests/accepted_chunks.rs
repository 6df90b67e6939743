//! What the chunk validator accepts trains: random chunks, valid and with
//! fields broken at random (frames of other shapes, kinds, codecs and class
//! counts, cut data, out-of-range actions, non-finite numbers), go through
//! `check_chunk`; every accepted one goes on through the rollout buffer and a
//! minibatch decode and a PPO gradient step without an error or a
//! non-finite number, for every representation.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use proptest::prelude::*;
use prost::Message;
use segdoom_codec::check::{Limits, check_chunk};
use segdoom_codec::{ImageCodec, MaskCodec, MaskShape, encode_image, encode_mask};
use segdoom_learner::buffer::{Carry, Rollout};
use segdoom_learner::ppo::{self, PpoConfig, Stepped, trainable};
use segdoom_policy::obs::MAX_CLASSES;
use segdoom_policy::{NetworkSpec, Policy, Representation};
use segdoom_proto::v1::{EncodedFrame, EnvSteps, RolloutChunk, Step};
use segdoom_torchkit::adam::Adam;
use tch::{Device, Kind};

const H: u32 = 36;
const W: u32 = 40;

fn frame(mask: bool, damage: u8, seed: u8) -> EncodedFrame {
    let (h, w) = if damage == 1 { (H + 1, W) } else { (H, W) };
    let pixels = (h * w) as usize;
    let mut f = if mask {
        // More classes than the network encodes (segv1 holds at most 16).
        let (codec, classes) = if damage == 2 { (MaskCodec::Raw, 20) } else { (MaskCodec::Segv1, MAX_CLASSES) };
        let ids: Vec<u8> = (0..pixels).map(|p| ((p / 40 + usize::from(seed)) % classes as usize) as u8).collect();
        encode_mask(codec, &ids, MaskShape::new(h, w), classes).unwrap()
    } else {
        let px: Vec<u8> = (0..pixels * 3).map(|p| (p as u8) ^ seed).collect();
        encode_image(ImageCodec::Lz4Planar, &px, h, w, 3).unwrap()
    };
    match damage {
        3 => f.data.truncate(f.data.len() / 2),
        4 => f.codec = 99,
        5 => f.channels = 2,
        _ => {}
    }
    f
}

fn step(spec: &NetworkSpec, damage: u8, seed: u8, t: usize) -> Step {
    let layout: &[bool] = match spec.representation {
        Representation::Rgb => &[false],
        Representation::Ss | Representation::SsStack => &[true],
        Representation::RgbSs => &[false, true],
        Representation::Vector => &[],
    };
    let mut frames: Vec<EncodedFrame> =
        layout.iter().enumerate().map(|(i, &m)| frame(m, if i == 0 { damage } else { 0 }, seed)).collect();
    if damage == 6 {
        frames.reverse();
    }
    let mut s = Step {
        frames,
        vector_obs: if spec.representation == Representation::Vector {
            vec![0.5; spec.obs_dim as usize]
        } else {
            vec![]
        },
        action: if damage == 7 { spec.num_actions } else { u32::from(seed) % spec.num_actions },
        reward: if damage == 8 { f32::NAN } else { 0.1 },
        log_prob: if damage == 9 { f32::NEG_INFINITY } else { -1.0 },
        value: if damage == 10 { 1e30 } else { 0.0 },
        episode_start: t == 0,
        ..Step::default()
    };
    if damage == 11 {
        s.vector_obs.push(1.0);
    }
    s
}

fn spec_of(which: u8) -> NetworkSpec {
    match which % 5 {
        0 => NetworkSpec::thesis(Representation::Ss, 1).with_frame(H, W),
        1 => NetworkSpec::thesis(Representation::Rgb, 1).with_frame(H, W),
        2 => NetworkSpec::thesis(Representation::RgbSs, 1).with_frame(H, W),
        3 => NetworkSpec::thesis(Representation::SsStack, 4).with_frame(H, W),
        _ => NetworkSpec::mlp(4, 3),
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, .. ProptestConfig::default() })]

    #[test]
    fn accepted_chunks_train(
        which in any::<u8>(),
        // Damage 1..=13 to a step one time in six or so; 0 is none.
        damages in prop::collection::vec(((0u8..80).prop_map(|d| if d < 14 { d } else { 0 }), any::<u8>()), 1..6),
        envs in 1u32..3,
    ) {
        let spec = spec_of(which);
        let limits = Limits {
            run: "r".into(),
            spec: spec.to_wire(),
            max_classes: MAX_CLASSES,
            max_envs: 2,
            max_steps: 64,
            max_bytes: 64 << 20,
        };
        let env_steps: Vec<EnvSteps> = (0..envs)
            .map(|e| EnvSteps {
                // Environment index 2 is beyond max_envs.
                env_index: e + u32::from(damages[0].0 == 12),
                steps: damages.iter().enumerate().map(|(t, &(d, seed))| step(&spec, d, seed, t)).collect(),
                last_value: if damages[0].0 == 13 { f32::INFINITY } else { 0.3 },
                ..EnvSteps::default()
            })
            .collect();
        let chunk = RolloutChunk { actor_id: "a".into(), run_id: "r".into(), envs: env_steps, ..RolloutChunk::default() };
        let mut scratch = Vec::new();
        let Ok(accepted) = check_chunk(&chunk.encode_to_vec(), "a", &limits, &mut scratch) else {
            prop_assert!(damages.iter().any(|&(d, _)| d > 0), "an undamaged chunk was refused");
            return Ok(());
        };
        let mut rollout = Rollout::new(spec.clone());
        for e in &accepted.envs {
            rollout.add_stream(&e.steps, e.last_value, &mut Carry::default(), 0.99, 0.95).unwrap();
        }
        let all: Vec<usize> = (0..rollout.len()).collect();
        let mb = rollout.minibatch(&all, Device::Cpu, Kind::Float).unwrap();
        prop_assert_eq!(mb.obs.size()[0], rollout.len() as i64);
        // And a gradient step on it: actions index the logits, the loss and
        // the weights stay finite. (Batch norm needs two samples: the learner
        // skips updating on fewer.)
        if spec.representation != Representation::Vector && rollout.len() < 2 {
            return Ok(());
        }
        let policy = Policy::new(spec.clone(), Device::Cpu, 1).unwrap();
        let mut adam = Adam::new(1e-3);
        let stepped = ppo::step(&policy, &mut adam, &trainable(&policy), &mb, &PpoConfig::default(), 0.2).unwrap();
        prop_assert!(matches!(stepped, Stepped::Took(_)), "{:?}", stepped);
        prop_assert!(policy.is_finite());
    }
}
