//! Gymnasium environments through the embedded interpreter.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use segdoom_actor::gym::GymEnv;

#[test]
fn cartpole_episodes_run_and_end() {
    let mut env = GymEnv::make("CartPole-v1").expect("CartPole-v1");
    assert_eq!((env.obs_dim(), env.num_actions()), (4, 2));
    let first = env.reset(Some(7)).expect("reset");
    assert_eq!(first.vector().len(), 4);
    assert_eq!(env.reset(Some(7)).expect("reset"), first, "seeded resets repeat");
    // Always pushing left ends an episode within a few dozen steps.
    let mut steps = 0;
    loop {
        let s = env.step(0).expect("step");
        steps += 1;
        assert_eq!(s.reward, 1.0);
        if s.terminated || s.truncated {
            assert!(s.terminated, "pole falls before the 500-step limit");
            break;
        }
        assert!(steps < 500);
    }
    assert!(steps > 5, "{steps}");
    assert!(env.step(2).is_err(), "action out of range");
}

#[test]
fn unsupported_spaces_and_ids_are_errors() {
    // Pendulum has a continuous (Box) action space.
    let err = GymEnv::make("Pendulum-v1").err().expect("continuous actions rejected");
    assert!(err.to_string().contains("not Discrete"), "{err}");
    let err = GymEnv::make("NoSuchEnv-v0").err().expect("unknown id");
    assert!(err.to_string().contains("NoSuchEnv"), "{err}");
}

#[test]
fn vizdoom_gymnasium_envs_give_rgb_screens() {
    use segdoom_actor::gym::{GymObs, ObsKind};
    let mut env = GymEnv::make("VizdoomBasic-v1").expect("VizdoomBasic-v1");
    assert_eq!(env.obs_kind(), ObsKind::Image { height: 240, width: 320 }, "the Dict's screen");
    assert_eq!(env.num_actions(), 4);
    let GymObs::Image(first) = env.reset(Some(1)).expect("reset") else { panic!("an image") };
    assert_eq!(first.len(), 240 * 320 * 3);
    assert!(first.iter().any(|&b| b != first[0]), "a rendered frame, not a blank one");
    let s = env.step(1).expect("step");
    assert!(matches!(s.obs, GymObs::Image(ref b) if b.len() == first.len()));
    let bad = segdoom_actor::gym::GymConfig {
        obs_key: Some("depth".into()),
        ..segdoom_actor::gym::GymConfig::new("VizdoomBasic-v1")
    };
    let err = GymEnv::from_config(&bad).err().expect("no such key");
    assert!(err.to_string().contains("obs_key"), "{err}");
}

#[test]
fn obs_indices_keep_the_listed_positions_and_bad_ones_are_config_errors() {
    use segdoom_actor::env::{EnvConfig, GymRunner};
    use segdoom_actor::gym::{GymConfig, ObsKind};
    let novel =
        GymConfig { obs_indices: Some(vec![0, 2]), max_episode_steps: Some(5), ..GymConfig::new("CartPole-v1") };
    let mut full = GymEnv::make("CartPole-v1").unwrap();
    let mut kept = GymEnv::from_config(&novel).unwrap();
    assert_eq!((kept.obs_kind(), kept.obs_dim()), (ObsKind::Vector(2), 2));
    let (a, b) = (full.reset(Some(3)).unwrap(), kept.reset(Some(3)).unwrap());
    assert_eq!(b.vector(), &[a.vector()[0], a.vector()[2]], "cart position and pole angle");
    let (a, b) = (full.step(1).unwrap(), kept.step(1).unwrap());
    assert_eq!(b.obs.vector(), &[a.obs.vector()[0], a.obs.vector()[2]]);
    // The network follows, and final observations are cut too.
    assert_eq!(EnvConfig::Gym(novel.clone()).spec().unwrap(), segdoom_policy::NetworkSpec::mlp(2, 2));
    let mut runner = GymRunner::start(&novel, 1).unwrap();
    assert_eq!(runner.reset().unwrap().vector.len(), 2);
    let mut finals = 0;
    for _ in 0..12 {
        let s = runner.step(0).unwrap();
        assert_eq!(s.next.vector.len(), 2);
        if let Some(f) = s.final_obs {
            assert_eq!(f.vector.len(), 2);
            finals += 1;
        }
    }
    assert!(finals > 0, "5-step episodes are truncated, with final observations");
    for (indices, says) in [
        (vec![0, 4], "has 4, but observations have 4 values (indices 0 to 3)"),
        (vec![], "empty"),
        (vec![1, 1], "twice"),
    ] {
        let bad = GymConfig { obs_indices: Some(indices), ..GymConfig::new("CartPole-v1") };
        let err = GymEnv::from_config(&bad).err().expect("a config error").to_string();
        assert!(err.contains(says) && err.contains("obs_indices"), "{err}");
    }
}
