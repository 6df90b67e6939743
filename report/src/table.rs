//! Tables: what is read (the eval CSVs), what is written (Markdown and CSV
//! with the same cells), and the notes of what could not be filled.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::error::{Result, write_err};

/// A cell that could not be filled, and why (in its table's notes and
/// README.md).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MissingCell {
    /// The table (`frags`, `weapons`, `miou`, `memory`) or `figures`.
    pub table: &'static str,
    /// Which cell, as the table names it ("PPO SS RT on Map 2").
    pub cell: String,
    /// Why: the input's path and what was wrong with it.
    pub why: String,
}

/// What could not be filled, and why, in the order it was found.
#[derive(Default)]
pub(crate) struct Missing(pub(crate) Vec<MissingCell>);

impl Missing {
    pub(crate) fn add(&mut self, table: &'static str, cell: impl Into<String>, why: impl Into<String>) {
        self.0.push(MissingCell { table, cell: cell.into(), why: why.into() });
    }
    pub(crate) fn of(&self, table: &str) -> impl Iterator<Item = &MissingCell> {
        self.0.iter().filter(move |m| m.table == table)
    }
}

/// A table in Markdown and CSV.
pub(crate) struct Table {
    pub(crate) header: Vec<String>,
    pub(crate) rows: Vec<Vec<String>>,
}

impl Table {
    pub(crate) fn new(header: &[&str]) -> Self {
        Self { header: header.iter().map(|s| (*s).to_string()).collect(), rows: Vec::new() }
    }
    pub(crate) fn push(&mut self, row: Vec<String>) {
        self.rows.push(row);
    }
    pub(crate) fn markdown(&self) -> String {
        let esc = |s: &str| s.replace('|', "\\|");
        let mut out = format!("| {} |\n", self.header.iter().map(|h| esc(h)).collect::<Vec<_>>().join(" | "));
        let _ = writeln!(out, "|{}", "---|".repeat(self.header.len()));
        for r in &self.rows {
            let _ = writeln!(out, "| {} |", r.iter().map(|c| esc(c)).collect::<Vec<_>>().join(" | "));
        }
        out
    }
    pub(crate) fn csv(&self) -> String {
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
pub(crate) struct Csv {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Csv {
    /// The file at `path`, or why not ("not found", "empty file"...).
    pub(crate) fn read(path: &Path) -> Result<Self, String> {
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
    pub(crate) fn column(&self, name: &str) -> Result<Vec<f64>, String> {
        let i = self.header.iter().position(|h| h == name).ok_or_else(|| format!("no {name:?} column"))?;
        Ok(self.rows.iter().filter_map(|r| r.get(i)?.parse::<f64>().ok()).filter(|v| v.is_finite()).collect())
    }
}

/// A number with `digits` decimals; "NaN" when not finite, empty when none.
pub(crate) fn num(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        Some(_) => "NaN".into(),
        None => String::new(),
    }
}

/// A table's Markdown body: one [`Table`], or several with their headings.
pub(crate) trait Markdown {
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

/// The files a table was written to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TableFiles {
    /// The table: `frags`, `weapons`, `miou` or `memory`.
    pub name: String,
    /// `tables/<name>.md`: the about text, the table, its missing cells.
    pub md: PathBuf,
    /// `tables/<name>.csv`: every cell, with a status column.
    pub csv: PathBuf,
}

/// Writes `dir/<name>.md` (title, `about`, `md`, the missing cells of `key`)
/// and `dir/<name>.csv`.
pub(crate) fn write_table(
    dir: &Path,
    name: &str,
    about: &str,
    md: &dyn Markdown,
    csv: &Table,
    missing: &Missing,
    key: &str,
) -> Result<TableFiles> {
    let mut text = format!("# {}\n\n{about}\n\n{}", title(name), md.md());
    let gaps: Vec<_> = missing.of(key).collect();
    if !gaps.is_empty() {
        text.push_str("\n## Missing\n\n");
        for m in gaps {
            let _ = writeln!(text, "- {}: {}", m.cell, m.why);
        }
    }
    let md_path = dir.join(format!("{name}.md"));
    let csv_path = dir.join(format!("{name}.csv"));
    std::fs::write(&md_path, text).map_err(write_err(&md_path))?;
    std::fs::write(&csv_path, csv.csv()).map_err(write_err(&csv_path))?;
    Ok(TableFiles { name: name.to_string(), md: md_path, csv: csv_path })
}

/// A table's title in its Markdown file and in README.md.
pub(crate) fn title(name: &str) -> &'static str {
    match name {
        "frags" => "Frags per episode (DESIGN.md section 5, thesis fig:eval-box)",
        "weapons" => "Weapon usage (thesis tab:wpn-usage)",
        "miou" => "Segmentation IoU (thesis tab:iou-cmp)",
        "memory" => "Memory of 20 episodes (thesis tab:mem-cmp)",
        _ => "Table",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_quotes_only_fields_that_need_it_and_markdown_escapes_bars() {
        let mut t = Table::new(&["agent", "note"]);
        t.push(vec!["RPPO(1, SS)".into(), "a \"b\"".into()]);
        t.push(vec!["a|b".into(), String::new()]);
        assert_eq!(t.csv(), "agent,note\n\"RPPO(1, SS)\",\"a \"\"b\"\"\"\na|b,\n");
        assert_eq!(t.markdown(), "| agent | note |\n|---|---|\n| RPPO(1, SS) | a \"b\" |\n| a\\|b |  |\n");
    }

    #[test]
    fn csv_columns_skip_what_does_not_parse_and_name_what_is_absent() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.csv");
        std::fs::write(&path, "frags, length\n3,10\n\nx,11\nNaN,12\n4\n").unwrap();
        let csv = Csv::read(&path).unwrap();
        assert_eq!(csv.column("frags").unwrap(), [3.0, 4.0]);
        assert_eq!(csv.column("length").unwrap(), [10.0, 11.0, 12.0]);
        assert_eq!(csv.column("deaths").err().as_deref(), Some("no \"deaths\" column"));
        std::fs::write(&path, "\n \n").unwrap();
        assert_eq!(Csv::read(&path).err().as_deref(), Some("empty file"));
        assert_eq!(Csv::read(&dir.path().join("none.csv")).err().as_deref(), Some("not found"));
    }

    #[test]
    fn numbers_are_empty_when_absent_and_nan_when_not_finite() {
        assert_eq!(
            (num(Some(1.23456), 2), num(Some(f64::INFINITY), 2), num(None, 2)),
            ("1.23".into(), "NaN".into(), String::new())
        );
    }
}
