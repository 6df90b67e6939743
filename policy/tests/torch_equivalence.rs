//! segdoom's policy network against an independently written PyTorch module
//! loading the same `.safetensors` file (`python/checks/policy_torch.py`).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

use segdoom_policy::{NetworkSpec, Policy, Representation};
use tch::{Device, Kind, Tensor};

fn save_tensor(path: &Path, name: &str, t: &Tensor) {
    Tensor::write_safetensors(&[(name, t)], path).expect("write input");
}

#[test]
fn pytorch_gets_the_same_logits_and_values() {
    let dir = tempfile::tempdir().expect("tempdir");
    let specs = [
        NetworkSpec::thesis(Representation::Rgb, 1),
        NetworkSpec::thesis(Representation::Ss, 1).with_frame(72, 128),
        NetworkSpec::thesis(Representation::RgbSs, 1).with_frame(60, 90),
        NetworkSpec::thesis(Representation::SsStack, 4).with_frame(48, 64),
        NetworkSpec::mlp(4, 2),
    ];
    let mut cases = Vec::new();
    let mut expected = Vec::new();
    for (i, spec) in specs.into_iter().enumerate() {
        let policy = Policy::new(spec.clone(), Device::Cpu, 100 + i as u64).expect("build");
        // Give the batch norms non-trivial running statistics, so eval mode is
        // actually exercised (fresh ones are 0 and 1).
        tch::no_grad(|| {
            for (name, mut v) in policy.var_store().variables() {
                if name.ends_with("running_mean") {
                    v.copy_(&(Tensor::randn(v.size(), (Kind::Float, Device::Cpu)) * 0.1));
                } else if name.ends_with("running_var") {
                    v.copy_(&(Tensor::rand(v.size(), (Kind::Float, Device::Cpu)) + 0.5));
                }
            }
        });
        let obs = match spec.representation {
            Representation::Vector => Tensor::randn([5, 4], (Kind::Float, Device::Cpu)),
            _ => Tensor::rand(
                [3, spec.channels() as i64, spec.height as i64, spec.width as i64],
                (Kind::Float, Device::Cpu),
            ),
        };
        policy.check_input(&obs).expect("input shape");
        let out = policy.forward_t(&obs, false);
        let w = dir.path().join(format!("w{i}.safetensors"));
        policy.save(&w).expect("save");
        let input = dir.path().join(format!("in{i}.safetensors"));
        save_tensor(&input, "obs", &obs);
        let output = dir.path().join(format!("out{i}.safetensors"));
        cases.push(serde_json::json!({"weights": w, "input": input, "output": output}));
        expected.push((spec, out, output));
    }
    let cases_path = dir.path().join("cases.json");
    std::fs::write(&cases_path, serde_json::to_vec(&cases).expect("json")).expect("write cases");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../python/checks/policy_torch.py");
    let run = Command::new(env!("SEGDOOM_PYTHON_EXE")).arg(&script).arg(&cases_path).output().expect("run python");
    assert!(run.status.success(), "python failed: {}", String::from_utf8_lossy(&run.stderr));
    for (spec, out, path) in expected {
        let got: std::collections::HashMap<String, Tensor> =
            Tensor::read_safetensors(&path).expect("read output").into_iter().collect();
        let (logits, values) = (&got["logits"], &got["values"]);
        // Relative to the outputs' scale: the action head's gain of 0.01 makes
        // logits small, so an absolute tolerance would hide real differences.
        let rel = |a: &Tensor, b: &Tensor| {
            f64::try_from((a - b).abs().max()).expect("scalar")
                / f64::try_from(b.abs().max()).expect("scalar").max(1e-12)
        };
        let (dl, dv) = (rel(logits, &out.logits), rel(values, &out.values));
        assert!(
            dl < 1e-4 && dv < 1e-4,
            "{:?}: logits differ by {dl:e}, values by {dv:e} (relative)",
            spec.representation
        );
    }
}
