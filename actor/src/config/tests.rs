use super::*;
use segdoom_common::config::parse_toml;
use std::path::Path;

/// The engines keep their cores: libtorch gets the rest, at least one
/// thread, unless the config says otherwise.
#[test]
fn actors_leave_the_engines_their_cores() {
    let cores = std::thread::available_parallelism().unwrap().get() as u32;
    let with = |envs, torch_threads| ActorConfig { envs, torch_threads, ..ActorConfig::default() }.acting_threads();
    assert_eq!(with(64, None), 1);
    assert_eq!(with(1, None), (cores - 1).max(1));
    assert_eq!(with(64, Some(3)), 3);
    assert_eq!(with(2, Some(0)), 1);
    assert_eq!(ActorConfig::default().batch_wait_ms, 0.0, "act at once on what is ready");
    let int8 = |device: &str| ActorConfig {
        act_precision: ActPrecision::Int8,
        device: device.into(),
        ..ActorConfig::default()
    };
    assert!(int8("cpu").validate().is_ok());
    let err = int8("cuda").validate().unwrap_err().to_string();
    assert!(err.contains("act_precision") && err.contains("float32"), "{err}");
    let central = ActorConfig { inference: InferenceMode::Central, ..int8("cpu") };
    assert!(central.validate().unwrap_err().to_string().contains("local acting"));
    assert_eq!(ActorConfig::default().act_precision, ActPrecision::Float32, "as trained, unless asked");
}

#[test]
fn configs_parse_strictly_with_thesis_defaults() {
    let p = Path::new("actor.toml");
    let doom = parse_toml::<ActorConfig>(
        p,
        r#"
        run = "map1"
        envs = 2
        [env]
        kind = "doom"
        representation = "ss_stack"
        [env.game]
        map = "MAP01"
        [env.reward]
        thesis_compat = true
        "#,
    )
    .unwrap();
    let EnvConfig::Doom(d) = &doom.env else { panic!("doom") };
    assert_eq!(
        (d.representation, d.stack, d.game.frame_skip, d.game.bots),
        (segdoom_policy::Representation::SsStack, 4, 4, 8)
    );
    assert!(d.reward.thesis_compat);
    let gym = parse_toml::<ActorConfig>(p, "[env]\nkind = \"gym\"\nid = \"CartPole-v1\"").unwrap();
    assert_eq!(gym.lstm_hidden, 0, "feed-forward by default");
    let rppo = parse_toml::<ActorConfig>(p, "lstm_hidden = 64\n[env]\nkind = \"doom\"").unwrap();
    let spec = rppo.spec().unwrap();
    assert_eq!((spec.lstm_hidden, spec.obs_dim), (64, 0));
    assert_eq!(spec, rppo.env.spec().unwrap().with_lstm(64));
    assert!(matches!(gym.env, EnvConfig::Gym(ref g) if g.id == "CartPole-v1"));
    assert_eq!(ActorConfig::default().env, EnvConfig::Doom(crate::env::DoomEnvConfig::default()));
    for (bad, names) in [
        ("[env]\nkind = \"gym\"\nid = \"CartPole-v1\"\nobs_kye = \"x\"", "obs_kye"),
        ("[env]\nkind = \"doom\"\nrepresentaton = \"ss\"", "representaton"),
        ("[env]\nkind = \"quake\"", "quake"),
        ("envs = 0", "envs"),
        ("run = \"a/b\"", "a/b"),
        ("[env]\nkind = \"doom\"\nrepresentation = \"vector\"", "image observations"),
        ("[env]\nkind = \"doom\"\n[env.game]\nframe_skip = 0", "frame_skip"),
        ("[env.game]\nmap = \"MAP02\"", "missing field `kind`"),
        ("lstm_hidden = 5000", "lstm_hidden"),
    ] {
        let err = parse_toml::<ActorConfig>(p, bad).expect_err(bad).to_string();
        assert!(err.contains(names), "{bad:?}: {err}");
    }
}
