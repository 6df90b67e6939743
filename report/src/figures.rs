//! The figures: box plots of frags per episode (thesis fig:eval-box) and the
//! thesis' density heatmaps, one panel per recording (its heatmap
//! appendix). The panels are drawn here by eplog's heatmap; the box plots
//! and the heatmap grid by python/plots/report.py in the virtualenv's
//! Python (matplotlib), from a JSON spec.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result, create_err, write_err};
use crate::inputs::{Cell, Inputs};
use crate::table::Missing;
use crate::thesis::{Input, MAPS, map_label};

const REPORT_PY: &str = include_str!("../../python/plots/report.py");

/// A box-and-whisker figure of one map.
#[derive(serde::Serialize)]
pub(crate) struct BoxPlot {
    pub(crate) map: String,
    pub(crate) title: String,
    /// The PNG's file name; its path once [`draw`] places it.
    pub(crate) out: String,
    pub(crate) series: Vec<BoxSeries>,
}

/// One box: an agent with one input, or the bots.
#[derive(serde::Serialize)]
pub(crate) struct BoxSeries {
    pub(crate) label: String,
    /// `gt`, `rt` or `bots`.
    pub(crate) kind: &'static str,
    pub(crate) values: Vec<f64>,
    pub(crate) thesis_mean: Option<f64>,
}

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

/// Draws the figures into `dir`; returns their paths.
pub(crate) fn draw(
    inputs: &Inputs,
    dir: &Path,
    mut boxes: Vec<BoxPlot>,
    maps_dir: Option<&Path>,
    missing: &mut Missing,
) -> Result<Vec<PathBuf>> {
    for b in &mut boxes {
        if b.series.is_empty() {
            missing.add("figures", format!("figures/{}", b.out), "no evaluation CSV for this map: an empty panel");
        }
        b.out = dir.join(&b.out).display().to_string();
    }
    // Heatmap panels, drawn by eplog's thesis heatmap, one per recording.
    let panels = dir.join("heatmaps");
    std::fs::create_dir_all(&panels).map_err(create_err(&panels))?;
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
                std::fs::write(&path, bytes).map_err(write_err(&path))?;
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
    std::fs::write(&spec_path, serde_json::to_string_pretty(&spec).map_err(Error::FigureSpec)?)
        .map_err(write_err(&spec_path))?;
    let script = dir.join(".report.py");
    std::fs::write(&script, REPORT_PY).map_err(write_err(&script))?;
    let out = std::process::Command::new(env!("SEGDOOM_PYTHON_EXE"))
        .arg(&script)
        .arg(&spec_path)
        .output()
        .map_err(|source| Error::StartPython { source })?;
    if !out.status.success() {
        return Err(Error::Figures { stderr: String::from_utf8_lossy(&out.stderr).trim().to_string() });
    }
    let mut paths: Vec<PathBuf> = spec.boxes.iter().map(|b| PathBuf::from(&b.out)).collect();
    paths.push(PathBuf::from(&spec.heatmaps.out));
    Ok(paths)
}
