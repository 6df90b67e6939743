//! `segdoom import sb3`: PPO agents with the thesis network that
//! Stable-Baselines3 itself trained briefly and saved
//! (python/checks/sb3_import.py: SS, and SS(4) with its 128-wide heads)
//! become segdoom runs whose networks compute SB3's logits and values on
//! the same observations, whose config.toml builds the same network, and
//! which `segdoom eval --checkpoint RUN` plays. Zips that are not such an
//! agent are refused with errors that say why, and a pickle in policy.pth
//! never runs.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use segdoom_cluster::config::{Maps, Source, load_for};
use segdoom_policy::Representation;
use tch::{Device, Kind, Tensor};

mod common;
use common::{bin, maps, text};

fn import(zip: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    bin().args(["import", "sb3"]).arg(zip).arg("--out").arg(out).args(extra).output().unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    f64::try_from((a - b).abs().max()).unwrap()
}

/// Imports `name`.zip and compares the network with SB3's outputs.
fn check_case(dir: &Path, name: &str, representation: Representation, stack: u32, head_width: u32) -> PathBuf {
    let run = dir.join(format!("run-{name}"));
    let out = import(&dir.join(format!("{name}.zip")), &run, &["--maps-dir", maps().to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out));
    eprintln!("{}", String::from_utf8_lossy(&out.stdout));
    let (policy, _, state) = segdoom_learner::checkpoint::load(&run, Device::Cpu).unwrap();
    let spec = policy.spec();
    assert_eq!((spec.representation, spec.stack, spec.head_width), (representation, stack, head_width));
    assert_eq!((spec.height, spec.width, spec.num_actions, spec.features), (144, 256, 18, 128));
    assert_eq!(state.steps, 16, "SB3's num_timesteps");

    let sb3: HashMap<String, Tensor> =
        Tensor::read_safetensors(dir.join(format!("{name}.safetensors"))).unwrap().into_iter().collect();
    // SB3 divides uint8 images by 255; segdoom's input is the same frames / 255.
    let x = sb3["obs"].to_kind(Kind::Float) / 255.0;
    let ours = tch::no_grad(|| policy.forward_t(&x, false));
    let logits = max_diff(&ours.logits, &sb3["logits"]);
    let values = max_diff(&ours.values, &sb3["values"]);
    let log_probs = max_diff(&ours.logits.log_softmax(-1, Kind::Float), &sb3["log_probs"]);
    let sb3_values = max_diff(&ours.values, &sb3["sb3_values"]);
    eprintln!(
        "{name}: max |logit diff| {logits:e}, |log-prob diff| {log_probs:e}, |value diff| {values:e} / {sb3_values:e}"
    );
    // The comparison can fail: the outputs vary across observations.
    assert!(f64::try_from(sb3["values"].std(false)).unwrap() > 1e-4);
    assert!(f64::try_from(sb3["logits"].std(false)).unwrap() > 1e-4);
    for (what, d) in [("logits", logits), ("log-probs", log_probs), ("values", values), ("values", sb3_values)] {
        assert!(d < 1e-4, "{name}: max |{what} difference| {d}");
    }

    // config.toml builds exactly this network.
    let loaded = load_for(&Source::File(run.join("config.toml")), Some(&maps()), Maps::Needed, |_| {}).unwrap();
    assert_eq!(&loaded.config.actor.env.spec().unwrap(), spec);
    run
}

#[test]
fn sb3_agents_import_compute_the_same_and_play() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../python/checks/sb3_import.py");
    let out = Command::new(env!("SEGDOOM_PYTHON_EXE")).arg(&script).arg(dir).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));

    let ss = check_case(dir, "ss", Representation::Ss, 1, 64);
    check_case(dir, "ss4", Representation::SsStack, 4, 128);

    // The run plays: its own config.toml, episodes shortened to 350 tics.
    let mut config: toml::Table = toml::from_str(&std::fs::read_to_string(ss.join("config.toml")).unwrap()).unwrap();
    let game = config.get_mut("actor").and_then(|a| a.get_mut("env")).and_then(|e| e.get_mut("game"));
    game.and_then(toml::Value::as_table_mut).unwrap().insert("episode_timeout".into(), toml::Value::Integer(350));
    let short = dir.join("short.toml");
    std::fs::write(&short, toml::to_string(&config).unwrap()).unwrap();
    let played = bin()
        .args(["eval", "--checkpoint", ss.to_str().unwrap(), "--config", short.to_str().unwrap()])
        .args(["--maps-dir", maps().to_str().unwrap(), "--episodes", "1", "--envs", "1", "--json"])
        .output()
        .unwrap();
    assert!(played.status.success(), "{}", text(&played));
    let summary: serde_json::Value = serde_json::from_slice(&played.stdout).unwrap();
    assert_eq!(summary["episodes"], 1, "{summary}");

    // A second import into the same run is refused unless --force.
    let again = import(&dir.join("ss.zip"), &ss, &[]);
    assert!(!again.status.success() && text(&again).contains("--force"), "{}", text(&again));
    let forced = import(&dir.join("ss4.zip"), &ss, &["--force"]);
    assert!(forced.status.success(), "{}", text(&forced));
    let (replaced, _, _) = segdoom_learner::checkpoint::load(&ss, Device::Cpu).unwrap();
    assert_eq!(replaced.spec().representation, Representation::SsStack, "--force replaces the whole checkpoint");

    // What is not the thesis network, or not an SB3 model, is refused clearly.
    std::fs::write(dir.join("junk.zip"), b"PK but not really").unwrap();
    let refused = [
        ("nature.zip", vec![], "NatureCNN"),
        ("separate.zip", vec![], "separate feature extractors"),
        ("nopolicy.zip", vec![], "no policy.pth"),
        ("junk.zip", vec![], "not a zip archive"),
        ("pickle.zip", vec![], "weights_only=True refused it"),
        ("ss.zip", vec!["--representation", "rgb"], "first convolution takes 1"),
        ("missing.zip", vec![], "is not a file"),
    ];
    for (zip, extra, why) in refused {
        let out = import(&dir.join(zip), &dir.join(format!("bad-{zip}")), &extra);
        let said = text(&out);
        eprintln!("{zip}: {}", said.trim());
        assert!(!out.status.success() && said.contains(why), "{zip}: {said}");
        assert!(!said.contains("panicked"), "{zip}: {said}");
        assert!(segdoom_learner::checkpoint::latest(&dir.join(format!("bad-{zip}"))).is_err());
    }
    assert!(!dir.join("PICKLE_RAN").exists(), "the pickle in policy.pth ran");
}
