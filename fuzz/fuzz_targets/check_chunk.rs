//! A whole `RolloutChunk` off the bus through the learner's validator
//! (`segdoom_codec::check`, no tch): a chunk or a rejection, never a panic,
//! and what it accepts holds what the run allows. The first byte picks the
//! network's representation, so every frame layout is reached.
#![no_main]

use libfuzzer_sys::fuzz_target;
use segdoom_codec::check::{Limits, check_chunk};
use segdoom_proto::v1::{NetworkSpec, Representation};

fuzz_target!(|input: &[u8]| {
    let Some((&pick, bytes)) = input.split_first() else { return };
    let representation = [
        Representation::Rgb,
        Representation::Ss,
        Representation::RgbSs,
        Representation::SsStack,
        Representation::Vector,
    ][usize::from(pick) % 5];
    let limits = Limits {
        run: "r".into(),
        spec: NetworkSpec {
            representation: representation as i32,
            height: 12,
            width: 16,
            stack: 4,
            num_actions: 18,
            obs_dim: 4,
            ..NetworkSpec::default()
        },
        max_classes: 13,
        max_envs: 8,
        max_steps: 256,
        max_bytes: 1 << 20,
    };
    let Ok(chunk) = check_chunk(bytes, "a", &limits, &mut Vec::new()) else { return };
    assert_eq!((chunk.run_id.as_str(), chunk.actor_id.as_str()), ("r", "a"));
    for env in &chunk.envs {
        assert!(env.env_index < limits.max_envs && env.last_value.is_finite());
        for s in &env.steps {
            assert!(s.action < 18 && s.reward.is_finite() && s.value.is_finite() && s.log_prob <= 0.0);
        }
    }
});
