//! segdoom-report: the thesis' tables and figures from a pipeline directory
//! (what `scripts/reproduce` writes), each table with the thesis' own
//! numbers beside ours (DESIGN.md section 5; thesis tab:wpn-usage,
//! tab:iou-cmp, tab:mem-cmp, fig:eval-box and the heatmap appendix).
//! `segdoom report` is one call of [`report`].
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
//!
//! # Layout
//! - `thesis`: the thesis' agents, maps and numbers.
//! - `inputs`: the pipeline directory: agents, eval CSV paths, recordings.
//! - `table`: tables in Markdown and CSV, the eval CSVs read, missing cells.
//! - `frags`, `weapons`, `miou`, `memory`: one table each.
//! - `figures`: box plots and heatmaps (python/plots/report.py).
//! - `readme`: README.md, the index and the missing list.
//! - [`Error`]: what fails a report (its output, never its inputs).

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

use std::path::PathBuf;

mod error;
mod figures;
mod frags;
mod inputs;
mod memory;
mod miou;
mod readme;
mod table;
mod thesis;
mod weapons;

#[cfg(test)]
mod tests;

pub use error::{Error, Result};
pub use table::{MissingCell, TableFiles};

use error::{create_err, write_err};
use inputs::Inputs;
use table::{Missing, write_table};

/// What to report on and where.
#[derive(Debug, Clone)]
pub struct ReportJob {
    /// The pipeline directory (the layout in the crate docs).
    pub input: PathBuf,
    /// Where README.md, tables/ and figures/ go (created; files there are
    /// replaced).
    pub out: PathBuf,
    /// Tables only: no figures (no Python, recordings read for weapons only).
    pub no_figures: bool,
    /// The thesis maps, for the heatmaps' outlines (`None`: SEGDOOM_MAPS,
    /// else ../shared/maps/segdoom beside the checkout).
    pub maps_dir: Option<PathBuf>,
}

/// What a report wrote.
#[derive(Debug, Clone)]
pub struct Written {
    /// The tables, in README.md's order.
    pub tables: Vec<TableFiles>,
    /// The figures drawn (none with `no_figures`).
    pub figures: Vec<PathBuf>,
    /// Every cell left empty, and why (README.md's missing list).
    pub missing: Vec<MissingCell>,
}

/// Writes the report of `job.input` into `job.out`. Missing or malformed
/// inputs are cells left empty; only the output (and, with figures, the
/// plotting interpreter) can fail it. When the figures fail, README.md is
/// written first, saying so.
pub fn report(job: &ReportJob) -> Result<Written> {
    if !job.input.is_dir() {
        return Err(Error::NotADirectory { path: job.input.clone() });
    }
    let tables = job.out.join("tables");
    let figures = job.out.join("figures");
    for d in [&tables, &figures] {
        std::fs::create_dir_all(d).map_err(create_err(d))?;
    }
    let inputs = Inputs::read(&job.input);
    let mut missing = Missing::default();
    let mut written = Vec::new();
    let frags = frags::table(&inputs, &mut missing);
    written.push(write_table(&tables, "frags", frags::ABOUT, &frags.md, &frags.csv, &missing, "frags")?);
    let (md, csv) = weapons::table(&inputs, &mut missing);
    written.push(write_table(&tables, "weapons", weapons::ABOUT, &md, &csv, &missing, "weapons")?);
    let (md, csv) = miou::table(&inputs, &mut missing);
    written.push(write_table(&tables, "miou", miou::ABOUT, &md, &csv, &missing, "miou")?);
    let (md, csv) = memory::table(&inputs, &mut missing);
    written.push(write_table(&tables, "memory", memory::ABOUT, &md, &csv, &missing, "memory")?);
    let figure_result = if job.no_figures {
        Ok(Vec::new())
    } else {
        figures::draw(&inputs, &figures, frags.boxes, job.maps_dir.as_deref(), &mut missing)
    };
    let readme = readme::readme(&inputs, &written, figure_result.as_ref().ok(), &missing, job.no_figures);
    let path = job.out.join("README.md");
    std::fs::write(&path, readme).map_err(write_err(&path))?;
    Ok(Written { tables: written, figures: figure_result?, missing: missing.0 })
}
