//! The thesis CNN extractor and the two-layer Tanh heads (the module docs).

use tch::nn;
use tch::{Kind, Tensor};

use super::init::{Seeder, batch_norm, conv, linear};
use crate::Result;
use crate::spec::{NetworkSpec, conv_out};

pub(super) struct Cnn {
    pub(super) convs: Vec<(nn::Conv2D, nn::BatchNorm)>,
    pub(super) strides: Vec<i64>,
    pub(super) linear: nn::Linear,
    pub(super) bn: nn::BatchNorm,
}

/// The variables of the extractor's convolutions and feature layer, by name,
/// in the order [`Cnn::forward_t`] takes them: weight and bias of each.
pub(super) fn matmul_weights(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let vars = vs.variables();
    let names =
        (0..3).map(|i| format!("features_extractor.cnn.{}", 3 * i)).chain(["features_extractor.linear.0".into()]);
    names
        .flat_map(|layer| ["weight", "bias"].map(|w| format!("{layer}.{w}")))
        .filter_map(|name| vars.get(&name).map(|t| (name, t.shallow_clone())))
        .collect()
}

/// A bfloat16 leaf copy of `t` that gradients stop at.
pub(super) fn low_copy(t: &Tensor) -> Tensor {
    t.detach().to_kind(Kind::BFloat16).set_requires_grad(true)
}

impl Cnn {
    pub(super) fn new(p: &nn::Path, spec: &NetworkSpec, seeder: &mut Seeder) -> Result<Self> {
        let cnn = p / "features_extractor" / "cnn";
        let layers = [(spec.channels() as i64, 32, 5, 4), (32, 64, 4, 2), (64, 64, 3, 1)];
        // Indices as in SB3's nn.Sequential: conv, bn, relu, conv, bn, relu, ...
        let convs = layers
            .iter()
            .enumerate()
            .map(|(i, &(c_in, c_out, k, s))| {
                let conv = conv(&cnn / (3 * i).to_string(), c_in, c_out, k, s, seeder)?;
                let bn = nn::batch_norm2d(&cnn / (3 * i + 1).to_string(), c_out, batch_norm());
                Ok((conv, bn))
            })
            .collect::<Result<_>>()?;
        let flat = i64::from(64 * conv_out(spec.height).unwrap_or(1) * conv_out(spec.width).unwrap_or(1));
        let lin = p / "features_extractor" / "linear";
        let features = i64::from(spec.features);
        Ok(Self {
            convs,
            strides: layers.iter().map(|l| l.3).collect(),
            linear: linear(&lin / "0", flat, features, std::f64::consts::SQRT_2, seeder)?,
            bn: nn::batch_norm1d(&lin / "1", features, batch_norm()),
        })
    }

    /// `low`: bfloat16 copies of the weights ([`matmul_weights`]' order) to
    /// compute the convolutions and the feature layer with; `None` runs them
    /// in float32 on the weights themselves.
    pub(super) fn forward_t(&self, x: &Tensor, train: bool, low: Option<&[(String, Tensor)]>) -> Tensor {
        // Layer i's weight and bias (the convolutions, then the feature layer).
        let layer = |i: usize| -> (&Tensor, Option<&Tensor>) {
            match low {
                Some(l) => (&l[2 * i].1, l.get(2 * i + 1).map(|b| &b.1)),
                None if i < self.convs.len() => (&self.convs[i].0.ws, self.convs[i].0.bs.as_ref()),
                None => (&self.linear.ws, self.linear.bs.as_ref()),
            }
        };
        // NCHW, although channels-last runs this forward and backward 1.3-1.4x
        // as fast at the thesis' batch of 32 on the CPU. libtorch's
        // channels-last batch norm sums each thread's rows in float32: on one
        // thread SS gradients stray from float64's by 1.9e-2 of their scale
        // (NCHW: 1.3e-5; `tests::profile_update_layouts`), and the update
        // failed its comparison with SB3's (learner/tests/sb3_update.rs) in
        // 9 of 10 runs: the biases that feed a batch norm then move its
        // outputs by more than float rounding.
        let mut x = if low.is_some() { x.to_kind(Kind::BFloat16) } else { x.shallow_clone() };
        for (i, ((_, bn), &stride)) in self.convs.iter().zip(&self.strides).enumerate() {
            let (w, b) = layer(i);
            x = x.conv2d(w, b, [stride, stride], [0, 0], [1, 1], 1).apply_t(bn, train).relu();
        }
        let (w, b) = layer(self.convs.len());
        let x = x.flatten(1, -1).linear(w, b);
        x.apply_t(&self.bn, train).relu().to_kind(Kind::Float)
    }
}

pub(super) struct Head {
    pub(super) l0: nn::Linear,
    pub(super) l2: nn::Linear,
}

impl Head {
    pub(super) fn new(p: nn::Path, inputs: i64, width: i64, seeder: &mut Seeder) -> Result<Self> {
        let g = std::f64::consts::SQRT_2;
        Ok(Self { l0: linear(&p / "0", inputs, width, g, seeder)?, l2: linear(&p / "2", width, width, g, seeder)? })
    }

    pub(super) fn forward(&self, x: &Tensor) -> Tensor {
        x.apply(&self.l0).tanh().apply(&self.l2).tanh()
    }
}
