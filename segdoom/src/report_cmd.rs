//! `segdoom report`: the thesis' tables and figures from a pipeline
//! directory (what `scripts/reproduce` writes), each table with the thesis'
//! own numbers beside ours (DESIGN.md section 5; thesis tab:wpn-usage,
//! tab:iou-cmp, tab:mem-cmp, fig:eval-box and the heatmap appendix).
//!
//! The input layout (documented in `--help` and README.md):
//!
//! ```text
//! IN/eval/<agent>/<map>-gt.csv       segdoom eval --out (ground-truth masks)
//! IN/eval/<agent>/<map>-rt.csv       segdoom eval --segmenter --out (predicted masks)
//! IN/eval/<agent>/<map>-rt.json      segdoom eval --json (its online_miou), optional
//! IN/eval/bots/<map>.csv             segdoom eval --bots-only --out
//! IN/recordings/<agent>/<map>-<gt|rt>/*.mcap   segdoom eval --record
//! IN/segmenter/<map>.json            segdoom segmenter eval --json
//! IN/memory/<map>-<gt|rt>/*.json     segdoom codec bench --json (frame skip 1)
//! IN/manifest.json                   anything (budget, steps...): shown in README.md
//! ```
//!
//! `<agent>` is rgb, ss, ss4 or rgb-ss (other names are reported too, with no
//! thesis numbers); `<map>` is a thesis map name (map1, map1-alt-wall,
//! map1-alt-all, map2, map3). A missing input leaves its cell empty with
//! the reason in the table's notes and README.md; it never fails the report.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use segdoom_common::classes::CLASS_NAMES;
use segdoom_proto::v1::CaptureFrame;

/// `segdoom report` arguments.
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// The pipeline directory: eval/<agent>/<map>-<gt|rt>.csv,
    /// eval/bots/<map>.csv, recordings/<agent>/<map>-<gt|rt>/,
    /// segmenter/<map>.json, memory/<map>-<gt|rt>/*.json (see README.md,
    /// "Reproducing the thesis"). Whatever is missing is reported as missing.
    #[arg(long = "in", value_name = "DIR")]
    input: PathBuf,
    /// Where to write README.md, tables/ and figures/ (created; files there
    /// are replaced).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Tables only: no figures (no Python, recordings read for weapons only).
    #[arg(long)]
    no_figures: bool,
    /// The thesis maps, for the heatmaps' outlines [default: SEGDOOM_MAPS,
    /// else ../shared/maps/segdoom beside the checkout].
    #[arg(long, value_name = "DIR")]
    maps_dir: Option<PathBuf>,
}

/// An agent directory under eval/ and what the thesis calls it.
struct Agent {
    dir: &'static str,
    label: &'static str,
    /// Whether it acts on masks (so has an RT column).
    masks: bool,
}

/// In DESIGN.md section 5's row order.
const AGENTS: [Agent; 4] = [
    Agent { dir: "rgb", label: "PPO RGB", masks: false },
    Agent { dir: "ss", label: "PPO SS", masks: true },
    Agent { dir: "ss4", label: "PPO SS(4)", masks: true },
    Agent { dir: "rgb-ss", label: "PPO RGB+SS", masks: true },
];

/// The thesis maps (segdoom_common::maps::THESIS_MAPS names) and the thesis'
/// labels for them.
const MAPS: [(&str, &str); 5] = [
    ("map1", "Map 1"),
    ("map1-alt-wall", "Map 1 (alt. wall)"),
    ("map1-alt-all", "Map 1 (alt. wall & floor)"),
    ("map2", "Map 2"),
    ("map3", "Map 3"),
];

/// The maps the thesis scored frags on (DESIGN.md section 5, fig:eval-box).
const FRAG_MAPS: [&str; 3] = ["map1", "map2", "map3"];

fn map_label(map: &str) -> String {
    MAPS.iter().find(|(m, _)| *m == map).map_or_else(|| map.to_string(), |(_, l)| (*l).to_string())
}

/// Ground-truth or predicted masks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Input {
    Gt,
    Rt,
}

impl Input {
    fn suffix(self) -> &'static str {
        match self {
            Self::Gt => "gt",
            Self::Rt => "rt",
        }
    }
    fn label(self) -> &'static str {
        match self {
            Self::Gt => "GT",
            Self::Rt => "RT",
        }
    }
}

/// Mean frags over 400 episodes, DESIGN.md section 5: (agent, [GT; 3], [RT; 3])
/// for Map 1, 2, 3; `None` where the thesis has no number (RGB sees no masks).
/// (agent, GT means on Maps 1-3, RT means when the agent sees masks).
type ThesisFrags = (&'static str, [f64; 3], Option<[f64; 3]>);

const THESIS_FRAGS: [ThesisFrags; 4] = [
    ("rgb", [15.25, 17.71, 8.64], None),
    ("ss", [15.20, 15.26, 9.13], Some([14.99, 13.88, 7.79])),
    ("ss4", [15.07, 17.11, 10.90], Some([15.49, 16.50, 10.27])),
    ("rgb-ss", [19.32, 21.53, 9.74], Some([19.15, 21.50, 9.95])),
];

/// The best ZCajun bot's mean frags over 4,000 bot-only episodes (DESIGN.md section 5).
const THESIS_BOTS: [f64; 3] = [9.75, 13.88, 7.56];

fn thesis_frags(agent: &str, map: &str, input: Input) -> Option<f64> {
    let i = FRAG_MAPS.iter().position(|m| *m == map)?;
    let (_, gt, rt) = THESIS_FRAGS.iter().find(|(a, _, _)| *a == agent)?;
    match input {
        Input::Gt => gt.get(i).copied(),
        Input::Rt => rt.and_then(|r| r.get(i).copied()),
    }
}

/// Thesis tab:wpn-usage, in its row order: (agent, map, input, shotgun %,
/// pistol %); shares over pistol + shotgun steps. The RGB agent's rows have
/// no gt/rt (its input has no masks): they are the `gt` cells here.
const THESIS_WEAPONS: [(&str, &str, Input, u32, u32); 20] = [
    ("rgb", "map1", Input::Gt, 79, 21),
    ("rgb", "map1-alt-wall", Input::Gt, 77, 23),
    ("rgb", "map1-alt-all", Input::Gt, 79, 21),
    ("rgb", "map3", Input::Gt, 74, 26),
    ("rgb-ss", "map1", Input::Gt, 83, 17),
    ("rgb-ss", "map1", Input::Rt, 83, 17),
    ("rgb-ss", "map1-alt-wall", Input::Rt, 83, 17),
    ("rgb-ss", "map1-alt-wall", Input::Gt, 83, 17),
    ("rgb-ss", "map1-alt-all", Input::Rt, 82, 18),
    ("rgb-ss", "map1-alt-all", Input::Gt, 82, 18),
    ("rgb-ss", "map3", Input::Gt, 62, 38),
    ("rgb-ss", "map3", Input::Rt, 62, 38),
    ("ss", "map1", Input::Gt, 78, 22),
    ("ss", "map1", Input::Rt, 76, 24),
    ("ss", "map3", Input::Gt, 72, 28),
    ("ss", "map3", Input::Rt, 72, 28),
    ("ss4", "map1", Input::Gt, 71, 29),
    ("ss4", "map1", Input::Rt, 72, 28),
    ("ss4", "map3", Input::Gt, 70, 30),
    ("ss4", "map3", Input::Rt, 69, 31),
];

/// The thesis' recurrent agents (tab:wpn-usage), which segdoom does not train.
const THESIS_RPPO_WEAPONS: [(&str, &str, u32, u32); 4] = [
    ("RPPO(1, SS)", "map1", 36, 64),
    ("RPPO(1, SS)", "map3", 56, 44),
    ("RPPO(1, SS, 2xDR)", "map1", 66, 34),
    ("RPPO(1, SS, 2xDR)", "map3", 59, 41),
];

/// Thesis tab:iou-cmp: (map, thesis row name, mIoU, per class in
/// CLASS_NAMES order; NaN where the class never appeared).
const THESIS_IOU: [(&str, &str, f64, [f64; 13]); 5] = [
    ("map1", "1", 0.846, [0.994, 0.979, 0.657, 0.703, 0.326, 0.380, 0.294, 0.667, 0.552, 0.676, 0.803, 0.753, 0.957]),
    (
        "map1-alt-wall",
        "1w",
        0.777,
        [0.983, 0.944, 0.622, 0.526, 0.155, 0.388, 0.274, 0.706, 0.560, 0.654, 0.770, 0.622, 0.955],
    ),
    (
        "map1-alt-all",
        "1wf",
        0.717,
        [0.982, 0.945, 0.635, 0.341, 0.085, 0.370, 0.241, 0.673, 0.536, 0.612, 0.779, 0.607, 0.954],
    ),
    (
        "map2",
        "2",
        0.693,
        [0.982, 0.970, 0.558, 0.509, 0.112, 0.236, f64::NAN, 0.445, 0.160, 0.416, 0.720, 0.666, 0.967],
    ),
    (
        "map3",
        "3",
        0.683,
        [0.981, 0.908, 0.510, 0.290, 0.032, 0.320, 0.117, f64::NAN, 0.260, 0.583, 0.550, 0.662, 0.952],
    ),
];

/// Thesis tab:mem-cmp's columns, and which codec bench row is ours for each:
/// (column, kind, codec, source).
const MEMORY_COLUMNS: [(&str, &str, &str, &str); 5] = [
    ("RGB", "rgb", "raw", "segdoom"),
    ("RGB (RLE)", "rgb", "numpy rle", "thesis"),
    ("SS", "mask", "raw", "segdoom"),
    ("SS (RLE)", "mask", "numpy rle", "thesis"),
    ("SS (RLE-EX)", "mask", "numpy rle-ex", "thesis"),
];

/// Thesis tab:mem-cmp as printed: (map, input, the five columns' cells).
const THESIS_MEMORY: [(&str, Input, [&str; 5]); 6] = [
    ("map1", Input::Gt, ["11GB", "17GB (156.8%)", "3.6GB (33.3%)", "151MB (1.4%)", "126MB (1.2%)"]),
    ("map1", Input::Rt, ["11GB", "17GB (156.6%)", "3.6GB (33.3%)", "135MB (1.3%)", "113MB (1.0%)"]),
    ("map2", Input::Gt, ["11GB", "16GB (150.8%)", "3.5GB (33.3%)", "172MB (1.6%)", "143MB (1.4%)"]),
    ("map2", Input::Rt, ["11GB", "16GB (150.6%)", "3.5GB (33.3%)", "155MB (1.5%)", "129MB (1.2%)"]),
    ("map3", Input::Gt, ["11GB", "16GB (141.6%)", "3.7GB (33.3%)", "137MB (1.2%)", "114MB (1.0%)"]),
    ("map3", Input::Rt, ["11GB", "16GB (140.3%)", "3.7GB (33.3%)", "145MB (1.3%)", "121MB (1.1%)"]),
];

/// Frames in the thesis' 20 episodes without frame skip: "95K to 100K
/// samples" per map (thesis, tab:iou-cmp's text), and 11 GB of 256x144 RGB
/// (110,592 B a frame) is ~99.5K frames. Our per-frame bytes are scaled to it.
const THESIS_FRAMES_20_EPISODES: f64 = 100_000.0;

/// What could not be filled, and why.
#[derive(Default)]
struct Missing(Vec<(&'static str, String, String)>);

impl Missing {
    fn add(&mut self, table: &'static str, cell: impl Into<String>, why: impl Into<String>) {
        self.0.push((table, cell.into(), why.into()));
    }
    fn of(&self, table: &str) -> impl Iterator<Item = &(&'static str, String, String)> {
        self.0.iter().filter(move |(t, _, _)| *t == table)
    }
}

/// A table in Markdown and CSV.
struct Table {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Table {
    fn new(header: &[&str]) -> Self {
        Self { header: header.iter().map(|s| (*s).to_string()).collect(), rows: Vec::new() }
    }
    fn push(&mut self, row: Vec<String>) {
        self.rows.push(row);
    }
    fn markdown(&self) -> String {
        let esc = |s: &str| s.replace('|', "\\|");
        let mut out = format!("| {} |\n", self.header.iter().map(|h| esc(h)).collect::<Vec<_>>().join(" | "));
        let _ = writeln!(out, "|{}", "---|".repeat(self.header.len()));
        for r in &self.rows {
            let _ = writeln!(out, "| {} |", r.iter().map(|c| esc(c)).collect::<Vec<_>>().join(" | "));
        }
        out
    }
    fn csv(&self) -> String {
        let quote = |s: &str| {
            if s.contains([',', '"', '\n', '\r']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() }
        };
        let line = |r: &[String]| r.iter().map(|c| quote(c)).collect::<Vec<_>>().join(",");
        let mut out = line(&self.header);
        out.push('\n');
        for r in &self.rows {
            out.push_str(&line(r));
            out.push('\n');
        }
        out
    }
}

/// A CSV file with a header: column names and rows of fields (the eval CSVs
/// have no quoted fields: ids are sanitised of commas).
struct Csv {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Csv {
    fn read(path: &Path) -> Result<Self, String> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err("not found".into()),
            Err(e) => return Err(format!("cannot read it: {e}")),
        };
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        let header: Vec<String> = lines.next().ok_or("empty file")?.split(',').map(|s| s.trim().to_string()).collect();
        let rows = lines.map(|l| l.split(',').map(|s| s.trim().to_string()).collect()).collect();
        Ok(Self { header, rows })
    }

    /// The numbers of column `name` (rows where it does not parse are left out).
    fn column(&self, name: &str) -> Result<Vec<f64>, String> {
        let i = self.header.iter().position(|h| h == name).ok_or_else(|| format!("no {name:?} column"))?;
        Ok(self.rows.iter().filter_map(|r| r.get(i)?.parse::<f64>().ok()).filter(|v| v.is_finite()).collect())
    }
}

/// Frags per episode of one evaluation CSV, or why there are none.
fn frags_of(path: &Path) -> Result<Vec<f64>, String> {
    let v = Csv::read(path)?.column("frags")?;
    if v.is_empty() {
        return Err("no episodes in it".into());
    }
    Ok(v)
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
}

fn stderr(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return 0.0;
    }
    let m = mean(v);
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64;
    (var / v.len() as f64).sqrt()
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    match s.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => s[n / 2],
        n => (s[n / 2 - 1] + s[n / 2]) / 2.0,
    }
}

fn num(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        Some(_) => "NaN".into(),
        None => String::new(),
    }
}

/// The agent directories under eval/ and recordings/: the thesis' four in
/// their order, then any others by name.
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
struct Recording {
    shotgun_steps: f64,
    pistol_steps: f64,
    steps: f64,
    positions: Vec<(f64, f64)>,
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
type Cell = (String, String, Input);

struct Inputs {
    root: PathBuf,
    agents: Vec<(String, String, bool)>,
    /// Recordings that were read, by cell (or why not).
    recordings: BTreeMap<Cell, Result<Recording, String>>,
}

impl Inputs {
    fn eval_csv(&self, agent: &str, map: &str, input: Input) -> PathBuf {
        self.root.join("eval").join(agent).join(format!("{map}-{}.csv", input.suffix()))
    }
    fn rel(&self, p: &Path) -> String {
        p.strip_prefix(&self.root).unwrap_or(p).display().to_string()
    }
    fn label(&self, agent: &str) -> String {
        self.agents.iter().find(|(d, _, _)| d == agent).map_or_else(|| agent.to_string(), |(_, l, _)| l.clone())
    }
}

/// Runs `segdoom report`.
pub fn report(args: ReportArgs) -> anyhow::Result<()> {
    if !args.input.is_dir() {
        bail!("--in {}: not a directory (scripts/reproduce --out DIR writes one)", args.input.display());
    }
    let tables = args.out.join("tables");
    let figures = args.out.join("figures");
    for d in [&tables, &figures] {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let mut inputs = Inputs { root: args.input.clone(), agents: agents(&args.input), recordings: BTreeMap::new() };
    let rec_root = args.input.join("recordings");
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
    let mut missing = Missing::default();
    let mut written = Vec::new();
    let (frags_md, frags_csv, box_spec) = frags_table(&inputs, &mut missing);
    written.push(write_table(&tables, "frags", FRAGS_ABOUT, &frags_md, &frags_csv, &missing, "frags")?);
    let (md, csv) = weapons_table(&inputs, &mut missing);
    written.push(write_table(&tables, "weapons", WEAPONS_ABOUT, &md, &csv, &missing, "weapons")?);
    let (md, csv) = miou_table(&inputs, &mut missing);
    written.push(write_table(&tables, "miou", MIOU_ABOUT, &md, &csv, &missing, "miou")?);
    let (md, csv) = memory_table(&inputs, &mut missing);
    written.push(write_table(&tables, "memory", MEMORY_ABOUT, &md, &csv, &missing, "memory")?);
    let figure_result = if args.no_figures {
        Ok(Vec::new())
    } else {
        draw_figures(&inputs, &figures, box_spec, args.maps_dir.as_deref(), &mut missing)
    };
    let readme = readme(&inputs, &written, figure_result.as_ref().ok(), &missing, args.no_figures);
    let path = args.out.join("README.md");
    std::fs::write(&path, readme).with_context(|| format!("cannot write {}", path.display()))?;
    let figs = figure_result?;
    tracing::info!(
        out = %args.out.display(),
        tables = written.len(),
        figures = figs.len(),
        missing = missing.0.len(),
        "report written"
    );
    Ok(())
}

const FRAGS_ABOUT: &str = "Mean frags per episode (the thesis' score: deterministic policy, final frag count; \
DESIGN.md section 5, thesis fig:eval-box). GT: acting on ground-truth masks; RT: on masks our segmentation model \
predicted during play. The bots row is the best of 9 ZCajun bots per bot-only episode (`segdoom eval --bots-only`). \
Each cell: ours as mean ± standard error (episodes), then the thesis' mean over 400 episodes (bots: 4,000).";

const WEAPONS_ABOUT: &str = "Weapon usage (thesis tab:wpn-usage): the share of steps with the shotgun \
(SELECTED_WEAPON 3) and with the pistol (2), over the steps with either, so each row sums to 100. Rows in the \
thesis' order, then cells the thesis did not report. Counted from the evaluation recordings (capture frames, \
complete episodes); where a cell has no recording, from the evaluation CSV's shotgun_share, a share of all \
steps, with the pistol as the rest (marked `csv`).";

const MIOU_ABOUT: &str = "Segmentation IoU per class and mIoU (thesis tab:iou-cmp) of our model, trained on \
Map 1 recordings, scored (`segdoom segmenter eval`) on recordings of the RGB+SS agent's play on each map, as the \
thesis measured on 20 episodes of its RGB+SS agent. Our mIoU is the mean over the classes present (NaN: never \
present). The thesis' per-class values do not average to its mIoU (Map 1: 0.672 against 0.846), a quirk of its \
code (DESIGN.md section 5). `online` is the mean online mIoU the RT evaluation of the RGB+SS agent reported \
(`segdoom eval --segmenter`), when there is one.";

const MEMORY_ABOUT: &str = "Memory to store 20 episodes of play without frame skip (thesis tab:mem-cmp): \
per-frame bytes of every codec (`segdoom codec bench`) measured on frames recorded from the trained RGB+SS agent \
at frame skip 1, scaled to the thesis' ~100,000 frames per 20 episodes (\"95K to 100K samples\"), in decimal \
GB/MB as the thesis printed. Percentages are of raw RGB. The thesis' columns first (ours, then the thesis'), \
then every codec we measured. The thesis' frames were 256x144; at another size (the smoke and short budgets \
play 160x120) bytes scale with the pixels, so compare the percentages. RGB (RLE) is the thesis' numpy RLE on \
each RGB frame flattened as stored (height, width, channel): every run costs a value and two indices, so where \
colour runs are short it takes more than raw RGB, and its percentage also depends on the frame size (run lengths, \
and 2-byte indices below 65,536 values a frame, 4-byte above).";

type FragsOut = (Table, Table, Vec<BoxPlot>);

/// A box-and-whisker figure of one map.
#[derive(serde::Serialize)]
struct BoxPlot {
    map: String,
    title: String,
    out: String,
    series: Vec<BoxSeries>,
}

#[derive(serde::Serialize)]
struct BoxSeries {
    label: String,
    kind: &'static str,
    values: Vec<f64>,
    thesis_mean: Option<f64>,
}

fn frags_table(inputs: &Inputs, missing: &mut Missing) -> FragsOut {
    // Alternative Map 1 textures get columns only when there is something to
    // show: the thesis scored frags on Maps 1-3 only.
    let mut maps: Vec<&str> = FRAG_MAPS.to_vec();
    for (m, _) in MAPS {
        if !maps.contains(&m)
            && inputs
                .agents
                .iter()
                .any(|(a, _, _)| [Input::Gt, Input::Rt].iter().any(|&i| inputs.eval_csv(a, m, i).exists()))
        {
            maps.push(m);
        }
    }
    let mut header = vec!["agent".to_string(), "input".to_string()];
    header.extend(maps.iter().map(|m| map_label(m)));
    let mut md = Table { header, rows: Vec::new() };
    let mut csv = Table::new(&[
        "agent",
        "map",
        "input",
        "episodes",
        "frags_mean",
        "frags_stderr",
        "frags_median",
        "frags_max",
        "thesis_frags_mean",
        "status",
    ]);
    let mut boxes: Vec<BoxPlot> = FRAG_MAPS
        .iter()
        .map(|m| BoxPlot {
            map: (*m).to_string(),
            title: format!("{}: frags per episode", map_label(m)),
            out: format!("box-{m}.png"),
            series: Vec::new(),
        })
        .collect();
    let cell_text = |v: &Result<Vec<f64>, String>, thesis: Option<f64>| {
        let t = thesis.map_or_else(|| "thesis —".to_string(), |t| format!("thesis {t:.2}"));
        match v {
            Ok(v) => format!("{:.2} ± {:.2} ({}) · {t}", mean(v), stderr(v), v.len()),
            Err(_) => format!("missing · {t}"),
        }
    };
    let mut record = |agent: &str,
                      label: &str,
                      input: &str,
                      map: &str,
                      path: &Path,
                      v: &Result<Vec<f64>, String>,
                      thesis: Option<f64>,
                      missing: &mut Missing| {
        let rel = inputs.rel(path);
        let (n, m, se, med, max, status) = match v {
            Ok(v) => (
                v.len().to_string(),
                format!("{:.4}", mean(v)),
                format!("{:.4}", stderr(v)),
                format!("{:.2}", median(v)),
                format!("{:.0}", v.iter().copied().fold(f64::NEG_INFINITY, f64::max)),
                "ok".to_string(),
            ),
            Err(why) => {
                let input = if input.is_empty() { String::new() } else { format!(" {input}") };
                missing.add("frags", format!("{label}{input} on {}", map_label(map)), format!("{rel}: {why}"));
                (String::new(), String::new(), String::new(), String::new(), String::new(), format!("missing: {why}"))
            }
        };
        let input = if input.is_empty() { "bots" } else { input };
        csv.push(vec![agent.into(), map.into(), input.into(), n, m, se, med, max, num(thesis, 2), status]);
    };
    // The bots.
    let mut row = vec!["best ZCajun bot".to_string(), "—".to_string()];
    for (i, map) in maps.iter().enumerate() {
        let path = inputs.root.join("eval").join("bots").join(format!("{map}.csv"));
        if !FRAG_MAPS.contains(map) && !path.exists() {
            // The thesis ran its bot baseline on Maps 1-3 only: nothing is missing.
            row.push("— (bots ran on Maps 1-3)".into());
            continue;
        }
        let v = frags_of(&path);
        let thesis = THESIS_BOTS.get(i).copied();
        record("bots", "best ZCajun bot", "", map, &path, &v, thesis, missing);
        row.push(cell_text(&v, thesis));
        if let (Some(b), Ok(v)) = (boxes.iter_mut().find(|b| b.map == *map), &v) {
            b.series.push(BoxSeries {
                label: "ZCajun bots".into(),
                kind: "bots",
                values: v.clone(),
                thesis_mean: thesis,
            });
        }
    }
    md.push(row);
    for (agent, label, masks) in &inputs.agents {
        let known = AGENTS.iter().any(|a| a.dir == agent);
        let any = maps.iter().any(|m| [Input::Gt, Input::Rt].iter().any(|&i| inputs.eval_csv(agent, m, i).exists()));
        if !known && !any {
            continue;
        }
        let inputs_of: &[Input] = if *masks { &[Input::Gt, Input::Rt] } else { &[Input::Gt] };
        for &input in inputs_of {
            let shown = if *masks { input.label() } else { "—" };
            let mut row = vec![label.clone(), shown.to_string()];
            for map in &maps {
                let path = inputs.eval_csv(agent, map, input);
                let v = frags_of(&path);
                let thesis = thesis_frags(agent, map, input);
                record(agent, label, input.suffix(), map, &path, &v, thesis, missing);
                row.push(cell_text(&v, thesis));
                if let (Some(b), Ok(v)) = (boxes.iter_mut().find(|b| b.map == *map), &v) {
                    let name = if *masks { format!("{label} {}SS", input.label()) } else { label.clone() };
                    b.series.push(BoxSeries {
                        label: name,
                        kind: input.suffix(),
                        values: v.clone(),
                        thesis_mean: thesis,
                    });
                }
            }
            md.push(row);
        }
    }
    (md, csv, boxes)
}

/// Shotgun and pistol percent of a cell, its steps, and where they came from.
fn weapon_cell(inputs: &Inputs, agent: &str, map: &str, input: Input) -> Result<(f64, f64, f64, &'static str), String> {
    let key = (agent.to_string(), map.to_string(), input);
    let rec_why = match inputs.recordings.get(&key) {
        Some(Ok(r)) if r.shotgun_steps + r.pistol_steps > 0.0 => {
            let both = r.shotgun_steps + r.pistol_steps;
            return Ok((100.0 * r.shotgun_steps / both, 100.0 * r.pistol_steps / both, r.steps, "recording"));
        }
        Some(Ok(_)) => "the recording has no pistol or shotgun steps".to_string(),
        Some(Err(why)) => why.clone(),
        None => "no recording".to_string(),
    };
    let path = inputs.eval_csv(agent, map, input);
    let csv = Csv::read(&path).map_err(|why| format!("{rec_why}; {}: {why}", inputs.rel(&path)))?;
    let share = csv.column("shotgun_share").map_err(|why| format!("{rec_why}; {}: {why}", inputs.rel(&path)))?;
    let length = csv.column("length").unwrap_or_default();
    if share.is_empty() {
        return Err(format!("{rec_why}; {}: no episodes", inputs.rel(&path)));
    }
    // Weighted by episode length when every row has one, as shares of steps.
    let (s, n) = if length.len() == share.len() {
        (share.iter().zip(&length).map(|(s, l)| s * l).sum::<f64>(), length.iter().sum::<f64>())
    } else {
        (share.iter().sum::<f64>(), share.len() as f64)
    };
    let pct = if n > 0.0 { 100.0 * s / n } else { 0.0 };
    Ok((pct, 100.0 - pct, if length.len() == share.len() { n } else { f64::NAN }, "csv"))
}

/// A weapons row: agent, map, input and the thesis' (shotgun %, pistol %).
type WeaponRow = (String, String, Input, Option<(u32, u32)>);

fn weapons_table(inputs: &Inputs, missing: &mut Missing) -> (Table, Table) {
    let mut md = Table::new(&[
        "RL agent",
        "map",
        "shotgun %",
        "pistol %",
        "thesis shotgun %",
        "thesis pistol %",
        "steps",
        "from",
    ]);
    let mut csv = Table::new(&[
        "agent",
        "map",
        "input",
        "shotgun_pct",
        "pistol_pct",
        "steps",
        "source",
        "thesis_shotgun_pct",
        "thesis_pistol_pct",
        "status",
    ]);
    let mut cells: Vec<WeaponRow> =
        THESIS_WEAPONS.iter().map(|(a, m, i, s, p)| ((*a).to_string(), (*m).to_string(), *i, Some((*s, *p)))).collect();
    // Cells we measured that the thesis did not report.
    for (agent, _, masks) in &inputs.agents {
        for (map, _) in MAPS {
            for input in [Input::Gt, Input::Rt] {
                if input == Input::Rt && !masks {
                    continue;
                }
                let have = inputs.recordings.contains_key(&(agent.clone(), map.to_string(), input))
                    || inputs.eval_csv(agent, map, input).exists();
                if have && !cells.iter().any(|(a, m, i, _)| a == agent && m == map && *i == input) {
                    cells.push((agent.clone(), map.to_string(), input, None));
                }
            }
        }
    }
    for (agent, map, input, thesis) in cells {
        let masks = inputs.agents.iter().find(|(a, _, _)| *a == agent).is_none_or(|(_, _, m)| *m);
        let label = inputs.label(&agent);
        let where_ = if masks { format!("{}, {}", map_label(&map), input.suffix()) } else { map_label(&map) };
        let (ts, tp) = thesis.map_or((String::new(), String::new()), |(s, p)| (s.to_string(), p.to_string()));
        match weapon_cell(inputs, &agent, &map, input) {
            Ok((s, p, n, from)) => {
                md.push(vec![
                    label,
                    where_,
                    format!("{s:.0}"),
                    format!("{p:.0}"),
                    ts.clone(),
                    tp.clone(),
                    num(Some(n), 0),
                    from.into(),
                ]);
                csv.push(vec![
                    agent,
                    map,
                    input.suffix().into(),
                    format!("{s:.2}"),
                    format!("{p:.2}"),
                    num(Some(n), 0),
                    from.into(),
                    ts,
                    tp,
                    "ok".into(),
                ]);
            }
            Err(why) => {
                missing.add("weapons", format!("{label} on {where_}"), why.clone());
                md.push(vec![
                    label,
                    where_,
                    "missing".into(),
                    "missing".into(),
                    ts.clone(),
                    tp.clone(),
                    String::new(),
                    String::new(),
                ]);
                csv.push(vec![
                    agent,
                    map,
                    input.suffix().into(),
                    String::new(),
                    String::new(),
                    String::new(),
                    String::new(),
                    ts,
                    tp,
                    format!("missing: {why}"),
                ]);
            }
        }
    }
    for (agent, map, s, p) in THESIS_RPPO_WEAPONS {
        let why = "not reproduced: segdoom trains PPO, not the thesis' recurrent PPO";
        md.push(vec![
            agent.into(),
            format!("{}, gt", map_label(map)),
            "—".into(),
            "—".into(),
            s.to_string(),
            p.to_string(),
            String::new(),
            why.into(),
        ]);
        csv.push(vec![
            agent.into(),
            map.into(),
            "gt".into(),
            String::new(),
            String::new(),
            String::new(),
            String::new(),
            s.to_string(),
            p.to_string(),
            why.into(),
        ]);
    }
    (md, csv)
}

/// Our IoU row of one map from `segmenter eval --json`: (frames, mIoU, per class).
/// Frames scored, mIoU, and IoU per class in CLASS_NAMES order.
type IouScores = (u64, Option<f64>, Vec<Option<f64>>);

fn iou_of(path: &Path) -> Result<IouScores, String> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err("not found".into()),
        Err(e) => return Err(format!("cannot read it: {e}")),
    };
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("not JSON: {e}"))?;
    let frames = v["frames"].as_u64().unwrap_or(0);
    let miou = v["miou"].as_f64();
    // `iou` is [[name, value|null], ...] (serde's tuples) or {name: value}.
    let by_name: BTreeMap<String, Option<f64>> = match &v["iou"] {
        serde_json::Value::Array(a) => a
            .iter()
            .filter_map(|p| Some((p.get(0)?.as_str()?.to_string(), p.get(1).and_then(serde_json::Value::as_f64))))
            .collect(),
        serde_json::Value::Object(o) => o.iter().map(|(k, v)| (k.clone(), v.as_f64())).collect(),
        _ => return Err("no \"iou\" per class in it".into()),
    };
    Ok((frames, miou, CLASS_NAMES.iter().map(|c| by_name.get(*c).copied().flatten()).collect()))
}

fn online_miou(inputs: &Inputs, map: &str) -> Option<f64> {
    let path = inputs.root.join("eval").join("rgb-ss").join(format!("{map}-rt.json"));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()?;
    v["online_miou"].as_f64()
}

fn miou_table(inputs: &Inputs, missing: &mut Missing) -> (Table, Table) {
    let mut header: Vec<&str> = vec!["map", "source", "frames", "mIoU"];
    header.extend(CLASS_NAMES);
    header.push("online mIoU");
    let mut md = Table::new(&header);
    let mut csv_header: Vec<String> =
        vec!["map".into(), "thesis_row".into(), "source".into(), "frames".into(), "miou".into()];
    csv_header.extend(CLASS_NAMES.iter().map(|c| c.to_lowercase().replace('/', "_")));
    csv_header.push("online_miou".into());
    csv_header.push("status".into());
    let mut csv = Table { header: csv_header, rows: Vec::new() };
    for (map, row_name, thesis_miou, thesis_iou) in THESIS_IOU {
        let path = inputs.root.join("segmenter").join(format!("{map}.json"));
        let online = online_miou(inputs, map);
        let label = format!("{row_name} ({})", map_label(map));
        match iou_of(&path) {
            Ok((frames, miou, iou)) => {
                let mut r = vec![label.clone(), "ours".into(), frames.to_string(), num(miou, 3)];
                r.extend(iou.iter().map(|v| v.map_or_else(|| "NaN".into(), |v| format!("{v:.3}"))));
                r.push(num(online, 3));
                md.push(r);
                let mut c = vec![map.into(), row_name.into(), "ours".into(), frames.to_string(), num(miou, 4)];
                c.extend(iou.iter().map(|v| v.map_or_else(|| "NaN".into(), |v| format!("{v:.4}"))));
                c.push(num(online, 4));
                c.push("ok".into());
                csv.push(c);
            }
            Err(why) => {
                missing.add("miou", format!("ours on {}", map_label(map)), format!("{}: {why}", inputs.rel(&path)));
                let mut r = vec![label.clone(), "ours".into(), String::new(), "missing".into()];
                r.extend(CLASS_NAMES.iter().map(|_| String::new()));
                r.push(num(online, 3));
                md.push(r);
                let mut c = vec![map.into(), row_name.into(), "ours".into(), String::new(), String::new()];
                c.extend(CLASS_NAMES.iter().map(|_| String::new()));
                c.push(num(online, 4));
                c.push(format!("missing: {why}"));
                csv.push(c);
            }
        }
        let cell = |v: f64| if v.is_nan() { "NaN".to_string() } else { format!("{v:.3}") };
        let mut r = vec![label, "thesis".into(), "~95-100k".into(), format!("{thesis_miou:.3}")];
        r.extend(thesis_iou.iter().map(|&v| cell(v)));
        r.push(String::new());
        md.push(r);
        let mut c = vec![map.into(), row_name.into(), "thesis".into(), String::new(), format!("{thesis_miou:.3}")];
        c.extend(thesis_iou.iter().map(|&v| cell(v)));
        c.push(String::new());
        c.push("thesis".into());
        csv.push(c);
    }
    (md, csv)
}

/// One codec's mean bytes per frame over a cell's bench files.
#[derive(Debug, Clone)]
struct CodecRow {
    kind: String,
    codec: String,
    source: String,
    bytes_per_frame: f64,
    percent_of_rgb: f64,
    encode_fps: f64,
    decode_fps: f64,
}

/// The codec rows of `memory/<cell>/*.json` (or `memory/<cell>.json`),
/// weighted by each file's frames, and the frames measured.
fn memory_of(root: &Path, map: &str, input: Input) -> Result<(Vec<CodecRow>, u64, String), String> {
    let dir = root.join("memory").join(format!("{map}-{}", input.suffix()));
    let single = root.join("memory").join(format!("{map}-{}.json", input.suffix()));
    let mut files: Vec<PathBuf> = if dir.is_dir() {
        std::fs::read_dir(&dir)
            .map(|rd| rd.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "json")).collect())
            .unwrap_or_default()
    } else if single.is_file() {
        vec![single]
    } else {
        return Err(format!("neither memory/{map}-{0}/ nor memory/{map}-{0}.json exists", input.suffix()));
    };
    files.sort();
    if files.is_empty() {
        return Err(format!("no codec bench JSON in {}", dir.display()));
    }
    // (kind, codec, source) -> (sum bytes, sum pct*frames, fps sums, frames)
    let mut acc: BTreeMap<(String, String, String), [f64; 5]> = BTreeMap::new();
    let mut total = 0u64;
    let mut size = String::new();
    for f in &files {
        let text = std::fs::read_to_string(f).map_err(|e| format!("{}: {e}", f.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| format!("{}: not JSON: {e}", f.display()))?;
        let n = v["frames"].as_u64().unwrap_or(0);
        let Some(rows) = v["rows"].as_array() else { return Err(format!("{}: no \"rows\"", f.display())) };
        if n == 0 {
            continue;
        }
        total += n;
        if let (Some(w), Some(h)) = (v["width"].as_u64(), v["height"].as_u64()) {
            size = format!("{w}x{h}");
        }
        let w = n as f64;
        for r in rows {
            let s = |k: &str| r[k].as_str().unwrap_or("").to_string();
            let x = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
            let a = acc.entry((s("kind"), s("codec"), s("source"))).or_insert([0.0; 5]);
            a[0] += x("bytes_per_frame") * w;
            a[1] += x("percent_of_rgb") * w;
            a[2] += x("encode_fps") * w;
            a[3] += x("decode_fps") * w;
            a[4] += w;
        }
    }
    if total == 0 {
        return Err("the codec bench files hold no frames".into());
    }
    let rows = acc
        .into_iter()
        .map(|((kind, codec, source), a)| CodecRow {
            kind,
            codec,
            source,
            bytes_per_frame: a[0] / a[4],
            percent_of_rgb: a[1] / a[4],
            encode_fps: a[2] / a[4],
            decode_fps: a[3] / a[4],
        })
        .collect();
    Ok((rows, total, size))
}

/// Bytes as the thesis printed them (decimal GB or MB).
fn human(bytes: f64) -> String {
    if bytes >= 1e9 {
        format!("{:.1}GB", bytes / 1e9)
    } else if bytes >= 1e6 {
        format!("{:.0}MB", bytes / 1e6)
    } else if bytes >= 1e3 {
        format!("{:.0}kB", bytes / 1e3)
    } else {
        format!("{bytes:.0}B")
    }
}

fn memory_table(inputs: &Inputs, missing: &mut Missing) -> (String, Table) {
    let mut thesis_layout =
        Table::new(&["Map", "RGB", "RGB (RLE)", "SS", "SS (RLE)", "SS (RLE-EX)", "frames measured"]);
    let mut every =
        Table::new(&["Map", "kind", "codec", "source", "bytes/frame", "% of RGB", "20 episodes", "encode fps"]);
    let mut csv = Table::new(&[
        "map",
        "input",
        "kind",
        "codec",
        "source",
        "frames_measured",
        "bytes_per_frame",
        "percent_of_rgb",
        "bytes_20_episodes",
        "encode_fps",
        "decode_fps",
        "thesis_column",
        "thesis_20_episodes",
        "status",
    ]);
    for (map, input, thesis) in THESIS_MEMORY {
        let label = format!("{} ({})", map.trim_start_matches("map"), input.label());
        match memory_of(&inputs.root, map, input) {
            Ok((rows, frames, size)) => {
                let mut r = vec![label.clone()];
                for (i, (col, kind, codec, source)) in MEMORY_COLUMNS.iter().enumerate() {
                    let t = thesis.get(i).copied().unwrap_or("");
                    match rows.iter().find(|c| c.kind == *kind && c.codec == *codec && c.source == *source) {
                        Some(c) => r.push(format!(
                            "{} ({:.1}%) · thesis {t}",
                            human(c.bytes_per_frame * THESIS_FRAMES_20_EPISODES),
                            c.percent_of_rgb
                        )),
                        None => {
                            let why = format!("no {kind} {codec} ({source}) row in the codec bench output");
                            missing.add("memory", format!("{col} on {label}"), why);
                            r.push(format!("not measured · thesis {t}"));
                        }
                    }
                }
                r.push(if size.is_empty() { frames.to_string() } else { format!("{frames} of {size}") });
                thesis_layout.push(r);
                for c in &rows {
                    let thesis_col = MEMORY_COLUMNS
                        .iter()
                        .position(|(_, k, co, s)| c.kind == *k && c.codec == *co && c.source == *s);
                    let (tc, tv) = thesis_col.map_or((String::new(), String::new()), |i| {
                        (
                            MEMORY_COLUMNS.get(i).map_or("", |m| m.0).to_string(),
                            thesis.get(i).copied().unwrap_or("").to_string(),
                        )
                    });
                    let per20 = c.bytes_per_frame * THESIS_FRAMES_20_EPISODES;
                    every.push(vec![
                        label.clone(),
                        c.kind.clone(),
                        c.codec.clone(),
                        c.source.clone(),
                        format!("{:.1}", c.bytes_per_frame),
                        format!("{:.2}", c.percent_of_rgb),
                        human(per20),
                        format!("{:.0}", c.encode_fps),
                    ]);
                    csv.push(vec![
                        map.into(),
                        input.suffix().into(),
                        c.kind.clone(),
                        c.codec.clone(),
                        c.source.clone(),
                        frames.to_string(),
                        format!("{:.2}", c.bytes_per_frame),
                        format!("{:.4}", c.percent_of_rgb),
                        format!("{per20:.0}"),
                        format!("{:.1}", c.encode_fps),
                        format!("{:.1}", c.decode_fps),
                        tc,
                        tv,
                        "ok".into(),
                    ]);
                }
            }
            Err(why) => {
                missing.add("memory", format!("every codec on {label}"), why.clone());
                let mut r = vec![label.clone()];
                r.extend(thesis.iter().map(|t| format!("missing · thesis {t}")));
                r.push(String::new());
                thesis_layout.push(r);
                for (i, (col, kind, codec, source)) in MEMORY_COLUMNS.iter().enumerate() {
                    csv.push(vec![
                        map.into(),
                        input.suffix().into(),
                        (*kind).into(),
                        (*codec).into(),
                        (*source).into(),
                        String::new(),
                        String::new(),
                        String::new(),
                        String::new(),
                        String::new(),
                        String::new(),
                        (*col).into(),
                        thesis.get(i).copied().unwrap_or("").into(),
                        format!("missing: {why}"),
                    ]);
                }
            }
        }
    }
    let md = format!(
        "### In the thesis' layout (ours · thesis)\n\n{}\n### Every codec measured\n\n{}",
        thesis_layout.markdown(),
        every.markdown()
    );
    (md, csv)
}

/// What `write_table` wrote: (name, md path, csv path).
type Written = (String, PathBuf, PathBuf);

trait Markdown {
    fn md(&self) -> String;
}

impl Markdown for Table {
    fn md(&self) -> String {
        self.markdown()
    }
}

impl Markdown for String {
    fn md(&self) -> String {
        self.clone()
    }
}

fn write_table(
    dir: &Path,
    name: &str,
    about: &str,
    md: &dyn Markdown,
    csv: &Table,
    missing: &Missing,
    key: &str,
) -> anyhow::Result<Written> {
    let mut text = format!("# {}\n\n{about}\n\n{}", title(name), md.md());
    let gaps: Vec<_> = missing.of(key).collect();
    if !gaps.is_empty() {
        text.push_str("\n## Missing\n\n");
        for (_, cell, why) in gaps {
            let _ = writeln!(text, "- {cell}: {why}");
        }
    }
    let md_path = dir.join(format!("{name}.md"));
    let csv_path = dir.join(format!("{name}.csv"));
    std::fs::write(&md_path, text).with_context(|| format!("cannot write {}", md_path.display()))?;
    std::fs::write(&csv_path, csv.csv()).with_context(|| format!("cannot write {}", csv_path.display()))?;
    Ok((name.to_string(), md_path, csv_path))
}

fn title(name: &str) -> &'static str {
    match name {
        "frags" => "Frags per episode (DESIGN.md section 5, thesis fig:eval-box)",
        "weapons" => "Weapon usage (thesis tab:wpn-usage)",
        "miou" => "Segmentation IoU (thesis tab:iou-cmp)",
        "memory" => "Memory of 20 episodes (thesis tab:mem-cmp)",
        _ => "Table",
    }
}

const REPORT_PY: &str = include_str!("../../python/plots/report.py");

#[derive(serde::Serialize)]
struct HeatmapGrid {
    out: String,
    rows: Vec<String>,
    cols: Vec<String>,
    /// Panel PNGs by [row][col]; `None`: no recording for it.
    cells: Vec<Vec<Option<String>>>,
}

#[derive(serde::Serialize)]
struct FigureSpec {
    boxes: Vec<BoxPlot>,
    heatmaps: HeatmapGrid,
}

/// Draws the figures; returns their paths.
fn draw_figures(
    inputs: &Inputs,
    dir: &Path,
    mut boxes: Vec<BoxPlot>,
    maps_dir: Option<&Path>,
    missing: &mut Missing,
) -> anyhow::Result<Vec<PathBuf>> {
    for b in &mut boxes {
        if b.series.is_empty() {
            missing.add("figures", format!("figures/{}", b.out), "no evaluation CSV for this map: an empty panel");
        }
        b.out = dir.join(&b.out).display().to_string();
    }
    // Heatmap panels, drawn by eplog's thesis heatmap, one per recording.
    let panels = dir.join("heatmaps");
    std::fs::create_dir_all(&panels).with_context(|| format!("cannot create {}", panels.display()))?;
    let maps_root = segdoom_common::maps::find(maps_dir);
    let mut drawn: BTreeMap<Cell, PathBuf> = BTreeMap::new();
    for (cell, rec) in &inputs.recordings {
        let (agent, map, input) = cell;
        let name = format!("{} on {} ({})", inputs.label(agent), map_label(map), input.suffix());
        let r = match rec {
            Ok(r) if !r.positions.is_empty() => r,
            Ok(_) => {
                missing.add("figures", format!("heatmap of {name}"), "no positions in the recording");
                continue;
            }
            Err(why) => {
                missing.add("figures", format!("heatmap of {name}"), why.clone());
                continue;
            }
        };
        let Some(thesis_map) = segdoom_common::maps::thesis_map(map) else { continue };
        let png = segdoom_common::maps::resolve(&thesis_map.wad(), None, maps_root.as_deref())
            .map_err(|e| e.to_string())
            .and_then(|wad| segdoom_eplog::wad::read_map(&wad, "MAP01").map_err(|e| e.to_string()))
            .and_then(|geometry| {
                let opt = segdoom_eplog::heatmap::HeatmapOptions { width: 480, ..Default::default() };
                let h = segdoom_eplog::heatmap::render(&geometry, &r.positions, &opt)
                    .ok_or_else(|| "nothing to draw".to_string())?;
                segdoom_eplog::palette::rgb_png(&h.rgb, h.width, h.height).map_err(|e| e.to_string())
            });
        match png {
            Ok(bytes) => {
                let path = panels.join(format!("{agent}-{map}-{}.png", input.suffix()));
                std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))?;
                drawn.insert(cell.clone(), path);
            }
            Err(why) => missing.add("figures", format!("heatmap of {name}"), why),
        }
    }
    let mut rows: Vec<(String, Input)> = Vec::new();
    let mut cols: Vec<String> = Vec::new();
    for (agent, _, _) in &inputs.agents {
        for input in [Input::Gt, Input::Rt] {
            if drawn.keys().any(|(a, _, i)| a == agent && *i == input) {
                rows.push((agent.clone(), input));
            }
        }
    }
    for (m, _) in MAPS {
        if drawn.keys().any(|(_, map, _)| map == m) {
            cols.push(m.to_string());
        }
    }
    if drawn.is_empty() {
        missing.add("figures", "figures/heatmaps.png", "no recordings with positions: an empty figure");
    }
    let grid = HeatmapGrid {
        out: dir.join("heatmaps.png").display().to_string(),
        rows: rows
            .iter()
            .map(|(a, i)| {
                let masks = inputs.agents.iter().find(|(d, _, _)| d == a).is_none_or(|(_, _, m)| *m);
                if masks { format!("{} {}", inputs.label(a), i.label()) } else { inputs.label(a) }
            })
            .collect(),
        cols: cols.iter().map(|m| map_label(m)).collect(),
        cells: rows
            .iter()
            .map(|(a, i)| {
                cols.iter().map(|m| drawn.get(&(a.clone(), m.clone(), *i)).map(|p| p.display().to_string())).collect()
            })
            .collect(),
    };
    let spec = FigureSpec { boxes, heatmaps: grid };
    let spec_path = dir.join(".figures.json");
    std::fs::write(&spec_path, serde_json::to_string_pretty(&spec)?)
        .with_context(|| format!("cannot write {}", spec_path.display()))?;
    let script = dir.join(".report.py");
    std::fs::write(&script, REPORT_PY).with_context(|| format!("cannot write {}", script.display()))?;
    let out = std::process::Command::new(env!("SEGDOOM_PYTHON_EXE"))
        .arg(&script)
        .arg(&spec_path)
        .output()
        .context("cannot start the plotting interpreter (the virtualenv's python; run scripts/setup)")?;
    if !out.status.success() {
        bail!("drawing the figures failed: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    let mut paths: Vec<PathBuf> = spec.boxes.iter().map(|b| PathBuf::from(&b.out)).collect();
    paths.push(PathBuf::from(&spec.heatmaps.out));
    Ok(paths)
}

fn readme(
    inputs: &Inputs,
    tables: &[Written],
    figures: Option<&Vec<PathBuf>>,
    missing: &Missing,
    no_figures: bool,
) -> String {
    let mut t = String::from("# segdoom: the thesis' tables and figures, reproduced\n\n");
    let _ = writeln!(
        t,
        "Written by `segdoom report --in {}` from the pipeline directory `scripts/reproduce` fills. Every table \
         states the thesis' numbers beside ours; a cell without its input says so below and in its table.\n",
        inputs.root.display()
    );
    if let Ok(text) = std::fs::read_to_string(inputs.root.join("manifest.json"))
        && let Ok(serde_json::Value::Object(m)) = serde_json::from_str::<serde_json::Value>(&text)
    {
        t.push_str("## Run\n\n");
        for (k, v) in m {
            let v = v.as_str().map_or_else(|| v.to_string(), str::to_string);
            let _ = writeln!(t, "- {k}: {v}");
        }
        t.push('\n');
    }
    t.push_str("## Tables\n\n");
    for (name, md, csv) in tables {
        let file = |p: &PathBuf| p.file_name().map_or_else(String::new, |f| f.to_string_lossy().into_owned());
        let _ =
            writeln!(t, "- {}: [tables/{}](tables/{}), [CSV](tables/{})", title(name), file(md), file(md), file(csv));
    }
    t.push_str("\n## Figures\n\n");
    match figures {
        _ if no_figures => t.push_str("Not drawn (--no-figures).\n"),
        None => t.push_str("Drawing failed: see the error `segdoom report` printed.\n"),
        Some(paths) => {
            for p in paths {
                let name = p.file_name().map_or_else(String::new, |f| f.to_string_lossy().into_owned());
                let what = if name.starts_with("box-") {
                    "box-and-whisker plot of frags per episode (agents GT and RT, bots; thesis means as diamonds)"
                } else {
                    "the thesis' density heatmaps, one panel per recording (agent and input by row, map by column)"
                };
                let _ = writeln!(t, "- [figures/{name}](figures/{name}): {what}\n\n  ![{name}](figures/{name})\n");
            }
        }
    }
    let n_eval = ["eval"]
        .iter()
        .flat_map(|s| std::fs::read_dir(inputs.root.join(s)).into_iter().flatten().flatten())
        .filter_map(|e| std::fs::read_dir(e.path()).ok())
        .flat_map(|rd| rd.flatten())
        .filter(|e| e.path().extension().is_some_and(|x| x == "csv"))
        .count();
    let _ = writeln!(
        t,
        "## Inputs\n\n- evaluation CSVs: {n_eval}\n- recordings read: {} ({} unreadable)\n",
        inputs.recordings.len(),
        inputs.recordings.values().filter(|r| r.is_err()).count()
    );
    if missing.0.is_empty() {
        t.push_str("## Missing\n\nNothing: every cell has its input.\n");
    } else {
        let _ = writeln!(t, "## Missing ({} cells)\n", missing.0.len());
        for (table, cell, why) in &missing.0 {
            let _ = writeln!(t, "- {table}: {cell}: {why}");
        }
    }
    t
}
