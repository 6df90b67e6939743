use super::*;
use pyo3::types::PyDict;

/// The thesis network of `representation` (SS(4) for `SsStack`), seeded.
fn thesis(representation: Representation, seed: u64) -> Policy {
    Policy::new(NetworkSpec::thesis(representation, 4), Device::Cpu, seed).unwrap()
}

/// `policy`'s tensors as `policy.pth` would give them, float32 values.
fn entries(policy: &Policy) -> Vec<Entry> {
    let mut vars: Vec<(String, Tensor)> = policy.var_store().variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars.into_iter()
        .map(|(name, t)| {
            let values = Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
            let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            (name, "float32".into(), t.size(), bytes)
        })
        .collect()
}

fn archive(tensors: Vec<Entry>) -> Archive {
    Archive { data: None, version: None, tensors }
}

fn shapes(tensors: &[Entry]) -> HashMap<&str, &[i64]> {
    tensors.iter().map(|t| (t.0.as_str(), t.2.as_slice())).collect()
}

fn refused<T: std::fmt::Debug>(r: Result<T>) -> String {
    let e = r.unwrap_err();
    let mut said = e.to_string();
    let mut source = std::error::Error::source(&e);
    while let Some(s) = source {
        said = format!("{said}: {s}");
        source = s.source();
    }
    said
}

#[test]
fn the_spec_comes_from_the_shapes() {
    for (representation, width) in [(Representation::Ss, 64), (Representation::Rgb, 64), (Representation::SsStack, 128)]
    {
        let tensors = entries(&thesis(representation, 1));
        let spec = infer_spec(&shapes(&tensors), None, None).unwrap();
        assert_eq!(spec, NetworkSpec::thesis(representation, 4), "{representation:?}");
        assert_eq!(spec.head_width, width);
    }
    // Four channels with 64-wide heads are RGB+SS.
    let tensors = entries(&thesis(Representation::RgbSs, 1));
    assert_eq!(infer_spec(&shapes(&tensors), None, None).unwrap().representation, Representation::RgbSs);
    assert_eq!(
        infer_spec(&shapes(&tensors), None, Some(Representation::SsStack)).unwrap(),
        NetworkSpec { head_width: 64, ..NetworkSpec::thesis(Representation::SsStack, 4) }
    );
}

#[test]
fn the_frame_comes_from_the_observation_space() {
    let tensors =
        entries(&Policy::new(NetworkSpec::thesis(Representation::Ss, 1).with_frame(72, 128), Device::Cpu, 0).unwrap());
    let data = serde_json::json!({"observation_space": {"_shape": [1, "72", 128]}, "action_space": {"n": 18}});
    let spec = infer_spec(&shapes(&tensors), Some(&data), None).unwrap();
    assert_eq!((spec.height, spec.width), (72, 128));
    // Without it, only the thesis frame's feature count is understood.
    assert!(refused(infer_spec(&shapes(&tensors), None, None)).contains("does not say the frame size"));
    let actions = serde_json::json!({"observation_space": {"_shape": [1, 72, 128]}, "action_space": {"n": 7}});
    assert!(refused(infer_spec(&shapes(&tensors), Some(&actions), None)).contains("has 7 actions"));
    let last = serde_json::json!({"observation_space": {"_shape": [72, 128, 1]}});
    assert!(refused(infer_spec(&shapes(&tensors), Some(&last), None)).contains("channels first"));
}

#[test]
fn other_networks_are_refused_with_why() {
    let tensors = entries(&thesis(Representation::Ss, 1));
    let said = refused(infer_spec(&shapes(&tensors), None, Some(Representation::Rgb)));
    assert!(said.contains("--representation rgb takes 3") && said.contains("first convolution takes 1"), "{said}");

    let mut nature = shapes(&tensors);
    nature.insert("features_extractor.cnn.0.weight", &[32, 1, 8, 8]);
    assert!(refused(infer_spec(&nature, None, None)).contains("NatureCNN"));

    let dqn: HashMap<&str, &[i64]> = [("q_net.q_net.0.weight", &[64i64, 4][..])].into();
    assert!(refused(infer_spec(&dqn, None, None)).contains("not a PPO policy"));
    let mlp: HashMap<&str, &[i64]> = [("mlp_extractor.policy_net.0.weight", &[64i64, 4][..])].into();
    assert!(refused(infer_spec(&mlp, None, None)).contains("MlpPolicy"));
    let rppo: HashMap<&str, &[i64]> = [("lstm_actor.weight_ih_l0", &[256i64, 128][..])].into();
    assert!(refused(infer_spec(&rppo, None, None)).contains("recurrent policy"));
}

#[test]
fn inputs_and_activation_are_checked() {
    assert!(check_inputs_and_activation(None).is_ok());
    let thesis = serde_json::json!({
        "policy_kwargs": {"normalize_images": true, "activation_fn": "<class 'torch.nn.modules.activation.Tanh'>"},
        "observation_space": {"dtype": "uint8"},
    });
    assert!(check_inputs_and_activation(Some(&thesis)).is_ok());
    for (data, why) in [
        (serde_json::json!({"policy_kwargs": {"normalize_images": false}}), "normalize_images=False"),
        (serde_json::json!({"observation_space": {"dtype": "float32"}}), "the observation space is float32"),
        (serde_json::json!({"policy_kwargs": {"activation_fn": "ReLU"}}), "the heads use ReLU"),
    ] {
        assert!(refused(check_inputs_and_activation(Some(&data))).contains(why), "{data}");
    }
}

#[test]
fn fill_copies_every_tensor_and_checks_the_rest() {
    let trained = thesis(Representation::Ss, 1);
    let mut tensors = entries(&trained);
    // SB3 lists a shared extractor three times.
    let copies: Vec<Entry> = tensors
        .iter()
        .filter(|t| t.0.starts_with("features_extractor."))
        .flat_map(|t| ["pi_", "vf_"].map(|p| (format!("{p}{}", t.0), t.1.clone(), t.2.clone(), t.3.clone())))
        .collect();
    let extractor = copies.len();
    tensors.extend(copies);
    let fresh = thesis(Representation::Ss, 2);
    assert_eq!(fill(&fresh, &archive(tensors.clone())).unwrap(), extractor);
    let (a, b) = (trained.var_store().variables(), fresh.var_store().variables());
    assert!(a.iter().all(|(name, t)| t.equal(&b[name])), "every tensor copied");

    let mut separate = tensors.clone();
    let i = separate.iter().position(|t| t.0.starts_with("vf_features_extractor.")).unwrap();
    separate[i].3.iter_mut().for_each(|b| *b = b.wrapping_add(1));
    assert!(refused(fill(&fresh, &archive(separate))).contains("separate feature extractors"));

    let mut extra = tensors.clone();
    extra.push(("log_std".into(), "float32".into(), vec![1], 1f32.to_le_bytes().to_vec()));
    assert!(refused(fill(&fresh, &archive(extra))).contains("unexpected tensor log_std"));

    let missing: Vec<Entry> = tensors.iter().filter(|t| t.0 != "value_net.bias").cloned().collect();
    assert!(refused(fill(&fresh, &archive(missing))).contains("no value_net.bias in policy.pth"));

    let mut integer = tensors;
    let i = integer.iter().position(|t| t.0 == "value_net.bias").unwrap();
    integer[i] = ("value_net.bias".into(), "int64".into(), vec![1], Vec::new());
    assert!(refused(fill(&fresh, &archive(integer))).contains("is int64, not a floating-point tensor"));
}

/// Writes `tensors` as an SB3 zip: `policy.pth` by torch.save, `data` and
/// the version file.
fn write_zip(path: &Path, tensors: &[Entry], data: &serde_json::Value) {
    const WRITE: &str = r#"
import io, zipfile, torch
state = {name: torch.frombuffer(bytearray(values), dtype=torch.float32).reshape(shape).clone()
         for name, shape, values in TENSORS}
raw = io.BytesIO()
torch.save(state, raw)
with zipfile.ZipFile(PATH, "w") as z:
    z.writestr("policy.pth", raw.getvalue())
    z.writestr("data", DATA)
    z.writestr("_stable_baselines3_version", "2.9.2\n")
"#;
    let items: Vec<(String, Vec<i64>, Vec<u8>)> =
        tensors.iter().map(|t| (t.0.clone(), t.2.clone(), t.3.clone())).collect();
    segdoom_pyhost::with_python_serialized(|py| {
        let globals = PyDict::new(py);
        globals.set_item("PATH", path.to_string_lossy().as_ref())?;
        globals.set_item("DATA", data.to_string())?;
        let items: Vec<(String, Vec<i64>, Bound<'_, PyBytes>)> =
            items.iter().map(|(n, s, v)| (n.clone(), s.clone(), PyBytes::new(py, v))).collect();
        globals.set_item("TENSORS", items)?;
        py.run(&std::ffi::CString::new(WRITE)?, Some(&globals), None)
    })
    .unwrap();
}

#[test]
fn an_sb3_zip_becomes_a_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let trained = thesis(Representation::SsStack, 3);
    let zip = tmp.path().join("ss4.zip");
    let data = serde_json::json!({
        "num_timesteps": 16, "_n_updates": "2",
        "observation_space": {"_shape": [4, 144, 256], "dtype": "uint8"}, "action_space": {"n": 18},
    });
    write_zip(&zip, &entries(&trained), &data);
    let agent = read(&zip, None).unwrap();
    assert_eq!(agent.policy.spec(), trained.spec());
    assert_eq!((agent.steps, agent.updates, agent.shared), (16, 2, 0));
    assert_eq!(agent.version.as_deref(), Some("2.9.2"));

    let run = tmp.path().join("run");
    agent.save(&run, "c".into(), 3e-4, false).unwrap();
    let (policy, _, state) = checkpoint::load(&run, Device::Cpu).unwrap();
    assert_eq!((state.version, state.steps, state.updates, state.config.as_str()), (1, 16, 2, "c"));
    let (a, b) = (trained.var_store().variables(), policy.var_store().variables());
    assert!(a.iter().all(|(name, t)| t.equal(&b[name])), "the weights are SB3's");

    // --force replaces every checkpoint place, not just checkpoint/.
    let stale = run.join("checkpoint.prev");
    std::fs::create_dir_all(&stale).unwrap();
    agent.save(&run, "d".into(), 3e-4, true).unwrap();
    assert_eq!(checkpoint::load(&run, Device::Cpu).unwrap().2.config, "d");
    assert!(!stale.exists());
}

#[test]
fn what_is_not_an_sb3_zip_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("missing.zip");
    assert!(refused(read(&missing, None)).contains("is not a file"));
    let junk = tmp.path().join("junk.zip");
    std::fs::write(&junk, b"PK but not really").unwrap();
    assert!(refused(read(&junk, None)).contains("not a zip archive"));
}
