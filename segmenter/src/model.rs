//! DeepLabV3 (Chen et al. 2017, "Rethinking Atrous Convolution") in tch, laid
//! out exactly as torchvision's `deeplabv3_resnet50` / `deeplabv3_resnet101`
//! so their state dicts load by name: a ResNet backbone with layers 3 and 4
//! dilated (output stride 8), the ASPP head (rates 12, 24, 36 and an
//! image-pooling branch), a 3x3 conv and the class conv, upsampled bilinearly
//! to the input size. The light alternative is torchvision's
//! `deeplabv3_mobilenet_v3_large`: MobileNetV3-Large (Howard et al. 2019)
//! with its last stage dilated (output stride 16) under the same head.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::nn::{self, ConvConfig, ModuleT};
use tch::{Device, Kind, Tensor};

use crate::{Error, Result};

/// Which backbone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum Backbone {
    /// ResNet-50: blocks 3, 4, 6, 3.
    Resnet50,
    /// ResNet-101 (the thesis' backbone): blocks 3, 4, 23, 3.
    Resnet101,
    /// MobileNetV3-Large, the light alternative (the thesis found it too weak
    /// at its training budget; it is what runs in real time on a CPU).
    MobilenetV3Large,
    /// Not a torchvision model: five 3x3 convolutions, the last two dilated
    /// (output stride 8, 64 channels), under the same head, for CPU tests and quick
    /// experiments. MobileNetV3's output stride 16 leaves an 8x16 grid of
    /// logits for a 120x256 frame, which bounds Wall IoU near 0.91 (measured
    /// on Map 1 frames by pooling the ground truth to that grid), and
    /// training it on 2 cores takes ~5 s per batch of 32.
    Small,
}

impl Backbone {
    /// torchvision's builder name (`deeplabv3_<name>`).
    pub fn torchvision_name(self) -> &'static str {
        match self {
            Self::Resnet50 => "resnet50",
            Self::Resnet101 => "resnet101",
            Self::MobilenetV3Large => "mobilenet_v3_large",
            Self::Small => "small",
        }
    }

    /// The head's channels per ASPP branch by default (torchvision: 256).
    pub fn default_head_channels(self) -> u32 {
        if self == Self::Small { 64 } else { 256 }
    }
}

fn conv(p: nn::Path<'_>, i: i64, o: i64, k: i64, stride: i64, padding: i64, dilation: i64) -> nn::Conv2D {
    nn::conv2d(p, i, o, k, ConvConfig { stride, padding, dilation, bias: false, ..Default::default() })
}

fn bn(p: nn::Path<'_>, c: i64) -> nn::BatchNorm {
    // torchvision's BatchNorm2d: eps 1e-5, momentum 0.1.
    bn_with(p, c, 1e-5, 0.1)
}

fn bn_with(p: nn::Path<'_>, c: i64, eps: f64, momentum: f64) -> nn::BatchNorm {
    // Weight 1, bias 0 as PyTorch initialises them (tch's default draws the
    // weight uniformly, which slows training from scratch).
    let config = nn::BatchNormConfig {
        eps,
        momentum,
        ws_init: nn::Init::Const(1.0),
        bs_init: nn::Init::Const(0.0),
        ..Default::default()
    };
    nn::batch_norm2d(p, c, config)
}

#[derive(Debug)]
struct Bottleneck {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    conv2: nn::Conv2D,
    bn2: nn::BatchNorm,
    conv3: nn::Conv2D,
    bn3: nn::BatchNorm,
    downsample: Option<(nn::Conv2D, nn::BatchNorm)>,
}

impl Bottleneck {
    fn new(p: &nn::Path<'_>, inplanes: i64, planes: i64, stride: i64, dilation: i64, downsample: bool) -> Self {
        let out = planes * 4;
        Self {
            conv1: conv(p / "conv1", inplanes, planes, 1, 1, 0, 1),
            bn1: bn(p / "bn1", planes),
            // torchvision v1.5: the stride sits on the 3x3 conv.
            conv2: conv(p / "conv2", planes, planes, 3, stride, dilation, dilation),
            bn2: bn(p / "bn2", planes),
            conv3: conv(p / "conv3", planes, out, 1, 1, 0, 1),
            bn3: bn(p / "bn3", out),
            downsample: downsample.then(|| {
                (conv(p / "downsample" / "0", inplanes, out, 1, stride, 0, 1), bn(p / "downsample" / "1", out))
            }),
        }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let y = x.apply(&self.conv1).apply_t(&self.bn1, train).relu();
        let y = y.apply(&self.conv2).apply_t(&self.bn2, train).relu();
        let y = y.apply(&self.conv3).apply_t(&self.bn3, train);
        let identity = match &self.downsample {
            Some((c, b)) => x.apply(c).apply_t(b, train),
            None => x.shallow_clone(),
        };
        (y + identity).relu()
    }
}

#[derive(Debug)]
struct Resnet {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    layers: Vec<Vec<Bottleneck>>,
}

impl Resnet {
    /// Layers 3 and 4 replace their stride with dilation (torchvision's
    /// `replace_stride_with_dilation=[False, True, True]`).
    fn new(p: &nn::Path<'_>, blocks: [usize; 4]) -> Self {
        let mut inplanes = 64;
        let mut dilation = 1;
        let mut layers = Vec::new();
        for (i, (&n, planes)) in blocks.iter().zip([64, 128, 256, 512]).enumerate() {
            let lp = p / format!("layer{}", i + 1);
            let (mut stride, previous) = (if i == 0 { 1 } else { 2 }, dilation);
            if i >= 2 {
                dilation *= stride;
                stride = 1;
            }
            let mut blocks = Vec::with_capacity(n);
            let down = stride != 1 || inplanes != planes * 4;
            blocks.push(Bottleneck::new(&(&lp / "0"), inplanes, planes, stride, previous, down));
            inplanes = planes * 4;
            for b in 1..n {
                blocks.push(Bottleneck::new(&(&lp / b.to_string()), inplanes, planes, 1, dilation, false));
            }
            layers.push(blocks);
        }
        Self { conv1: conv(p / "conv1", 3, 64, 7, 2, 3, 1), bn1: bn(p / "bn1", 64), layers }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let mut y =
            x.apply(&self.conv1).apply_t(&self.bn1, train).relu().max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        for layer in &self.layers {
            for b in layer {
                y = b.forward(&y, train);
            }
        }
        y
    }
}

/// torchvision's `_make_divisible`: the nearest multiple of 8, never more
/// than 10 % below `v`.
fn make_divisible(v: i64) -> i64 {
    let d = 8;
    let mut n = ((v + d / 2) / d * d).max(d);
    if (n as f64) < 0.9 * v as f64 {
        n += d;
    }
    n
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Activation {
    Relu,
    Hardswish,
}

/// torchvision's `Conv2dNormActivation` with MobileNetV3's batch-norm eps
/// (1e-3): conv at `.0`, norm at `.1`. The running statistics move with
/// momentum 0.1, not torchvision's 0.01: that suits its 70k-step schedules,
/// but after the few hundred steps a CPU run takes, the statistics would
/// still be mostly their initial values and eval-mode masks garbage
/// (measured here: held-out mIoU 0.06, everything Floor/Ceiling, after 111
/// steps). Momentum is no weight, so torchvision's files load the same.
#[derive(Debug)]
struct ConvNormAct {
    conv: nn::Conv2D,
    bn: nn::BatchNorm,
    act: Option<Activation>,
}

impl ConvNormAct {
    #[allow(clippy::too_many_arguments)]
    fn new(
        p: &nn::Path<'_>,
        i: i64,
        o: i64,
        k: i64,
        stride: i64,
        dilation: i64,
        groups: i64,
        act: Option<Activation>,
    ) -> Self {
        let padding = (k - 1) / 2 * dilation;
        let config = ConvConfig { stride, padding, dilation, groups, bias: false, ..Default::default() };
        Self { conv: nn::conv2d(p / "0", i, o, k, config), bn: bn_with(p / "1", o, 1e-3, 0.1), act }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let y = x.apply(&self.conv).apply_t(&self.bn, train);
        match self.act {
            Some(Activation::Relu) => y.relu(),
            Some(Activation::Hardswish) => y.hardswish(),
            None => y,
        }
    }
}

/// Squeeze-and-excitation: pool, 1x1 conv, ReLU, 1x1 conv, hard sigmoid, scale.
#[derive(Debug)]
struct SqueezeExcite {
    fc1: nn::Conv2D,
    fc2: nn::Conv2D,
}

impl SqueezeExcite {
    fn forward(&self, x: &Tensor) -> Tensor {
        let s = x.adaptive_avg_pool2d([1, 1]).apply(&self.fc1).relu().apply(&self.fc2).hardsigmoid();
        x * s
    }
}

/// MobileNetV3's inverted residual: expand (1x1), depthwise, optional SE,
/// project (1x1), a residual when shapes allow.
#[derive(Debug)]
struct InvertedResidual {
    expand: Option<ConvNormAct>,
    depthwise: ConvNormAct,
    se: Option<SqueezeExcite>,
    project: ConvNormAct,
    residual: bool,
}

/// One row of MobileNetV3-Large's table (Howard et al. 2019, table 1):
/// input, kernel, expanded, output, SE, hard-swish, stride.
const LARGE: [(i64, i64, i64, i64, bool, bool, i64); 15] = [
    (16, 3, 16, 16, false, false, 1),
    (16, 3, 64, 24, false, false, 2),
    (24, 3, 72, 24, false, false, 1),
    (24, 5, 72, 40, true, false, 2),
    (40, 5, 120, 40, true, false, 1),
    (40, 5, 120, 40, true, false, 1),
    (40, 3, 240, 80, false, true, 2),
    (80, 3, 200, 80, false, true, 1),
    (80, 3, 184, 80, false, true, 1),
    (80, 3, 184, 80, false, true, 1),
    (80, 3, 480, 112, true, true, 1),
    (112, 3, 672, 112, true, true, 1),
    (112, 5, 672, 160, true, true, 2),
    (160, 5, 960, 160, true, true, 1),
    (160, 5, 960, 160, true, true, 1),
];

impl InvertedResidual {
    fn new(p: &nn::Path<'_>, row: (i64, i64, i64, i64, bool, bool, i64), dilation: i64) -> Self {
        let (i, k, e, o, se, hs, stride) = row;
        let act = Some(if hs { Activation::Hardswish } else { Activation::Relu });
        let b = p / "block";
        let mut at = 0;
        let mut next = || {
            at += 1;
            &b / (at - 1).to_string()
        };
        let expand = (e != i).then(|| ConvNormAct::new(&next(), i, e, 1, 1, 1, 1, act));
        // A dilated block keeps stride 1 (torchvision's dilated=True).
        let stride_used = if dilation > 1 { 1 } else { stride };
        let depthwise = ConvNormAct::new(&next(), e, e, k, stride_used, dilation, e, act);
        let se = se.then(|| {
            let sp = next();
            let squeeze = make_divisible(e / 4);
            SqueezeExcite {
                fc1: nn::conv2d(&sp / "fc1", e, squeeze, 1, Default::default()),
                fc2: nn::conv2d(&sp / "fc2", squeeze, e, 1, Default::default()),
            }
        });
        let project = ConvNormAct::new(&next(), e, o, 1, 1, 1, 1, None);
        Self { expand, depthwise, se, project, residual: stride == 1 && i == o }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let mut y = match &self.expand {
            Some(e) => e.forward(x, train),
            None => x.shallow_clone(),
        };
        y = self.depthwise.forward(&y, train);
        if let Some(se) = &self.se {
            y = se.forward(&y);
        }
        y = self.project.forward(&y, train);
        if self.residual { y + x } else { y }
    }
}

/// MobileNetV3-Large's `features` as torchvision's DeepLabV3 keeps them
/// (indices 0..16, the last stage dilated by 2).
#[derive(Debug)]
struct MobileNet {
    first: ConvNormAct,
    blocks: Vec<InvertedResidual>,
    last: ConvNormAct,
}

impl MobileNet {
    fn new(p: &nn::Path<'_>) -> Self {
        let first = ConvNormAct::new(&(p / "0"), 3, 16, 3, 2, 1, 1, Some(Activation::Hardswish));
        let blocks = LARGE
            .iter()
            .enumerate()
            .map(|(i, &row)| InvertedResidual::new(&(p / (i + 1).to_string()), row, if i >= 12 { 2 } else { 1 }))
            .collect();
        let last = ConvNormAct::new(&(p / "16"), 160, 960, 1, 1, 1, 1, Some(Activation::Hardswish));
        Self { first, blocks, last }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let mut y = self.first.forward(x, train);
        for b in &self.blocks {
            y = b.forward(&y, train);
        }
        self.last.forward(&y, train)
    }
}

/// [`Backbone::Small`]: `backbone.<i>.0` conv, `backbone.<i>.1` batch norm.
#[derive(Debug)]
struct SmallNet {
    layers: Vec<ConvBnRelu>,
}

impl SmallNet {
    /// (in, out, stride, dilation) per layer.
    const LAYERS: [(i64, i64, i64, i64); 5] =
        [(3, 24, 2, 1), (24, 48, 2, 1), (48, 64, 2, 1), (64, 64, 1, 2), (64, 64, 1, 4)];

    fn new(p: &nn::Path<'_>) -> Self {
        let layers = Self::LAYERS
            .iter()
            .enumerate()
            .map(|(i, &(c_in, c_out, stride, dilation))| {
                let lp = p / i.to_string();
                let config = ConvConfig { stride, padding: dilation, dilation, bias: false, ..Default::default() };
                ConvBnRelu { conv: nn::conv2d(&lp / "0", c_in, c_out, 3, config), bn: bn(&lp / "1", c_out) }
            })
            .collect();
        Self { layers }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        self.layers.iter().fold(x.shallow_clone(), |y, l| l.forward(&y, train))
    }
}

// Built once per model: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
enum Features {
    Resnet(Resnet),
    MobileNet(MobileNet),
    Small(SmallNet),
}

#[derive(Debug)]
struct ConvBnRelu {
    conv: nn::Conv2D,
    bn: nn::BatchNorm,
}

impl ConvBnRelu {
    fn new(p: &nn::Path<'_>, conv_at: &str, bn_at: &str, i: i64, o: i64, k: i64, dilation: i64) -> Self {
        let pad = if k == 3 { dilation } else { 0 };
        Self { conv: conv(p / conv_at, i, o, k, 1, pad, dilation), bn: bn(p / bn_at, o) }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        x.apply(&self.conv).apply_t(&self.bn, train).relu()
    }
}

/// The ASPP head and classifier, torchvision's `DeepLabHead`.
#[derive(Debug)]
struct Head {
    branches: Vec<ConvBnRelu>,
    pooling: ConvBnRelu,
    project: ConvBnRelu,
    conv: ConvBnRelu,
    classes: nn::Conv2D,
}

impl Head {
    /// `width` channels per branch (torchvision: 256).
    fn new(p: &nn::Path<'_>, inplanes: i64, width: i64, classes: i64) -> Self {
        let aspp = p / "0";
        let convs = &aspp / "convs";
        let mut branches = vec![ConvBnRelu::new(&(&convs / "0"), "0", "1", inplanes, width, 1, 1)];
        for (i, rate) in [12, 24, 36].into_iter().enumerate() {
            branches.push(ConvBnRelu::new(&(&convs / (i + 1).to_string()), "0", "1", inplanes, width, 3, rate));
        }
        Self {
            branches,
            // ASPPPooling: [AdaptiveAvgPool2d, Conv, BN, ReLU].
            pooling: ConvBnRelu::new(&(&convs / "4"), "1", "2", inplanes, width, 1, 1),
            project: ConvBnRelu::new(&(&aspp / "project"), "0", "1", 5 * width, width, 1, 1),
            conv: ConvBnRelu::new(p, "1", "2", width, width, 3, 1),
            classes: nn::conv2d(p / "4", width, classes, 1, Default::default()),
        }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let (h, w) = (x.size()[2], x.size()[3]);
        let mut outs: Vec<Tensor> = self.branches.iter().map(|b| b.forward(x, train)).collect();
        let pooled = self.pooling.forward(&x.adaptive_avg_pool2d([1, 1]), train);
        outs.push(pooled.upsample_bilinear2d([h, w], false, None, None));
        let y = self.project.forward(&Tensor::cat(&outs, 1), train).dropout(0.5, train);
        self.conv.forward(&y, train).apply(&self.classes)
    }
}

/// DeepLabV3 with a dilated ResNet or MobileNetV3-Large backbone.
#[derive(Debug)]
pub struct DeepLabV3 {
    backbone: Features,
    head: Head,
}

impl DeepLabV3 {
    /// The network under `p` (`backbone.*`, `classifier.*` as torchvision
    /// names them), its head `head_channels` wide (torchvision: 256).
    pub fn new(p: &nn::Path<'_>, backbone: Backbone, head_channels: i64, classes: i64) -> Self {
        let bp = p / "backbone";
        let (features, planes) = match backbone {
            Backbone::Small => (Features::Small(SmallNet::new(&bp)), 64),
            Backbone::MobilenetV3Large => (Features::MobileNet(MobileNet::new(&bp)), 960),
            Backbone::Resnet50 => (Features::Resnet(Resnet::new(&bp, [3, 4, 6, 3])), 2048),
            Backbone::Resnet101 => (Features::Resnet(Resnet::new(&bp, [3, 4, 23, 3])), 2048),
        };
        Self { backbone: features, head: Head::new(&(p / "classifier"), planes, head_channels, classes) }
    }
}

impl ModuleT for DeepLabV3 {
    /// Logits `[N, classes, H, W]` for normalised images `[N, 3, H, W]`.
    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let (h, w) = (x.size()[2], x.size()[3]);
        let features = match &self.backbone {
            Features::Resnet(r) => r.forward(x, train),
            Features::MobileNet(m) => m.forward(x, train),
            Features::Small(s) => s.forward(x, train),
        };
        self.head.forward(&features, train).upsample_bilinear2d([h, w], false, None, None)
    }
}

/// Metadata key of the model spec in a segdoom segmenter file.
pub const SPEC_KEY: &str = "segdoom.segmenter";

/// The prefix of the final classifier's tensors (`weight`, `bias`):
/// torchvision's `DeepLabHead` index 4, the one layer whose shape depends
/// on the classes.
pub const CLASSIFIER: &str = "classifier.4.";

/// The most classes a classifier being replaced may have (COCO's has 21,
/// ADE20K's 150).
const MAX_CLASSES: usize = 4096;

fn weights_error(e: segdoom_policy::Error) -> Error {
    match e {
        segdoom_policy::Error::Weights(m) => {
            Error::Weights(format!("{m} (a model of another backbone, or not a model file?)"))
        }
        other => Error::Weights(other.to_string()),
    }
}

/// The spec in a segdoom file's metadata, else `fallback`.
fn spec_of(bytes: &[u8], fallback: Option<ModelSpec>) -> Result<ModelSpec> {
    match segdoom_policy::weights::safetensors_metadata(bytes, SPEC_KEY).map_err(weights_error)? {
        Some(json) => serde_json::from_str(&json).map_err(|e| Error::Weights(format!("{SPEC_KEY}: {e}"))),
        None => fallback.ok_or_else(|| {
            Error::Weights(format!(
                "no {SPEC_KEY} metadata (a torchvision export?): say which backbone it has with --backbone"
            ))
        }),
    }
}

/// The classes of the final classifier in a safetensors file (the first
/// dimension of its rank-4 `classifier.4.weight`), read from the header
/// alone; `None` when the file has none or no readable header (loading
/// then reports what is wrong).
fn classifier_classes(bytes: &[u8]) -> Option<usize> {
    // safetensors: an 8-byte little-endian header length, then a JSON
    // header naming each tensor's dtype, shape and offsets.
    let len = usize::try_from(u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?)).ok()?;
    let header: serde_json::Value = serde_json::from_slice(bytes.get(8..8usize.checked_add(len)?)?).ok()?;
    let shape = header.get(format!("{CLASSIFIER}weight"))?.get("shape")?.as_array()?;
    if shape.len() != 4 {
        return None;
    }
    shape[0].as_u64().and_then(|n| usize::try_from(n).ok())
}

/// ImageNet mean and standard deviation per RGB channel (the thesis'
/// normalisation, torchvision's pretrained backbones').
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
/// See [`IMAGENET_MEAN`].
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// What a model file needs to be rebuilt and fed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// The backbone.
    pub backbone: Backbone,
    /// Classes predicted (13).
    pub classes: u32,
    /// The network's input size `[rows, columns]`: a frame's rows above the
    /// status bar are resized to this. `None` feeds them at their own size
    /// (the thesis: rows 0-119 of 256x144).
    pub input: Option<[u32; 2]>,
    /// Channels per ASPP branch (torchvision's files: 256).
    #[serde(default = "default_head")]
    pub head_channels: u32,
}

fn default_head() -> u32 {
    256
}

impl ModelSpec {
    /// A spec for `backbone` with 13 classes at the frames' own size.
    pub fn new(backbone: Backbone) -> Self {
        Self {
            backbone,
            classes: segdoom_common::classes::NUM_CLASSES as u32,
            input: None,
            head_channels: backbone.default_head_channels(),
        }
    }
}

/// A DeepLabV3 with its weights, ready to segment.
#[derive(Debug)]
pub struct Segmenter {
    vs: nn::VarStore,
    net: DeepLabV3,
    spec: ModelSpec,
    /// The kind the network computes in (float32 unless [`Segmenter::use_bf16`]).
    kind: Kind,
}

impl Segmenter {
    /// A randomly initialised model on `device`.
    pub fn new(spec: ModelSpec, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let net = DeepLabV3::new(&vs.root(), spec.backbone, spec.head_channels as i64, spec.classes as i64);
        Self { vs, net, spec, kind: Kind::Float }
    }

    /// Converts the weights to bfloat16 for inference: a serving choice
    /// (training stays float32, and a converted model is not saved). On CPUs
    /// with AMX this gives ~2x the frames/s of float32, most of it at larger
    /// batches (`segdoom bench segmenter --bf16`); masks can differ from the
    /// float32 ones where two classes' logits are within bfloat16's rounding.
    pub fn use_bf16(&mut self) {
        self.vs.bfloat16();
        self.kind = Kind::BFloat16;
    }

    /// Loads a model file: a segdoom file carries its spec in its metadata;
    /// a torchvision export (python/segmenter/export_torchvision.py) needs
    /// `fallback` for it. Every tensor must match by name and shape
    /// (`num_batches_tracked` and `aux_classifier.*` are ignored); a
    /// classifier of other classes is refused with a pointer to
    /// [`Segmenter::load_replacing_head`] (`--replace-head`).
    pub fn load(path: &Path, fallback: Option<ModelSpec>, device: Device) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::Io(format!("{}: {e}", path.display())))?;
        Self::from_bytes(&bytes, fallback, device).map_err(|e| match e {
            Error::Weights(m) => Error::Weights(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// [`Segmenter::load`] from the file's bytes.
    pub fn from_bytes(bytes: &[u8], fallback: Option<ModelSpec>, device: Device) -> Result<Self> {
        let spec = spec_of(bytes, fallback)?;
        if let Some(found) = classifier_classes(bytes)
            && found != spec.classes as usize
        {
            return Err(Error::Weights(format!(
                "its classifier ({CLASSIFIER}weight) predicts {found} classes and this model {} (a torchvision model \
                 trained on other classes, e.g. COCO's 21?): `segdoom segmenter train --init FILE --replace-head` \
                 starts from every other weight with a fresh {}-class classifier",
                spec.classes, spec.classes
            )));
        }
        Self::with_weights(spec, bytes, device)
    }

    /// Loads a model file but its final classifier ([`CLASSIFIER`]), which
    /// is made fresh for `classes` classes: what fine-tuning a torchvision
    /// model trained on other classes (COCO's 21) starts from, as the thesis
    /// started DeepLabV3 from pretrained weights (DESIGN.md section 5).
    /// Every other tensor must match by name and shape, as in
    /// [`Segmenter::load`]; the spec comes from the file's metadata or
    /// `fallback`, with `classes` classes.
    pub fn load_replacing_head(path: &Path, fallback: Option<ModelSpec>, classes: u32, device: Device) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::Io(format!("{}: {e}", path.display())))?;
        Self::from_bytes_replacing_head(&bytes, fallback, classes, device).map_err(|e| match e {
            Error::Weights(m) => Error::Weights(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// [`Segmenter::load_replacing_head`] from the file's bytes.
    pub fn from_bytes_replacing_head(
        bytes: &[u8],
        fallback: Option<ModelSpec>,
        classes: u32,
        device: Device,
    ) -> Result<Self> {
        if classes == 0 {
            return Err(Error::Config("a classifier needs at least one class".into()));
        }
        let spec = spec_of(bytes, fallback)?;
        let found = classifier_classes(bytes).ok_or_else(|| {
            Error::Weights(format!(
                "no {CLASSIFIER}weight of rank 4: not a DeepLabV3 file (torchvision's or segdoom's)"
            ))
        })?;
        // A bound before building a layer of that size from a file's header.
        if !(1..=MAX_CLASSES).contains(&found) {
            return Err(Error::Weights(format!(
                "{CLASSIFIER}weight predicts {found} classes: not a segmentation model's classifier"
            )));
        }
        // Loaded whole and strictly at its own class count first, so every
        // other tensor is checked by name and shape as a plain load checks it.
        let source = Self::with_weights(ModelSpec { classes: found as u32, ..spec.clone() }, bytes, device)?;
        let fresh = Self::new(ModelSpec { classes, ..spec }, device);
        let from = source.vs.variables();
        tch::no_grad(|| -> Result<()> {
            for (name, mut var) in fresh.vs.variables() {
                if name.starts_with(CLASSIFIER) {
                    continue;
                }
                let src = from.get(&name).ok_or_else(|| Error::Weights(format!("missing tensor {name}")))?;
                var.f_copy_(src)?;
            }
            Ok(())
        })?;
        tracing::info!(from = found, to = classes, "replaced the classifier; every other weight loaded");
        Ok(fresh)
    }

    /// A model of `spec` with every tensor of `bytes`, checked.
    fn with_weights(spec: ModelSpec, bytes: &[u8], device: Device) -> Result<Self> {
        let s = Self::new(spec, device);
        segdoom_policy::weights::load_var_store(&s.vs, bytes, &["aux_classifier."]).map_err(weights_error)?;
        if let Some(name) = s.non_finite() {
            return Err(Error::Weights(format!(
                "{name} holds NaN or infinite values (the weights of a diverged training run?)"
            )));
        }
        Ok(s)
    }

    /// The first variable (weight or batch-norm statistic, by name) holding
    /// a NaN or infinite value: with one, every prediction is class 0.
    pub fn non_finite(&self) -> Option<String> {
        let mut vars: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let finite = |t: &Tensor| tch::no_grad(|| bool::try_from(t.isfinite().all()).unwrap_or(false));
        vars.into_iter().find(|(_, t)| !finite(t)).map(|(name, _)| name)
    }

    /// The weights with the spec in the metadata (loadable by PyTorch into
    /// torchvision's model with `strict=False`: no aux classifier).
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        if self.kind != Kind::Float {
            return Err(Error::Weights("a model converted for bfloat16 inference is not saved".into()));
        }
        let json = serde_json::to_string(&self.spec).map_err(|e| Error::Weights(e.to_string()))?;
        segdoom_policy::weights::var_store_to_safetensors(&self.vs, HashMap::from([(SPEC_KEY.to_string(), json)]))
            .map_err(|e| Error::Weights(e.to_string()))
    }

    /// Writes [`Segmenter::to_safetensors`] through a temporary file and a rename.
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::write_atomic(path, &self.to_safetensors()?)
    }

    /// The spec.
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// The variables (for the optimizer).
    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    /// The device.
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Logits `[N, classes, h, w]` of normalised images (train mode: batch
    /// norm from the batch, dropout on).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        self.net.forward_t(x, train)
    }

    /// Eval-mode logits `[N, classes, H, W]` of normalised images.
    pub fn logits(&self, x: &Tensor) -> Tensor {
        tch::no_grad(|| self.net.forward_t(x, false))
    }

    /// The network input for RGB frames `[N, H, W, 3]` (uint8, ViZDoom's
    /// layout, any device): rows above the status bar, `/255`, ImageNet
    /// mean/std, resized to the spec's input.
    pub fn preprocess(&self, rgb: &Tensor) -> Tensor {
        let size = rgb.size();
        let rows = segdoom_common::classes::status_bar_row(size[1] as usize) as i64;
        let dev = self.device();
        let x = rgb.to_device(dev).narrow(1, 0, rows).permute([0, 3, 1, 2]).to_kind(Kind::Float) / 255.0;
        let mean = Tensor::from_slice(&IMAGENET_MEAN).to_kind(Kind::Float).to_device(dev).view([1, 3, 1, 1]);
        let std = Tensor::from_slice(&IMAGENET_STD).to_kind(Kind::Float).to_device(dev).view([1, 3, 1, 1]);
        let x = (x - mean) / std;
        let x = match self.spec.input {
            Some([h, w]) if (h as i64, w as i64) != (rows, size[2]) => {
                x.upsample_bilinear2d([h as i64, w as i64], false, None, None)
            }
            _ => x,
        };
        x.to_kind(self.kind)
    }

    /// Predicted masks `[N, H, W]` (uint8 class ids, on the CPU) for RGB
    /// frames `[N, H, W, 3]`: the model's classes above the status bar,
    /// class 0 on it, as the ground truth has it.
    pub fn predict(&self, rgb: &Tensor) -> Tensor {
        let size = rgb.size();
        let (n, h, w) = (size[0], size[1], size[2]);
        let rows = segdoom_common::classes::status_bar_row(h as usize) as i64;
        tch::no_grad(|| {
            let mut logits = self.net.forward_t(&self.preprocess(rgb), false);
            if logits.size()[2] != rows || logits.size()[3] != w {
                logits = logits.upsample_bilinear2d([rows, w], false, None, None);
            }
            let classes = logits.argmax(1, false).to_kind(Kind::Uint8).to_device(Device::Cpu);
            if rows == h {
                classes
            } else {
                Tensor::cat(&[classes, Tensor::zeros([n, h - rows, w], (Kind::Uint8, Device::Cpu))], 1)
            }
        })
    }
}
