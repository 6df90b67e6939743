//! segdoom segmentation service: DeepLabV3 in tch, trained on episode logs,
//! serving batched masks to every actor.
//!
//! Empty until issue 6 lands; the crate exists so the workspace layout is fixed
//! from the start.
