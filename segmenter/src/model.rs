//! DeepLabV3 (Chen et al. 2017, "Rethinking Atrous Convolution") in tch, laid
//! out exactly as torchvision's `deeplabv3_resnet50` / `deeplabv3_resnet101`
//! so their state dicts load by name: a ResNet backbone with layers 3 and 4
//! dilated (output stride 8), the ASPP head (rates 12, 24, 36 and an
//! image-pooling branch), a 3x3 conv and the class conv, upsampled bilinearly
//! to the input size.

use tch::Tensor;
use tch::nn::{self, ConvConfig, ModuleT};

/// Which backbone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backbone {
    /// ResNet-50: blocks 3, 4, 6, 3.
    Resnet50,
    /// ResNet-101 (the thesis' backbone): blocks 3, 4, 23, 3.
    Resnet101,
}

impl Backbone {
    fn blocks(self) -> [usize; 4] {
        match self {
            Self::Resnet50 => [3, 4, 6, 3],
            Self::Resnet101 => [3, 4, 23, 3],
        }
    }
}

fn conv(p: nn::Path<'_>, i: i64, o: i64, k: i64, stride: i64, padding: i64, dilation: i64) -> nn::Conv2D {
    nn::conv2d(p, i, o, k, ConvConfig { stride, padding, dilation, bias: false, ..Default::default() })
}

fn bn(p: nn::Path<'_>, c: i64) -> nn::BatchNorm {
    // torchvision's BatchNorm2d: eps 1e-5, momentum 0.1.
    nn::batch_norm2d(p, c, nn::BatchNormConfig { eps: 1e-5, momentum: 0.1, ..Default::default() })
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
    fn new(p: &nn::Path<'_>, backbone: Backbone) -> Self {
        let mut inplanes = 64;
        let mut dilation = 1;
        let mut layers = Vec::new();
        for (i, (&n, planes)) in backbone.blocks().iter().zip([64, 128, 256, 512]).enumerate() {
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
    fn new(p: &nn::Path<'_>, inplanes: i64, classes: i64) -> Self {
        let aspp = p / "0";
        let convs = &aspp / "convs";
        let mut branches = vec![ConvBnRelu::new(&(&convs / "0"), "0", "1", inplanes, 256, 1, 1)];
        for (i, rate) in [12, 24, 36].into_iter().enumerate() {
            branches.push(ConvBnRelu::new(&(&convs / (i + 1).to_string()), "0", "1", inplanes, 256, 3, rate));
        }
        Self {
            branches,
            // ASPPPooling: [AdaptiveAvgPool2d, Conv, BN, ReLU].
            pooling: ConvBnRelu::new(&(&convs / "4"), "1", "2", inplanes, 256, 1, 1),
            project: ConvBnRelu::new(&(&aspp / "project"), "0", "1", 5 * 256, 256, 1, 1),
            conv: ConvBnRelu::new(p, "1", "2", 256, 256, 3, 1),
            classes: nn::conv2d(p / "4", 256, classes, 1, Default::default()),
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

/// DeepLabV3 with a dilated ResNet backbone.
#[derive(Debug)]
pub struct DeepLabV3 {
    backbone: Resnet,
    head: Head,
}

impl DeepLabV3 {
    /// The network under `p` (`backbone.*`, `classifier.*` as torchvision names them).
    pub fn new(p: &nn::Path<'_>, backbone: Backbone, classes: i64) -> Self {
        Self { backbone: Resnet::new(&(p / "backbone"), backbone), head: Head::new(&(p / "classifier"), 2048, classes) }
    }
}

impl ModuleT for DeepLabV3 {
    /// Logits `[N, classes, H, W]` for normalised images `[N, 3, H, W]`.
    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let (h, w) = (x.size()[2], x.size()[3]);
        let features = self.backbone.forward(x, train);
        self.head.forward(&features, train).upsample_bilinear2d([h, w], false, None, None)
    }
}

/// A DeepLabV3 with its weights, ready to segment.
#[derive(Debug)]
pub struct Segmenter {
    vs: nn::VarStore,
    net: DeepLabV3,
    /// The backbone.
    pub backbone: Backbone,
    /// Classes predicted.
    pub classes: i64,
}

impl Segmenter {
    /// A randomly initialised model on `device`.
    pub fn new(backbone: Backbone, classes: i64, device: tch::Device) -> Self {
        let vs = nn::VarStore::new(device);
        let net = DeepLabV3::new(&vs.root(), backbone, classes);
        Self { vs, net, backbone, classes }
    }

    /// Loads a torchvision-layout `.safetensors` state dict (see
    /// python/segmenter/export_torchvision.py); every tensor must match by
    /// name and shape (`num_batches_tracked` and `aux_classifier.*` are
    /// ignored).
    pub fn load(path: &std::path::Path, backbone: Backbone, classes: i64, device: tch::Device) -> crate::Result<Self> {
        let s = Self::new(backbone, classes, device);
        let bytes = std::fs::read(path).map_err(|e| crate::Error::Io(format!("{}: {e}", path.display())))?;
        segdoom_policy::weights::load_var_store(&s.vs, &bytes, &["aux_classifier."])
            .map_err(|e| crate::Error::Weights(format!("{}: {e}", path.display())))?;
        Ok(s)
    }

    /// Eval-mode logits `[N, classes, H, W]` of normalised images.
    pub fn logits(&self, x: &Tensor) -> Tensor {
        tch::no_grad(|| self.net.forward_t(x, false))
    }
}
