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
        // Randomise every tensor: fresh biases are 0 and batch norms the
        // identity, which would hide a dropped bias or affine term.
        tch::no_grad(|| {
            for (name, mut v) in policy.var_store().variables() {
                let noise = Tensor::randn(v.size(), (Kind::Float, Device::Cpu));
                if name.ends_with("running_var") {
                    v.copy_(&(Tensor::rand(v.size(), (Kind::Float, Device::Cpu)) + 0.5));
                } else if name.ends_with("weight") && v.dim() == 1 {
                    v.copy_(&(noise * 0.1 + 1.0));
                } else {
                    v.copy_(&(&v + noise * 0.05));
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
        let w = dir.path().join(format!("w{i}.safetensors"));
        policy.save(&w).expect("save");
        // Eval first, then train (which also updates the running statistics),
        // in the same order as the Python side.
        let out = policy.forward_t(&obs, false);
        let train = policy.forward_t(&obs, true);
        let input = dir.path().join(format!("in{i}.safetensors"));
        save_tensor(&input, "obs", &obs);
        let output = dir.path().join(format!("out{i}.safetensors"));
        let torch_weights = dir.path().join(format!("torch{i}.safetensors"));
        cases.push(serde_json::json!({"weights": w, "input": input, "output": output, "torch_weights": torch_weights}));
        expected.push((spec, obs, out, train, output, torch_weights));
    }
    let cases_path = dir.path().join("cases.json");
    std::fs::write(&cases_path, serde_json::to_vec(&cases).expect("json")).expect("write cases");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../python/checks/policy_torch.py");
    let run = Command::new(env!("SEGDOOM_PYTHON_EXE")).arg(&script).arg(&cases_path).output().expect("run python");
    assert!(run.status.success(), "python failed: {}", String::from_utf8_lossy(&run.stderr));
    // Relative to the outputs' scale: the action head's gain of 0.01 makes
    // logits small, so an absolute tolerance would hide real differences.
    let rel = |a: &Tensor, b: &Tensor| {
        f64::try_from((a - b).abs().max()).expect("scalar") / f64::try_from(b.abs().max()).expect("scalar").max(1e-12)
    };
    for (spec, obs, out, train, path, torch_weights) in expected {
        let got: std::collections::HashMap<String, Tensor> =
            Tensor::read_safetensors(&path).expect("read output").into_iter().collect();
        let r = spec.representation;
        for (what, ours, theirs) in [
            ("eval logits", &out.logits, &got["logits"]),
            ("eval values", &out.values, &got["values"]),
            ("train logits", &train.logits, &got["train_logits"]),
            ("train values", &train.values, &got["train_values"]),
        ] {
            let d = rel(ours, theirs);
            assert!(d < 1e-4, "{r:?} {what}: relative difference {d:e}");
        }
        // A file PyTorch wrote (with num_batches_tracked) loads into segdoom
        // and computes what PyTorch computed.
        let loaded = Policy::load(&torch_weights, Device::Cpu).expect("load PyTorch's file");
        let o = loaded.forward_t(&obs, false);
        let (dl, dv) = (rel(&o.logits, &got["torch_logits"]), rel(&o.values, &got["torch_values"]));
        assert!(dl < 1e-4 && dv < 1e-4, "{r:?} PyTorch-written weights: logits {dl:e}, values {dv:e}");
    }
}
