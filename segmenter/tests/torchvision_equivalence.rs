//! segdoom's DeepLabV3 against torchvision's on the same weights and input:
//! a randomly initialised `deeplabv3_resnet50(weights=None,
//! weights_backbone=None, num_classes=13)` (random batch-norm statistics too)
//! is exported by python/segmenter/export_torchvision.py, loaded by name, and
//! must give the same eval-mode logits.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::PathBuf;
use std::process::Command;

use segdoom_segmenter::model::{Backbone, Segmenter};
use tch::{Device, Kind, Tensor};

#[test]
fn resnet50_logits_match_torchvision() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("x.safetensors");
    // One 120x256 frame, the rows the thesis segments (DESIGN.md section 5).
    let x = Tensor::randn([1, 3, 120, 256], (Kind::Float, Device::Cpu));
    Tensor::write_safetensors(&[("x", &x)], &input).unwrap();
    let weights = dir.path().join("w.safetensors");
    let logits = dir.path().join("logits.safetensors");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../python/segmenter/export_torchvision.py");
    let out = Command::new(env!("SEGDOOM_PYTHON_EXE"))
        .arg(&script)
        .arg(&weights)
        .args(["--arch", "resnet50", "--classes", "13", "--input"])
        .arg(&input)
        .arg("--logits")
        .arg(&logits)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let model = Segmenter::load(&weights, Backbone::Resnet50, 13, Device::Cpu).unwrap();
    let ours = model.logits(&x);
    let theirs = Tensor::read_safetensors(&logits).unwrap().remove(0).1;
    assert_eq!(ours.size(), vec![1, 13, 120, 256]);
    // The comparison can fail: the logits vary, and an unloaded model's differ.
    assert!(f64::try_from(theirs.std(false)).unwrap() > 1e-3);
    let fresh = Segmenter::new(Backbone::Resnet50, 13, Device::Cpu).logits(&x);
    assert!(f64::try_from((&fresh - &theirs).abs().max()).unwrap() > 1e-2);
    let diff = f64::try_from((ours - theirs).abs().max()).unwrap();
    eprintln!("max |logit difference| {diff:e}");
    assert!(diff < 1e-3, "max |logit difference| {diff}");
}
