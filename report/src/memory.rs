//! The memory table: what 20 episodes of play take in every codec (`segdoom
//! codec bench --json` at frame skip 1), beside the thesis' (tab:mem-cmp).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::inputs::Inputs;
use crate::table::{Missing, Table};
use crate::thesis::{Input, MEMORY_COLUMNS, THESIS_FRAMES_20_EPISODES, THESIS_MEMORY};

/// The table's about text.
pub(crate) const ABOUT: &str = "Memory to store 20 episodes of play without frame skip (thesis tab:mem-cmp): \
per-frame bytes of every codec (`segdoom codec bench`) measured on frames recorded from the trained RGB+SS agent \
at frame skip 1, scaled to the thesis' ~100,000 frames per 20 episodes (\"95K to 100K samples\"), in decimal \
GB/MB as the thesis printed. Percentages are of raw RGB. The thesis' columns first (ours, then the thesis'), \
then every codec we measured. The thesis' frames were 256x144; at another size (the smoke and short budgets \
play 160x120) bytes scale with the pixels, so compare the percentages. RGB (RLE) is the thesis' numpy RLE on \
each RGB frame flattened as stored (height, width, channel): every run costs a value and two indices, so where \
colour runs are short it takes more than raw RGB, and its percentage also depends on the frame size (run lengths, \
and 2-byte indices below 65,536 values a frame, 4-byte above).";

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

/// Builds the memory table (Markdown of two tables, and one CSV); every
/// cell without its bench output goes to `missing`.
pub(crate) fn table(inputs: &Inputs, missing: &mut Missing) -> (String, Table) {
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
