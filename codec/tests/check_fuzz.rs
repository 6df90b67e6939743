//! The chunk validator against arbitrary and damaged bytes: it returns a
//! chunk or a rejection, never panics, and what it accepts holds what the
//! run allows. (No libFuzzer here: proptest drives it; raise the cases with
//! `PROPTEST_CASES=100000 cargo test -p segdoom-codec --test check_fuzz`.)

#![allow(clippy::unwrap_used)]

use proptest::prelude::*;
use prost::Message;
use segdoom_codec::check::{Limits, check_chunk};
use segdoom_codec::{ImageCodec, MaskCodec, MaskShape, encode_image, encode_mask};
use segdoom_proto::v1::{self, EnvSteps, RolloutChunk, Step};

fn limits() -> Limits {
    Limits {
        run: "r".into(),
        spec: v1::NetworkSpec {
            representation: v1::Representation::RgbSs as i32,
            height: 6,
            width: 8,
            num_actions: 5,
            ..v1::NetworkSpec::default()
        },
        max_classes: 13,
        max_envs: 4,
        max_steps: 64,
        max_bytes: 1 << 20,
    }
}

/// A valid chunk of `envs` environments and `steps` steps each.
fn valid(envs: u32, steps: usize, seed: u8) -> RolloutChunk {
    let mask: Vec<u8> = (0..48).map(|p| ((p / 8 + usize::from(seed)) % 13) as u8).collect();
    let image: Vec<u8> = (0..144).map(|p| (p as u8).wrapping_mul(seed)).collect();
    let step = Step {
        frames: vec![
            encode_image(ImageCodec::Lz4Planar, &image, 6, 8, 3).unwrap(),
            encode_mask(MaskCodec::Segv1, &mask, MaskShape::new(6, 8), 13).unwrap(),
        ],
        action: u32::from(seed % 5),
        reward: 0.25,
        log_prob: -1.5,
        value: -0.5,
        ..Step::default()
    };
    RolloutChunk {
        actor_id: "a".into(),
        run_id: "r".into(),
        envs: (0..envs)
            .map(|e| EnvSteps { env_index: e, steps: vec![step.clone(); steps], ..EnvSteps::default() })
            .collect(),
        ..RolloutChunk::default()
    }
}

fn check_accepted(chunk: &RolloutChunk, l: &Limits) {
    assert_eq!(chunk.run_id, l.run);
    assert_eq!(chunk.actor_id, "a");
    assert!(chunk.envs.len() <= l.max_envs as usize);
    for e in &chunk.envs {
        assert!(e.env_index < l.max_envs && e.last_value.is_finite());
        for s in &e.steps {
            assert!(s.action < l.spec.num_actions);
            assert!(s.reward.is_finite() && s.value.is_finite() && s.log_prob <= 0.0);
            assert_eq!(s.frames.len(), 2);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, .. ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        let l = limits();
        if let Ok(c) = check_chunk(&bytes, "a", &l, &mut Vec::new()) {
            check_accepted(&c, &l);
        }
    }

    #[test]
    fn damaged_chunks_never_panic(
        envs in 1u32..4,
        steps in 1usize..4,
        seed in any::<u8>(),
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
        cut in any::<prop::sample::Index>(),
        truncate in any::<bool>(),
    ) {
        let l = limits();
        let mut bytes = valid(envs, steps, seed).encode_to_vec();
        for (at, b) in edits {
            let i = at.index(bytes.len());
            bytes[i] = b;
        }
        if truncate {
            bytes.truncate(cut.index(bytes.len() + 1));
        }
        if let Ok(c) = check_chunk(&bytes, "a", &l, &mut Vec::new()) {
            check_accepted(&c, &l);
        }
    }
}

#[test]
fn the_valid_chunks_pass() {
    let l = limits();
    for seed in 0..20 {
        let c = valid(3, 2, seed);
        assert_eq!(check_chunk(&c.encode_to_vec(), "a", &l, &mut Vec::new()).unwrap(), c);
    }
}
