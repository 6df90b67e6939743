//! Checkpoints, crash-consistent.
//!
//! A checkpoint is a directory written whole: the weights
//! (`policy.safetensors`, loadable by PyTorch), Adam's moments
//! (`optimizer.safetensors`), the counters, the shuffling RNG, the episode
//! window and the resolved config (`state.json`), and last a manifest
//! (`manifest.json`: each file's size and FNV-1a hash). Every file is
//! fsynced before the manifest is written, and the manifest before the swap.
//!
//! It is staged in `checkpoint.new/`, then swapped in by two renames:
//! `checkpoint/` to `checkpoint.prev/`, `checkpoint.new/` to `checkpoint/`.
//! A crash anywhere in between leaves at least one complete checkpoint among
//! the three directories; [`load`] takes the newest complete one and says
//! when that is not `checkpoint/`. `checkpoint/` is the latest complete one
//! after every save, and the one before it stays beside it.

use std::cell::Cell;
use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use segdoom_policy::Policy;

use crate::metrics::EpisodeWindow;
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
    /// The minibatch shuffling RNG's state (absent in checkpoints before
    /// exact resume: then reseeded from the update count).
    #[serde(default)]
    pub rng: Option<u64>,
    /// The last 100 episodes behind `rollout/ep_rew_mean`.
    #[serde(default)]
    pub window: Option<EpisodeWindow>,
    /// The epoch of the learner that saved it; the next start is one more.
    #[serde(default)]
    pub epoch: u64,
}

/// The checkpoint directory of a run: the latest complete checkpoint.
pub fn dir(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoint")
}

/// The files of a checkpoint, the manifest last.
const FILES: [&str; 3] = ["policy.safetensors", "optimizer.safetensors", "state.json"];
const MANIFEST: &str = "manifest.json";

/// The three places a checkpoint can be, newest-named first.
fn places(run_dir: &Path) -> [PathBuf; 3] {
    [dir(run_dir), run_dir.join("checkpoint.new"), run_dir.join("checkpoint.prev")]
}

/// A file's size and FNV-1a hash, as the manifest lists them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Entry {
    bytes: u64,
    fnv1a: String,
}

fn entry(data: &[u8]) -> Entry {
    Entry { bytes: data.len() as u64, fnv1a: format!("{:016x}", segdoom_torchkit::fs::fnv1a64(data)) }
}

thread_local! {
    // Per thread: tests save in parallel, and a learner saves on one thread.
    static STEP: Cell<u64> = const { Cell::new(0) };
    #[cfg(test)]
    static FAIL_AT: Cell<u64> = const { Cell::new(0) };
}

/// Failpoints: the I/O steps of [`save`] are numbered from 1; with
/// `SEGDOOM_CHECKPOINT_FAILPOINT=N` the process exits (code 86) at step N,
/// as a crash there would, to try a real learner at every step.
/// Tests in this crate set `FAIL_AT` instead, and `save` returns an error.
fn failpoint() -> Result<()> {
    let n = STEP.with(|s| {
        s.set(s.get() + 1);
        s.get()
    });
    #[cfg(test)]
    if FAIL_AT.with(Cell::get) == n {
        return Err(Error::Checkpoint(format!("failpoint {n}")));
    }
    if std::env::var("SEGDOOM_CHECKPOINT_FAILPOINT").is_ok_and(|v| v.trim() == n.to_string()) {
        #[allow(clippy::print_stderr)] // the process ends here, before any log flushes
        {
            eprintln!("segdoom: checkpoint failpoint {n}: exiting");
        }
        std::process::exit(86);
    }
    Ok(())
}

fn io(what: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |e| Error::Checkpoint(format!("{}: {e}", what.display()))
}

/// Writes `data` to `path` and fsyncs it, with failpoints after each
/// quarter of the data (a crash leaves part of a file) and after the sync.
fn write_synced(path: &Path, data: &[u8]) -> Result<()> {
    let mut f = std::fs::File::create(path).map_err(io(path))?;
    let quarter = data.len().div_ceil(4).max(1);
    for (i, part) in data.chunks(quarter).enumerate() {
        if i > 0 {
            failpoint()?;
        }
        f.write_all(part).map_err(io(path))?;
        f.flush().map_err(io(path))?;
    }
    f.sync_all().map_err(io(path))?;
    failpoint()
}

/// Makes renames and new entries in `dir` durable.
fn sync_dir(dir: &Path) -> Result<()> {
    std::fs::File::open(dir).and_then(|d| d.sync_all()).map_err(io(dir))?;
    failpoint()
}

fn remove_dir(dir: &Path) -> Result<()> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(io(dir))?;
        failpoint()?;
    }
    Ok(())
}

/// The bytes of every file of a checkpoint.
fn contents(policy: &Policy, adam: &Adam, state: &State, staging: &Path) -> Result<Vec<(&'static str, Vec<u8>)>> {
    let weights = policy.to_safetensors().map_err(|e| Error::Checkpoint(e.to_string()))?;
    // libtorch writes safetensors only to a path: write, then read back.
    let optimizer_path = staging.join("optimizer.tmp");
    adam.save(&optimizer_path)?;
    let optimizer = std::fs::read(&optimizer_path).map_err(io(&optimizer_path))?;
    std::fs::remove_file(&optimizer_path).map_err(io(&optimizer_path))?;
    let state = serde_json::to_vec_pretty(state).map_err(|e| Error::Checkpoint(e.to_string()))?;
    Ok(vec![(FILES[0], weights), (FILES[1], optimizer), (FILES[2], state)])
}

/// Saves a checkpoint of `run_dir` (see the module docs for the order).
pub fn save(run_dir: &Path, policy: &Policy, adam: &Adam, state: &State) -> Result<()> {
    STEP.with(|s| s.set(0));
    let [current, staging, previous] = places(run_dir);
    std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
    // What a crash left staged is older than what we write now.
    remove_dir(&staging)?;
    std::fs::create_dir(&staging).map_err(io(&staging))?;
    let files = contents(policy, adam, state, &staging)?;
    let mut manifest = BTreeMap::new();
    for (name, data) in &files {
        write_synced(&staging.join(name), data)?;
        manifest.insert(name.to_string(), entry(data));
    }
    let manifest = serde_json::to_vec_pretty(&manifest).map_err(|e| Error::Checkpoint(e.to_string()))?;
    write_synced(&staging.join(MANIFEST), &manifest)?;
    sync_dir(&staging)?;
    if complete(&current).is_ok() || legacy(&current).is_ok() {
        remove_dir(&previous)?;
        std::fs::rename(&current, &previous).map_err(io(&current))?;
        failpoint()?;
    } else {
        // Half a checkpoint/ (a crash in an older layout): not worth keeping.
        remove_dir(&current)?;
    }
    std::fs::rename(&staging, &current).map_err(io(&staging))?;
    failpoint()?;
    sync_dir(run_dir)
}

/// Checks `dir` holds a complete checkpoint: every file of its manifest,
/// of the listed size and hash. Returns the files' bytes.
fn complete(dir: &Path) -> Result<BTreeMap<String, Vec<u8>>> {
    let manifest_path = dir.join(MANIFEST);
    let text = std::fs::read(&manifest_path).map_err(io(&manifest_path))?;
    let manifest: BTreeMap<String, Entry> =
        serde_json::from_slice(&text).map_err(|e| Error::Checkpoint(format!("{}: {e}", manifest_path.display())))?;
    let mut out = BTreeMap::new();
    for name in FILES {
        let want = manifest
            .get(name)
            .ok_or_else(|| Error::Checkpoint(format!("{} lists no {name}", manifest_path.display())))?;
        let path = dir.join(name);
        let data = std::fs::read(&path).map_err(io(&path))?;
        if entry(&data) != *want {
            return Err(Error::Checkpoint(format!("{} is not the file its manifest lists", path.display())));
        }
        out.insert(name.to_string(), data);
    }
    Ok(out)
}

/// A checkpoint directory written before manifests: its three files.
fn legacy(dir: &Path) -> Result<BTreeMap<String, Vec<u8>>> {
    FILES
        .iter()
        .map(|name| {
            let p = dir.join(name);
            let data = std::fs::read(&p).map_err(|e| {
                Error::Checkpoint(format!("cannot read {}: {e} (is this a run directory?)", p.display()))
            })?;
            Ok((name.to_string(), data))
        })
        .collect()
}

/// The newest complete checkpoint of `run_dir` (by updates) and where it is.
pub fn latest(run_dir: &Path) -> Result<(PathBuf, State)> {
    let mut best: Option<(PathBuf, State)> = None;
    let mut errors = Vec::new();
    for place in places(run_dir) {
        match complete(&place).and_then(|files| parse_state(&place, &files)) {
            Ok(state) => {
                if best.as_ref().is_none_or(|(_, b)| state.updates > b.updates) {
                    best = Some((place, state));
                }
            }
            Err(e) if place.exists() => errors.push(e.to_string()),
            Err(_) => {}
        }
    }
    if let Some(found) = best {
        return Ok(found);
    }
    // Before manifests a checkpoint was three files in checkpoint/.
    let current = dir(run_dir);
    if !current.join(MANIFEST).exists()
        && let Ok(files) = legacy(&current)
    {
        return Ok((current.clone(), parse_state(&current, &files)?));
    }
    Err(Error::Checkpoint(if errors.is_empty() {
        format!("no checkpoint in {} (is this a run directory?)", run_dir.display())
    } else {
        format!("no complete checkpoint in {}: {}", run_dir.display(), errors.join("; "))
    }))
}

fn parse_state(dir: &Path, files: &BTreeMap<String, Vec<u8>>) -> Result<State> {
    serde_json::from_slice(&files["state.json"])
        .map_err(|e| Error::Checkpoint(format!("{}: {e}", dir.join("state.json").display())))
}

/// Loads the newest complete checkpoint of `run_dir` onto `device`.
pub fn load(run_dir: &Path, device: Device) -> Result<(Policy, Adam, State)> {
    let (place, _) = latest(run_dir)?;
    if place != dir(run_dir) {
        tracing::warn!(dir = %place.display(), "checkpoint/ is not complete (a crash while saving): loading this one");
    }
    let files = if place.join(MANIFEST).exists() { complete(&place)? } else { legacy(&place)? };
    let state = parse_state(&place, &files)?;
    let policy = Policy::from_safetensors(&files["policy.safetensors"], device)
        .map_err(|e| Error::Checkpoint(format!("policy.safetensors: {e}")))?;
    // libtorch reads safetensors only from a path; the file was just checked.
    let named = Tensor::read_safetensors(place.join("optimizer.safetensors"))
        .map_err(|e| Error::Checkpoint(format!("optimizer.safetensors: {e}")))?;
    let mut adam = Adam::new(0.0);
    adam.load_state(named, device)?;
    Ok((policy, adam, state))
}

#[cfg(test)]
mod tests {
    use super::*;
    use segdoom_policy::NetworkSpec;

    fn state(updates: u64) -> State {
        State { version: updates + 1, updates, config: "c".into(), rng: Some(updates * 7), ..State::default() }
    }

    fn save_at(dir: &Path, updates: u64, fail_at: u64) -> Result<()> {
        let policy = Policy::new(NetworkSpec::mlp(4, 2), Device::Cpu, updates).unwrap();
        FAIL_AT.with(|f| f.set(fail_at));
        let r = save(dir, &policy, &Adam::new(1e-3), &state(updates));
        FAIL_AT.with(|f| f.set(0));
        r
    }

    /// A crash at every step of `save`, for a first, second and third save:
    /// the newest complete checkpoint is always the one before or the one
    /// being written, and a save after the crash puts things right.
    #[test]
    fn a_crash_at_any_step_leaves_a_complete_checkpoint() {
        let mut failpoints = 0;
        for earlier in 0..3u64 {
            for fail_at in 1.. {
                let tmp = tempfile::tempdir().unwrap();
                let run = tmp.path().join("run");
                for u in 0..earlier {
                    save_at(&run, u, 0).unwrap();
                }
                if save_at(&run, earlier, fail_at).is_ok() {
                    assert_eq!(latest(&run).unwrap().1, state(earlier));
                    break;
                }
                failpoints += 1;
                match latest(&run) {
                    Ok((_, s)) => assert!(
                        s == state(earlier) || (earlier > 0 && s == state(earlier - 1)),
                        "failpoint {fail_at} after {earlier} saves: {s:?}"
                    ),
                    Err(e) => assert_eq!(earlier, 0, "failpoint {fail_at} after {earlier} saves lost them: {e}"),
                }
                let loaded = load(&run, Device::Cpu);
                assert_eq!(loaded.is_ok(), latest(&run).is_ok(), "load takes what latest finds");
                save_at(&run, 10, 0).unwrap();
                assert_eq!(load(&run, Device::Cpu).unwrap().2, state(10), "a later save recovers");
                assert!(!run.join("checkpoint.new").exists());
            }
        }
        assert!(failpoints >= 50, "{failpoints} failpoints");
    }

    #[test]
    fn damaged_files_are_refused_and_the_previous_one_loads() {
        let tmp = tempfile::tempdir().unwrap();
        let run = tmp.path();
        save_at(run, 1, 0).unwrap();
        save_at(run, 2, 0).unwrap();
        assert_eq!(latest(run).unwrap(), (dir(run), state(2)));
        let weights = dir(run).join("policy.safetensors");
        let mut bytes = std::fs::read(&weights).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        std::fs::write(&weights, bytes).unwrap();
        assert_eq!(latest(run).unwrap(), (run.join("checkpoint.prev"), state(1)));
        assert_eq!(load(run, Device::Cpu).unwrap().2, state(1));
        std::fs::remove_dir_all(run.join("checkpoint.prev")).unwrap();
        let e = load(run, Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("not the file its manifest lists"), "{e}");
    }
}
