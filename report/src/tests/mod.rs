//! The report on small pipeline directories built here: for every table a
//! cell that is there, one that is missing and one that is malformed (never
//! a panic or a failed report), and README.md's index and missing list.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::{ReportJob, Written, report};

mod figures;
mod frags;
mod memory;
mod miou;
mod readme;
mod weapons;

/// A pipeline directory (`in/`) and a report directory (`out/`) in a tempdir.
struct Fixture {
    dir: tempfile::TempDir,
}

impl Fixture {
    fn new() -> Self {
        let f = Self { dir: tempfile::tempdir().unwrap() };
        std::fs::create_dir_all(f.input()).unwrap();
        f
    }
    fn input(&self) -> PathBuf {
        self.dir.path().join("in")
    }
    fn out(&self) -> PathBuf {
        self.dir.path().join("out")
    }
    /// Writes `bytes` to `in/<rel>`, creating its directories.
    fn put(&self, rel: &str, bytes: impl AsRef<[u8]>) -> PathBuf {
        let path = self.input().join(rel);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, bytes).unwrap();
        path
    }
    /// An eval CSV (`segdoom eval --out`'s columns) of episodes as (frags,
    /// length, shotgun_share).
    fn eval_csv(&self, rel: &str, episodes: &[(f64, u32, f64)]) {
        let mut text = "time/total_timesteps,policy_version,actor,env,episode,frags,deaths,damage,return,length,\
                        steps_per_second,shotgun_share\n"
            .to_string();
        for (i, (frags, length, shotgun)) in episodes.iter().enumerate() {
            text.push_str(&format!("100,3,eval-0,0,{i},{frags},2,150.5,1.25,{length},35.0,{shotgun}\n"));
        }
        self.put(rel, text);
    }
    /// The report without figures (no Python).
    fn report(&self) -> Report {
        self.report_with(true)
    }
    fn report_with(&self, no_figures: bool) -> Report {
        let job = ReportJob { input: self.input(), out: self.out(), no_figures, maps_dir: None };
        let written = report(&job).unwrap();
        Report { out: self.out(), written }
    }
}

/// A report written, and its files.
struct Report {
    out: PathBuf,
    written: Written,
}

impl Report {
    fn text(&self, rel: &str) -> String {
        std::fs::read_to_string(self.out.join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
    }
    /// The rows of `tables/<name>.csv` by column name.
    fn csv(&self, name: &str) -> Vec<BTreeMap<String, String>> {
        let text = self.text(&format!("tables/{name}.csv"));
        let mut lines = text.lines();
        let header = fields(lines.next().unwrap());
        lines
            .map(|l| {
                let f = fields(l);
                assert_eq!(f.len(), header.len(), "{name}.csv: {l}");
                header.iter().cloned().zip(f).collect()
            })
            .collect()
    }
    /// The one row of `tables/<name>.csv` with these values.
    fn row(&self, name: &str, want: &[(&str, &str)]) -> BTreeMap<String, String> {
        let rows = self.csv(name);
        let found: Vec<_> =
            rows.iter().filter(|r| want.iter().all(|(k, v)| r.get(*k).map(String::as_str) == Some(*v))).collect();
        assert_eq!(found.len(), 1, "rows {want:?} in {name}.csv: {found:#?}");
        found[0].clone()
    }
    /// Why the report says `cell` of `table` is missing.
    fn why(&self, table: &str, cell: &str) -> String {
        let m = self.written.missing.iter().find(|m| m.table == table && m.cell == cell);
        m.unwrap_or_else(|| panic!("{cell:?} is not missing from {table}: {:#?}", self.written.missing)).why.clone()
    }
    /// The line `- <cell>: <why>` of `tables/<table>.md`'s notes and
    /// `- <table>: <cell>: <why>` of README.md's missing list are there.
    fn assert_noted(&self, table: &str, cell: &str) {
        let why = self.why(table, cell);
        let md = self.text(&format!("tables/{table}.md"));
        let notes = md.split_once("\n## Missing\n\n").map(|(_, n)| n).unwrap_or_else(|| panic!("{table}.md: no notes"));
        assert!(notes.lines().any(|l| l == format!("- {cell}: {why}")), "{table}.md notes:\n{notes}");
        let readme = self.text("README.md");
        assert!(readme.lines().any(|l| l == format!("- {table}: {cell}: {why}")), "README.md:\n{readme}");
    }
    /// The Markdown row of `tables/<name>.md` starting with these cells.
    fn md_row(&self, name: &str, first: &[&str]) -> Vec<String> {
        let md = self.text(&format!("tables/{name}.md"));
        let prefix = format!("| {} |", first.join(" | "));
        let rows: Vec<_> = md.lines().filter(|l| l.starts_with(&prefix)).collect();
        assert_eq!(rows.len(), 1, "rows {prefix:?} in {name}.md:\n{md}");
        rows[0].trim_matches('|').split(" | ").map(|c| c.trim().to_string()).collect()
    }
}

/// The fields of one CSV line, with RFC 4180 quoting.
fn fields(line: &str) -> Vec<String> {
    let (mut out, mut field, mut quoted, mut chars) = (Vec::new(), String::new(), false, line.chars().peekable());
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                field.push('"');
                chars.next();
            }
            ('"', _) => quoted = !quoted,
            (',', false) => out.push(std::mem::take(&mut field)),
            _ => field.push(c),
        }
    }
    out.push(field);
    out
}

/// A recording directory of capture frames: per episode (env, complete,
/// selected weapon of each step); positions walk along x.
fn write_recording(dir: &Path, episodes: &[(u32, bool, &[f32])]) {
    use prost::Message as _;
    use segdoom_eplog::write::{Images, LogWriter, WriterOptions};
    use segdoom_proto::v1::{CaptureFrame, GameVariables};

    let options = WriterOptions { images: Images::None, image_workers: 0, ..WriterOptions::default() };
    let mut w = LogWriter::create(dir, "eval", options).unwrap();
    let mut t = 0;
    for (episode, (env, complete, weapons)) in episodes.iter().enumerate() {
        for (step, weapon) in weapons.iter().enumerate() {
            t += 1;
            let frame = CaptureFrame {
                actor_id: "eval-0".into(),
                env_index: *env,
                episode: episode as u64,
                step: step as u32,
                episode_start: step == 0,
                episode_end: *complete && step + 1 == weapons.len(),
                timestamp_ns: t * 1_000_000,
                game_variables: Some(GameVariables {
                    selected_weapon: *weapon,
                    position_x: step as f32 * 8.0,
                    position_y: -64.0,
                    ..GameVariables::default()
                }),
                ..CaptureFrame::default()
            };
            w.write("segdoom/eval/capture/eval-0", t, &frame.encode_to_vec()).unwrap();
        }
    }
    w.finish().unwrap();
}
