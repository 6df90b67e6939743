//! Plots drawn by the Python side (matplotlib), from the CSV files the
//! learner and `segdoom eval` write.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use crate::{Error, Result};

const FRAGS_PY: &str = include_str!("../../python/plots/frags.py");

fn io(what: String) -> impl FnOnce(std::io::Error) -> Error {
    move |source| Error::Io { what, source }
}

/// Starts drawing `run_dir/frags.png` (frags per episode over training
/// against the random baseline); the caller waits on the child or not.
pub fn spawn_frags(run_dir: &Path) -> Result<Child> {
    let script = run_dir.join(".frags.py");
    std::fs::write(&script, FRAGS_PY).map_err(io(format!("cannot write {}", script.display())))?;
    Command::new(env!("SEGDOOM_PYTHON_EXE"))
        .arg(&script)
        .arg(run_dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(io("cannot start the plotting interpreter".into()))
}

/// Draws `run_dir/frags.png` and waits for it.
pub fn frags(run_dir: &Path) -> Result<PathBuf> {
    let out = spawn_frags(run_dir)?.wait_with_output().map_err(io("plotting".into()))?;
    if !out.status.success() {
        return Err(Error::Run(format!(
            "plotting {} failed: {}",
            run_dir.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    Ok(run_dir.join("frags.png"))
}
