//! What network to build.

use segdoom_proto::v1;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Spatial size after the three convolutions, if positive.
pub(crate) fn conv_out(n: u32) -> Option<u32> {
    let n = i64::from(n);
    let a = (n - 5).checked_div(4).filter(|_| n >= 5)? + 1;
    let b = if a >= 4 { (a - 4) / 2 + 1 } else { return None };
    let c = b - 2;
    (c >= 1).then_some(c as u32)
}

/// The input representation (DESIGN.md section 5, "Representations").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Representation {
    /// RGB frames, 3 channels.
    Rgb,
    /// The SS mask, 1 channel.
    Ss,
    /// `[R, G, B, SS]`, 4 channels.
    RgbSs,
    /// The last `k` SS masks, oldest first.
    SsStack,
    /// A flat float vector (Gymnasium tasks).
    Vector,
}

impl Representation {
    fn wire(self) -> v1::Representation {
        match self {
            Self::Rgb => v1::Representation::Rgb,
            Self::Ss => v1::Representation::Ss,
            Self::RgbSs => v1::Representation::RgbSs,
            Self::SsStack => v1::Representation::SsStack,
            Self::Vector => v1::Representation::Vector,
        }
    }
}

/// Everything needed to rebuild a network before loading its weights.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct NetworkSpec {
    /// Input representation.
    pub representation: Representation,
    /// Frame height (0 for vectors).
    pub height: u32,
    /// Frame width (0 for vectors).
    pub width: u32,
    /// `k` for SS(k); 1 otherwise.
    pub stack: u32,
    /// Size of the discrete action space (18 in the thesis).
    pub num_actions: u32,
    /// Width of both Tanh layers of each head (thesis: 64; 128 for SS(4)).
    pub head_width: u32,
    /// CNN feature size (thesis: 128).
    pub features: u32,
    /// Vector observation length (vectors only).
    pub obs_dim: u32,
    /// Width of the LSTM between the features and the heads, shared by actor
    /// and critic (sb3-contrib's `RecurrentActorCriticPolicy` with
    /// `shared_lstm = True`; the thesis' RPPO agents: 64). 0: feed-forward.
    #[serde(default)]
    pub lstm_hidden: u32,
}

/// The widest LSTM a spec may ask for (the thesis' is 64).
pub const MAX_LSTM_HIDDEN: u32 = 4096;

/// The thesis action count (DESIGN.md section 5, "Actions").
pub const THESIS_ACTIONS: u32 = 18;

impl NetworkSpec {
    /// The thesis network at 144x256 for an image representation; `stack` is
    /// k for SS(k) (and selects the 128-wide heads), ignored otherwise.
    pub fn thesis(representation: Representation, stack: u32) -> Self {
        let stacked = representation == Representation::SsStack;
        Self {
            representation,
            height: 144,
            width: 256,
            stack: if stacked { stack } else { 1 },
            num_actions: THESIS_ACTIONS,
            head_width: if stacked { 128 } else { 64 },
            features: 128,
            obs_dim: 0,
            lstm_hidden: 0,
        }
    }

    /// SB3's `MlpPolicy` for vector observations (two Tanh layers of 64).
    pub fn mlp(obs_dim: u32, num_actions: u32) -> Self {
        Self {
            representation: Representation::Vector,
            height: 0,
            width: 0,
            stack: 1,
            num_actions,
            head_width: 64,
            features: 0,
            obs_dim,
            lstm_hidden: 0,
        }
    }

    /// The same network with an LSTM of `hidden` after the features (0:
    /// without), as sb3-contrib's `RecurrentPPO` builds it.
    pub fn with_lstm(mut self, hidden: u32) -> Self {
        self.lstm_hidden = hidden;
        self
    }

    /// Whether the network carries an LSTM state from step to step.
    pub fn is_recurrent(&self) -> bool {
        self.lstm_hidden > 0
    }

    /// The same network for another frame size.
    pub fn with_frame(mut self, height: u32, width: u32) -> Self {
        self.height = height;
        self.width = width;
        self
    }

    /// Input channels of the CNN.
    pub fn channels(&self) -> u32 {
        match self.representation {
            Representation::Rgb => 3,
            Representation::Ss => 1,
            Representation::RgbSs => 4,
            Representation::SsStack => self.stack,
            Representation::Vector => 0,
        }
    }

    /// Checks the spec describes a buildable network.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Spec(m));
        if self.num_actions == 0 || self.head_width == 0 {
            return bad(format!(
                "num_actions {} and head_width {} must be positive",
                self.num_actions, self.head_width
            ));
        }
        if self.lstm_hidden > MAX_LSTM_HIDDEN {
            return bad(format!("an LSTM of {} is wider than {MAX_LSTM_HIDDEN}", self.lstm_hidden));
        }
        if self.representation == Representation::Vector {
            if self.obs_dim == 0 {
                return bad("vector policies need obs_dim >= 1".into());
            }
            return Ok(());
        }
        if self.representation == Representation::SsStack && !(1..=64).contains(&self.stack) {
            return bad(format!("SS(k) needs 1 <= k <= 64, got {}", self.stack));
        }
        if self.features == 0 {
            return bad("features must be positive".into());
        }
        // conv1 k5 s4, conv2 k4 s2, conv3 k3 s1 must leave at least 1x1.
        if conv_out(self.height).is_none() || conv_out(self.width).is_none() {
            return bad(format!(
                "a {}x{} frame is too small for the CNN (needs at least 33x33)",
                self.height, self.width
            ));
        }
        if self.height > 4096 || self.width > 4096 {
            return bad(format!("a {}x{} frame is larger than 4096x4096", self.height, self.width));
        }
        Ok(())
    }

    /// The wire form.
    pub fn to_wire(&self) -> v1::NetworkSpec {
        v1::NetworkSpec {
            representation: self.representation.wire() as i32,
            height: self.height,
            width: self.width,
            channels: self.channels(),
            stack: self.stack,
            num_actions: self.num_actions,
            head_width: self.head_width,
            features: self.features,
            obs_dim: self.obs_dim,
            lstm_hidden: self.lstm_hidden,
        }
    }

    /// Reads and validates the wire form.
    pub fn from_wire(w: &v1::NetworkSpec) -> Result<Self> {
        let representation = match v1::Representation::try_from(w.representation) {
            Ok(v1::Representation::Rgb) => Representation::Rgb,
            Ok(v1::Representation::Ss) => Representation::Ss,
            Ok(v1::Representation::RgbSs) => Representation::RgbSs,
            Ok(v1::Representation::SsStack) => Representation::SsStack,
            Ok(v1::Representation::Vector) => Representation::Vector,
            _ => return Err(Error::Spec(format!("unknown representation {}", w.representation))),
        };
        let spec = Self {
            representation,
            height: w.height,
            width: w.width,
            stack: w.stack.max(1),
            num_actions: w.num_actions,
            head_width: w.head_width,
            features: w.features,
            obs_dim: w.obs_dim,
            lstm_hidden: w.lstm_hidden,
        };
        spec.validate()?;
        if spec.channels() != w.channels {
            return Err(Error::Spec(format!(
                "{} channels declared, the representation has {}",
                w.channels,
                spec.channels()
            )));
        }
        Ok(spec)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thesis_specs_and_wire_round_trip() {
        let s = NetworkSpec::thesis(Representation::SsStack, 4);
        assert_eq!((s.channels(), s.head_width), (4, 128));
        assert_eq!(NetworkSpec::thesis(Representation::RgbSs, 4).channels(), 4);
        let recurrent = NetworkSpec::thesis(Representation::Ss, 1).with_lstm(64);
        assert!(recurrent.is_recurrent() && !s.is_recurrent());
        for s in [s, NetworkSpec::thesis(Representation::Rgb, 1), NetworkSpec::mlp(4, 2), recurrent] {
            assert_eq!(NetworkSpec::from_wire(&s.to_wire()).expect("valid"), s);
        }
        let tiny = NetworkSpec::thesis(Representation::Ss, 1).with_frame(20, 20);
        assert!(tiny.validate().is_err());
        let mut wire = NetworkSpec::thesis(Representation::Ss, 1).to_wire();
        wire.channels = 3;
        assert!(NetworkSpec::from_wire(&wire).is_err());
        assert!(NetworkSpec::mlp(4, 2).with_lstm(MAX_LSTM_HIDDEN + 1).validate().is_err());
    }
}
