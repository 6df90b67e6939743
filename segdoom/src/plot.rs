//! Plots drawn by the Python side (matplotlib), from the CSV files the
//! learner and `segdoom eval` write.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use anyhow::Context;

const FRAGS_PY: &str = include_str!("../../python/plots/frags.py");

/// Starts drawing `run_dir/frags.png` (frags per episode over training
/// against the random baseline); the caller waits on the child or not.
pub fn spawn_frags(run_dir: &Path) -> anyhow::Result<Child> {
    let script = run_dir.join(".frags.py");
    std::fs::write(&script, FRAGS_PY).with_context(|| format!("cannot write {}", script.display()))?;
    Command::new(env!("SEGDOOM_PYTHON_EXE"))
        .arg(&script)
        .arg(run_dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .context("cannot start the plotting interpreter")
}

/// Draws `run_dir/frags.png` and waits for it.
pub fn frags(run_dir: &Path) -> anyhow::Result<PathBuf> {
    let out = spawn_frags(run_dir)?.wait_with_output().context("plotting")?;
    if !out.status.success() {
        anyhow::bail!("plotting {} failed: {}", run_dir.display(), String::from_utf8_lossy(&out.stderr).trim());
    }
    Ok(run_dir.join("frags.png"))
}
