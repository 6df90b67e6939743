//! The weapons table: the shares of shotgun and pistol steps of every agent
//! on every map, beside the thesis' (tab:wpn-usage), from the evaluation
//! recordings or, where there are none, the eval CSVs.

use crate::inputs::Inputs;
use crate::table::{Csv, Missing, Table, num};
use crate::thesis::{Input, MAPS, THESIS_RPPO_WEAPONS, THESIS_WEAPONS, map_label};

/// The table's about text.
pub(crate) const ABOUT: &str = "Weapon usage (thesis tab:wpn-usage): the share of steps with the shotgun \
(SELECTED_WEAPON 3) and with the pistol (2), over the steps with either, so each row sums to 100. Rows in the \
thesis' order, then cells the thesis did not report. Counted from the evaluation recordings (capture frames, \
complete episodes); where a cell has no recording, from the evaluation CSV's shotgun_share, a share of all \
steps, with the pistol as the rest (marked `csv`).";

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

/// Builds the weapons table; every cell without its input goes to `missing`.
pub(crate) fn table(inputs: &Inputs, missing: &mut Missing) -> (Table, Table) {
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
