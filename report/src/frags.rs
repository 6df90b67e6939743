//! The frags table: mean frags per episode of every agent on every map, GT
//! and RT, and the bots, beside the thesis' means (DESIGN.md section 5,
//! thesis fig:eval-box); and the box plots' data.

use std::path::Path;

use crate::figures::{BoxPlot, BoxSeries};
use crate::inputs::Inputs;
use crate::table::{Csv, Missing, Table, num};
use crate::thesis::{AGENTS, FRAG_MAPS, Input, MAPS, THESIS_BOTS, map_label, thesis_frags};

/// The table's about text.
pub(crate) const ABOUT: &str = "Mean frags per episode (the thesis' score: deterministic policy, final frag count; \
DESIGN.md section 5, thesis fig:eval-box). GT: acting on ground-truth masks; RT: on masks our segmentation model \
predicted during play. The bots row is the best of 9 ZCajun bots per bot-only episode (`segdoom eval --bots-only`). \
Each cell: ours as mean ± standard error (episodes), then the thesis' mean over 400 episodes (bots: 4,000).";

/// The frags table in Markdown and CSV, and one box plot per frag map.
pub(crate) struct Frags {
    pub(crate) md: Table,
    pub(crate) csv: Table,
    pub(crate) boxes: Vec<BoxPlot>,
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

/// Builds the frags table; every cell without its CSV goes to `missing`.
pub(crate) fn table(inputs: &Inputs, missing: &mut Missing) -> Frags {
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
    Frags { md, csv, boxes }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_statistics_of_a_few_episodes() {
        let v = [1.0, 4.0, 2.0, 3.0];
        assert_eq!((mean(&v), median(&v), median(&v[..3])), (2.5, 2.5, 2.0));
        // Sample variance 5/3 over 4 episodes.
        assert!((stderr(&v) - (5.0f64 / 3.0 / 4.0).sqrt()).abs() < 1e-12);
        assert_eq!(stderr(&v[..1]), 0.0, "one episode has no spread");
        assert!(mean(&[]).is_nan() && median(&[]).is_nan());
    }
}
