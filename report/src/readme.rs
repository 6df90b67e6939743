//! README.md of a report: the index of its tables and figures, and the
//! list of every cell left empty, with why.

use std::fmt::Write as _;
use std::path::PathBuf;

use crate::inputs::Inputs;
use crate::table::{Missing, MissingCell, TableFiles, title};

/// README.md: the run's manifest, the tables and figures written, what was
/// read, and every missing cell.
pub(crate) fn readme(
    inputs: &Inputs,
    tables: &[TableFiles],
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
    for TableFiles { name, md, csv } in tables {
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
        for MissingCell { table, cell, why } in &missing.0 {
            let _ = writeln!(t, "- {table}: {cell}: {why}");
        }
    }
    t
}
