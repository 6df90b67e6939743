//! segdoom learner: PPO over a compressed rollout buffer, weight broadcast,
//! checkpoints and metrics.
//!
//! Empty until issue 4 lands; the crate exists so the workspace layout (and
//! the rule that the actor never depends on the learner) is fixed from the start.
