//! segdoom's DeepLabV3 against torchvision's on the same weights and input:
//! a randomly initialised `deeplabv3_resnet50(weights=None,
//! weights_backbone=None, num_classes=13)` (random batch-norm statistics too),
//! and the same for `deeplabv3_mobilenet_v3_large`, is exported by
//! python/segmenter/export_torchvision.py, loaded by name, and must give the
//! same eval-mode logits.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::PathBuf;
use std::process::Command;

use segdoom_segmenter::model::{Backbone, ModelSpec, Segmenter};
use tch::{Device, Kind, Tensor};

#[test]
fn resnet50_logits_match_torchvision() {
    logits_match(Backbone::Resnet50);
}

#[test]
fn mobilenet_v3_large_logits_match_torchvision() {
    logits_match(Backbone::MobilenetV3Large);
}

fn logits_match(backbone: Backbone) {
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
        .args(["--arch", backbone.torchvision_name(), "--classes", "13", "--input"])
        .arg(&input)
        .arg("--logits")
        .arg(&logits)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // A torchvision export carries no segdoom spec: without one it is an error.
    let err = Segmenter::load(&weights, None, Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("--backbone"), "{err}");
    let model = Segmenter::load(&weights, Some(ModelSpec::new(backbone)), Device::Cpu).unwrap();
    let ours = model.logits(&x);
    let theirs = Tensor::read_safetensors(&logits).unwrap().remove(0).1;
    assert_eq!(ours.size(), vec![1, 13, 120, 256]);
    // The comparison can fail: the logits vary, and an unloaded model's differ.
    assert!(f64::try_from(theirs.std(false)).unwrap() > 1e-3);
    let fresh = Segmenter::new(ModelSpec::new(backbone), Device::Cpu).logits(&x);
    assert!(f64::try_from((&fresh - &theirs).abs().max()).unwrap() > 1e-2);
    let diff = f64::try_from((ours - theirs).abs().max()).unwrap();
    eprintln!("{backbone:?}: max |logit difference| {diff:e}");
    assert!(diff < 1e-3, "max |logit difference| {diff}");
}

/// A segdoom file carries its spec, so it loads without one and round-trips.
#[test]
fn saved_models_carry_their_spec() {
    let dir = tempfile::tempdir().unwrap();
    let spec = ModelSpec { input: Some([30, 64]), ..ModelSpec::new(Backbone::MobilenetV3Large) };
    let model = Segmenter::new(spec.clone(), Device::Cpu);
    let path = dir.path().join("m.safetensors");
    model.save(&path).unwrap();
    let back = Segmenter::load(&path, None, Device::Cpu).unwrap();
    assert_eq!(back.spec(), &spec);
    let rgb = Tensor::randint(256, [2, 144, 256, 3], (Kind::Uint8, Device::Cpu));
    let (a, b) = (model.predict(&rgb), back.predict(&rgb));
    assert_eq!(a.size(), vec![2, 144, 256]);
    assert!(a.equal(&b), "same weights, same masks");
    // The status bar (rows 120-143) is class 0, as in the ground truth.
    assert_eq!(i64::try_from(a.narrow(1, 120, 24).to_kind(Kind::Int64).abs().sum(Kind::Int64)).unwrap(), 0);
    assert!(i64::try_from(a.max().to_kind(Kind::Int64)).unwrap() < 13);
    // Junk is an error, not a panic.
    std::fs::write(&path, b"not safetensors").unwrap();
    assert!(Segmenter::load(&path, None, Device::Cpu).is_err());
}

/// bfloat16 inference computes the same function to bfloat16's precision,
/// keeps the mask contract, and is never saved.
#[test]
fn bf16_inference_tracks_float32() {
    let spec = ModelSpec { input: Some([30, 64]), ..ModelSpec::new(Backbone::MobilenetV3Large) };
    let full = Segmenter::new(spec, Device::Cpu);
    let mut low = Segmenter::from_bytes(&full.to_safetensors().unwrap(), None, Device::Cpu).unwrap();
    low.use_bf16();
    let rgb = Tensor::randint(256, [2, 144, 256, 3], (Kind::Uint8, Device::Cpu));
    let a = full.logits(&full.preprocess(&rgb));
    let b = low.logits(&low.preprocess(&rgb));
    assert_eq!(b.kind(), Kind::BFloat16, "the bf16 model computes in bfloat16");
    let diff = f64::try_from((&a - b.to_kind(Kind::Float)).abs().max()).unwrap();
    let range = f64::try_from(a.abs().max()).unwrap();
    assert!(diff > 0.0 && diff < 0.1 * range, "max |logit difference| {diff} against logits up to {range}");
    let masks = low.predict(&rgb);
    assert_eq!((masks.size(), masks.kind()), (vec![2, 144, 256], Kind::Uint8));
    assert!(i64::try_from(masks.max().to_kind(Kind::Int64)).unwrap() < 13);
    assert_eq!(i64::try_from(masks.narrow(1, 120, 24).to_kind(Kind::Int64).sum(Kind::Int64)).unwrap(), 0);
    assert!(low.to_safetensors().is_err(), "a converted model is not saved");
}
