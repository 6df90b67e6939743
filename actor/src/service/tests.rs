use super::*;

/// The bytes a recurrent run's LSTM state adds to the wire: per env
/// and chunk, h and c as packed floats. Prints bytes per step for a
/// CartPole chunk (cartpole-novel: 8 envs x 32 steps, 2 values) and a
/// thesis-sized SS chunk (rppo-ss: 4 envs x 256 steps; the frame a
/// stand-in of a typical ~330 B SS step's size).
#[test]
fn lstm_state_wire_bytes() {
    use segdoom_proto::v1::{Codec, EncodedFrame};
    let chunk = |envs: u32, steps: usize, step: &Step, hidden: usize| RolloutChunk {
        actor_id: "actor-host-1a2b".into(),
        run_id: "rppo-ss".into(),
        sequence: 1234,
        policy_version: 77,
        envs: (0..envs)
            .map(|i| EnvSteps {
                env_index: i,
                steps: vec![step.clone(); steps],
                last_value: 0.3,
                last_frames: step.frames.clone(),
                last_vector_obs: step.vector_obs.clone(),
                lstm_hidden: vec![0.123; hidden],
                lstm_cell: vec![-0.456; hidden],
            })
            .collect(),
        rollout_end: false,
        epoch: 1,
    };
    let base = Step {
        action: 3,
        reward: 0.01,
        log_prob: -1.9,
        value: 0.42,
        policy_version: 77,
        bootstrap_value: 0.0,
        ..Step::default()
    };
    let cartpole = Step { vector_obs: vec![0.02, -0.03], action: 1, ..base.clone() };
    let frame = EncodedFrame {
        codec: Codec::default() as i32,
        height: 144,
        width: 256,
        channels: 1,
        num_classes: 9,
        data: vec![7u8; 260].into(),
    };
    let ss = Step { frames: vec![frame], game_variables: Some(GameVariables::default()), ..base };
    for (name, envs, steps, step) in [("cartpole-novel", 8, 32, &cartpole), ("rppo-ss", 4, 256, &ss)] {
        let n = f64::from(envs) * steps as f64;
        let without = chunk(envs, steps, step, 0).encoded_len() as f64;
        let with = chunk(envs, steps, step, 64).encoded_len() as f64;
        // Two packed fields of 64 floats: tag, 2-byte length, 256 bytes.
        assert_eq!(with - without, f64::from(envs) * 2.0 * (1.0 + 2.0 + 256.0), "{name}");
        println!(
            "{name}: {envs} envs x {steps} steps, LSTM 64: {:.1} B/step without the state, {:.1} with \
             (+{:.2} B/step, +{:.2}%)",
            without / n,
            with / n,
            (with - without) / n,
            100.0 * (with - without) / without
        );
    }
}
