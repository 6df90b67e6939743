//! `segmenter train --init FILE --replace-head`: a randomly initialised
//! 21-class torchvision `deeplabv3_mobilenet_v3_large` (COCO's class count,
//! random batch-norm statistics), exported by
//! python/segmenter/export_torchvision.py, starts a 13-class model with
//! every backbone and head weight carried over exactly and a fresh
//! classifier, which then trains; without --replace-head the file is refused
//! with an error that says what to do.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Command;

use segdoom_codec::{ImageCodec, MaskCodec, MaskShape, encode_image, encode_mask};
use segdoom_common::shutdown::Shutdown;
use segdoom_segmenter::data::{Dataset, Sample};
use segdoom_segmenter::model::{Backbone, CLASSIFIER, ModelSpec, Segmenter};
use segdoom_segmenter::train::{TrainOptions, train};
use tch::{Device, Tensor};

/// `n` 36x32 frames (rows 0-29 above the status bar) with striped masks of
/// classes 0-12.
fn dataset(n: u32) -> Dataset {
    let (h, w) = (36u32, 32u32);
    let samples = (0..n)
        .map(|i| {
            let mask: Vec<u8> = (0..h * w).map(|p| ((p % w + i) / 3 % 13) as u8).collect();
            let rgb: Vec<u8> = mask.iter().flat_map(|&c| [c * 19, 250 - c * 17, (c * 37 + i as u8) % 255]).collect();
            Sample {
                rgb: encode_image(ImageCodec::Lz4, &rgb, h, w, 3).unwrap(),
                ss: encode_mask(MaskCodec::DEFAULT, &mask, MaskShape::new(h, w), 13).unwrap(),
                episode: ("a".into(), 0, 0),
                step: i,
            }
        })
        .collect();
    Dataset::from_samples(samples).unwrap()
}

fn variables(m: &Segmenter) -> HashMap<String, Tensor> {
    m.var_store().variables()
}

#[test]
fn a_21_class_torchvision_export_starts_a_13_class_model() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("coco21.safetensors");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../python/segmenter/export_torchvision.py");
    let out = Command::new(env!("SEGDOOM_PYTHON_EXE"))
        .arg(&script)
        .arg(&weights)
        .args(["--arch", "mobilenet_v3_large", "--classes", "21", "--seed", "3"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let spec = ModelSpec::new(Backbone::MobilenetV3Large);

    // Strictly, the 21-class classifier does not fit: the error says so and what to do.
    let err = Segmenter::load(&weights, Some(spec.clone()), Device::Cpu).unwrap_err().to_string();
    eprintln!("without --replace-head: {err}");
    assert!(err.contains("21 classes") && err.contains("--replace-head"), "{err}");
    let options = TrainOptions { spec: spec.clone(), init: Some(weights.clone()), ..TrainOptions::default() };
    assert!(options.validate().is_ok());
    let no_init = TrainOptions { replace_head: true, init: None, ..options.clone() };
    assert!(no_init.validate().unwrap_err().to_string().contains("--init"));

    // Every tensor but the classifier is the file's, bit for bit.
    let file: HashMap<String, Tensor> = Tensor::read_safetensors(&weights).unwrap().into_iter().collect();
    tch::manual_seed(0);
    let model = Segmenter::load_replacing_head(&weights, Some(spec.clone()), 13, Device::Cpu).unwrap();
    assert_eq!(model.spec().classes, 13);
    let vars = variables(&model);
    let mut carried = 0;
    for (name, v) in &vars {
        if name.starts_with(CLASSIFIER) {
            continue;
        }
        assert!(v.equal(&file[name]), "{name} was not carried over exactly");
        carried += 1;
    }
    let in_file = file.keys().filter(|k| !k.starts_with(CLASSIFIER) && !k.ends_with("num_batches_tracked")).count();
    assert_eq!(carried, in_file, "every non-classifier tensor of the file is a variable of the model");
    assert_eq!(vars[&format!("{CLASSIFIER}weight")].size(), [13, 256, 1, 1]);
    assert_eq!(vars[&format!("{CLASSIFIER}bias")].size(), [13]);
    assert_eq!(file[&format!("{CLASSIFIER}weight")].size(), [21, 256, 1, 1]);
    let x = Tensor::randn([1, 3, 30, 32], (tch::Kind::Float, Device::Cpu));
    assert_eq!(model.logits(&x).size(), [1, 13, 30, 32]);

    // Training from it: the classifier (and the rest) learn, and the run's
    // model is a 13-class segdoom file that loads without a spec.
    let data = dataset(4);
    let out = dir.path().join("run");
    let options = TrainOptions {
        spec,
        init: Some(weights),
        replace_head: true,
        epochs: 1,
        batch: 2,
        lr: 1e-3,
        val_fraction: 0.0,
        ..TrainOptions::default()
    };
    let (_trigger, shutdown) = Shutdown::new();
    let report = train(&data, &out, &options, false, Device::Cpu, &shutdown, &mut |_| {}).unwrap();
    assert_eq!(report.steps, 2);
    let trained = Segmenter::load(&out.join("model.safetensors"), None, Device::Cpu).unwrap();
    assert_eq!(trained.spec().classes, 13);
    let after = variables(&trained);
    let moved = |name: &str| f64::try_from((&after[name] - &vars[name]).abs().max()).unwrap();
    let w = format!("{CLASSIFIER}weight");
    assert!(moved(&w) > 0.0, "the fresh classifier did not train");
    assert!(moved("backbone.1.block.0.0.weight") > 0.0, "the carried-over backbone did not train");
    eprintln!("classifier moved by up to {:e}", moved(&w));
}

/// A file with no classifier (not a DeepLabV3 file) cannot have its head replaced.
#[test]
fn replacing_needs_a_classifier() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.safetensors");
    Tensor::write_safetensors(&[("x", &Tensor::zeros([2], (tch::Kind::Float, Device::Cpu)))], &path).unwrap();
    let spec = ModelSpec::new(Backbone::Small);
    let err = Segmenter::load_replacing_head(&path, Some(spec.clone()), 13, Device::Cpu).unwrap_err().to_string();
    assert!(err.contains(CLASSIFIER) && err.contains("not a DeepLabV3 file"), "{err}");
    std::fs::write(&path, b"junk").unwrap();
    assert!(Segmenter::load_replacing_head(&path, Some(spec), 13, Device::Cpu).is_err());
}
