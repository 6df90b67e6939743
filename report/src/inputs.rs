//! Reading the pipeline directory: which agents it has, where their eval
//! CSVs are, and the evaluation recordings (weapon steps and positions).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use segdoom_proto::v1::CaptureFrame;

use crate::thesis::{AGENTS, Input, MAPS};

/// The agent directories under eval/ and recordings/: the thesis' four in
/// their order, then any others by name. Each is (directory, label,
/// whether it acts on masks).
fn agents(input: &Path) -> Vec<(String, String, bool)> {
    let mut out: Vec<(String, String, bool)> =
        AGENTS.iter().map(|a| (a.dir.to_string(), a.label.to_string(), a.masks)).collect();
    let mut others = std::collections::BTreeSet::new();
    for sub in ["eval", "recordings"] {
        if let Ok(rd) = std::fs::read_dir(input.join(sub)) {
            for e in rd.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if e.path().is_dir() && name != "bots" && !AGENTS.iter().any(|a| a.dir == name) {
                    others.insert(name);
                }
            }
        }
    }
    // An unknown agent may act on masks: it gets RT cells when it has any.
    out.extend(others.into_iter().map(|n| (n.clone(), n, true)));
    out
}

/// What one recording directory gives: weapon steps and positions.
#[derive(Default)]
pub(crate) struct Recording {
    pub(crate) shotgun_steps: f64,
    pub(crate) pistol_steps: f64,
    pub(crate) steps: f64,
    pub(crate) positions: Vec<(f64, f64)>,
}

fn mcap_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| rd.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "mcap")).collect())
        .unwrap_or_default();
    files.sort();
    files
}

fn read_recording(dir: &Path) -> Result<Recording, String> {
    if !dir.is_dir() {
        return Err(format!("no recording at {}", dir.display()));
    }
    let files = mcap_files(dir);
    if files.is_empty() {
        return Err(format!("no .mcap files in {}", dir.display()));
    }
    let logs = segdoom_eplog::read::open_all(&files).map_err(|e| e.to_string())?;
    let mut frames = Vec::new();
    for l in &logs {
        for m in l.of_type("segdoom.v1.CaptureFrame") {
            frames.push(m.decode::<CaptureFrame>().map_err(|e| format!("{}: {e}", l.path.display()))?);
        }
    }
    if frames.is_empty() {
        return Err(format!("{}: no capture frames", dir.display()));
    }
    let positions = frames
        .iter()
        .filter_map(|f| f.game_variables.as_ref())
        .map(|v| (f64::from(v.position_x), f64::from(v.position_y)))
        .collect();
    let eps = segdoom_eplog::stats::episodes(frames);
    // Complete episodes only when there are any: an evaluation stops its
    // other environments mid-episode.
    let chosen: Vec<_> =
        if eps.iter().any(|e| e.complete) { eps.iter().filter(|e| e.complete).collect() } else { eps.iter().collect() };
    let mut r = Recording { positions, ..Recording::default() };
    for e in chosen {
        let n = f64::from(e.length);
        r.shotgun_steps += e.shotgun_share * n;
        r.pistol_steps += e.pistol_share * n;
        r.steps += n;
    }
    Ok(r)
}

/// One evaluation cell: an agent on a map with GT or RT masks.
pub(crate) type Cell = (String, String, Input);

/// The pipeline directory, its agents and the recordings read from it.
pub(crate) struct Inputs {
    pub(crate) root: PathBuf,
    /// (directory, label, whether it acts on masks), see [`agents`].
    pub(crate) agents: Vec<(String, String, bool)>,
    /// Recordings that were read, by cell (or why not).
    pub(crate) recordings: BTreeMap<Cell, Result<Recording, String>>,
}

impl Inputs {
    /// The agents under `root`, and every recording of a known map there.
    pub(crate) fn read(root: &Path) -> Self {
        let mut inputs = Self { root: root.to_path_buf(), agents: agents(root), recordings: BTreeMap::new() };
        let rec_root = root.join("recordings");
        for (agent, _, _) in &inputs.agents {
            for (map, _) in MAPS {
                for input in [Input::Gt, Input::Rt] {
                    let dir = rec_root.join(agent).join(format!("{map}-{}", input.suffix()));
                    if dir.exists() {
                        tracing::info!(dir = %dir.display(), "reading the recording");
                        inputs.recordings.insert((agent.clone(), map.to_string(), input), read_recording(&dir));
                    }
                }
            }
        }
        inputs
    }
    pub(crate) fn eval_csv(&self, agent: &str, map: &str, input: Input) -> PathBuf {
        self.root.join("eval").join(agent).join(format!("{map}-{}.csv", input.suffix()))
    }
    /// `p` relative to the pipeline directory, as the notes name inputs.
    pub(crate) fn rel(&self, p: &Path) -> String {
        p.strip_prefix(&self.root).unwrap_or(p).display().to_string()
    }
    /// The thesis' name of `agent` (an unknown one is its own name).
    pub(crate) fn label(&self, agent: &str) -> String {
        self.agents.iter().find(|(d, _, _)| d == agent).map_or_else(|| agent.to_string(), |(_, l, _)| l.clone())
    }
}
