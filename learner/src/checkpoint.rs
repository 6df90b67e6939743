//! Checkpoints: weights (`policy.safetensors`, loadable by PyTorch), Adam's
//! moments (`optimizer.safetensors`), counters and the resolved config
//! (`state.json`), each written to a temporary file and renamed, state last,
//! so a checkpoint directory is always complete.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use segdoom_policy::Policy;

use crate::{Error, Result};
use segdoom_torchkit::adam::Adam;

/// The counters a resumed run continues from.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// Policy version of the saved weights.
    pub version: u64,
    /// Environment steps trained on.
    pub steps: u64,
    /// Updates done.
    pub updates: u64,
    /// Episodes seen.
    pub episodes: u64,
    /// The resolved config the run uses (TOML).
    pub config: String,
}

/// The checkpoint directory of a run.
pub fn dir(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoint")
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    segdoom_policy::weights::write_atomic(path, bytes)
        .map_err(|e| Error::Checkpoint(format!("{}: {e}", path.display())))
}

/// Saves a checkpoint into `run_dir/checkpoint`.
pub fn save(run_dir: &Path, policy: &Policy, adam: &Adam, state: &State) -> Result<()> {
    let d = dir(run_dir);
    std::fs::create_dir_all(&d).map_err(|e| Error::Checkpoint(format!("{}: {e}", d.display())))?;
    write_atomic(
        &d.join("policy.safetensors"),
        &policy.to_safetensors().map_err(|e| Error::Checkpoint(e.to_string()))?,
    )?;
    adam.save(&d.join("optimizer.safetensors"))?;
    let json = serde_json::to_vec_pretty(state).map_err(|e| Error::Checkpoint(e.to_string()))?;
    write_atomic(&d.join("state.json"), &json)
}

/// Loads the checkpoint of `run_dir` onto `device`.
pub fn load(run_dir: &Path, device: Device) -> Result<(Policy, Adam, State)> {
    let d = dir(run_dir);
    let read = |name: &str| {
        let p = d.join(name);
        std::fs::read(&p)
            .map_err(|e| Error::Checkpoint(format!("cannot read {}: {e} (is this a run directory?)", p.display())))
    };
    let state: State = serde_json::from_slice(&read("state.json")?)
        .map_err(|e| Error::Checkpoint(format!("{}: {e}", d.join("state.json").display())))?;
    let policy = Policy::from_safetensors(&read("policy.safetensors")?, device)
        .map_err(|e| Error::Checkpoint(format!("policy.safetensors: {e}")))?;
    let named = Tensor::read_safetensors(d.join("optimizer.safetensors"))
        .map_err(|e| Error::Checkpoint(format!("optimizer.safetensors: {e}")))?;
    let mut adam = Adam::new(0.0);
    adam.load_state(named, device)?;
    Ok((policy, adam, state))
}
