//! An environment's observation, as the policy and the wire take it.

use segdoom_proto::v1::{EncodedFrame, GameVariables};

/// An observation, for the policy and for the wire.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EnvObs {
    /// The policy's image input, `[C, H, W]` bytes (empty for vectors).
    pub input: Vec<u8>,
    /// The policy's vector input (empty for images).
    pub vector: Vec<f32>,
    /// The frames a rollout step carries (the newest only, for SS(k)).
    pub frames: Vec<EncodedFrame>,
    /// With capture on: the RGB frame (png) and the ground-truth mask, for
    /// episode logs; empty otherwise.
    pub capture: Vec<EncodedFrame>,
    /// With capture on: the game variables this frame shows.
    pub capture_vars: Option<GameVariables>,
}
