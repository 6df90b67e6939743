//! Map geometry from a WAD: the lines of a map's outline and its things
//! (item positions), from UDMF `TEXTMAP` or the classic `VERTEXES`/`LINEDEFS`/
//! `THINGS` lumps (Doom or Hexen layout). Enough for heatmaps; nothing more.

use std::path::Path;

use crate::{Error, Result};

/// A map's outline and things.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MapGeometry {
    /// Line segments ((x1, y1), (x2, y2)) in map units.
    pub lines: Vec<((f64, f64), (f64, f64))>,
    /// Things: (x, y, editor number).
    pub things: Vec<(f64, f64, u32)>,
}

impl MapGeometry {
    /// The bounding box of the lines: (min x, min y, max x, max y).
    pub fn bounds(&self) -> Option<(f64, f64, f64, f64)> {
        let mut it = self.lines.iter().flat_map(|&(a, b)| [a, b]);
        let first = it.next()?;
        Some(it.fold((first.0, first.1, first.0, first.1), |(x0, y0, x1, y1), (x, y)| {
            (x0.min(x), y0.min(y), x1.max(x), y1.max(y))
        }))
    }
}

/// Doom editor numbers of the thesis maps' items, with their class in the
/// masks (DESIGN.md section 5), for marking them on heatmaps.
pub fn item_class(editor_number: u32) -> Option<u8> {
    match editor_number {
        2007 | 2048 => Some(6), // Clip, box of bullets
        2008 | 2049 => Some(7), // Shells, ShellBox
        2001 => Some(8),        // Shotgun
        2011 | 2012 => Some(9), // Stimpack, Medikit
        _ => None,
    }
}

struct Lump<'a> {
    name: String,
    data: &'a [u8],
}

fn lumps<'a>(path: &Path, bytes: &'a [u8]) -> Result<Vec<Lump<'a>>> {
    let bad = |m: &str| Error::Format { path: path.to_path_buf(), message: format!("not a WAD file: {m}") };
    if bytes.len() < 12 || !(bytes.starts_with(b"IWAD") || bytes.starts_with(b"PWAD")) {
        return Err(bad("it does not start with IWAD or PWAD"));
    }
    let int = |at: usize| -> Result<usize> {
        let b: [u8; 4] = bytes.get(at..at + 4).and_then(|s| s.try_into().ok()).ok_or_else(|| bad("cut short"))?;
        usize::try_from(i32::from_le_bytes(b)).map_err(|_| bad("negative offset"))
    };
    let (n, dir) = (int(4)?, int(8)?);
    let mut out = Vec::with_capacity(n.min(65_536));
    for i in 0..n {
        let e = dir.checked_add(16 * i).ok_or_else(|| bad("directory out of range"))?;
        let (pos, size) = (int(e)?, int(e + 4)?);
        let name_bytes = bytes.get(e + 8..e + 16).ok_or_else(|| bad("directory cut short"))?;
        let name: String = name_bytes.iter().take_while(|&&b| b != 0).map(|&b| b as char).collect();
        let data = bytes.get(pos..pos.saturating_add(size)).ok_or_else(|| bad("a lump lies outside the file"))?;
        out.push(Lump { name, data });
    }
    Ok(out)
}

/// Reads map `map` (e.g. `MAP01`) of the WAD at `path`.
pub fn read_map(path: &Path, map: &str) -> Result<MapGeometry> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io { path: path.to_path_buf(), message: e.to_string() })?;
    let lumps = lumps(path, &bytes)?;
    let start = lumps
        .iter()
        .position(|l| l.name.eq_ignore_ascii_case(map))
        .ok_or_else(|| Error::Format { path: path.to_path_buf(), message: format!("no map {map} in this WAD") })?;
    let after = &lumps[start + 1..];
    let find = |name: &str| after.iter().take(12).find(|l| l.name == name).map(|l| l.data);
    if let Some(text) = find("TEXTMAP") {
        return Ok(parse_udmf(&String::from_utf8_lossy(text)));
    }
    let (Some(vertexes), Some(linedefs)) = (find("VERTEXES"), find("LINEDEFS")) else {
        return Err(Error::Format {
            path: path.to_path_buf(),
            message: format!("map {map} has neither TEXTMAP nor VERTEXES/LINEDEFS"),
        });
    };
    let hexen = find("BEHAVIOR").is_some();
    Ok(parse_classic(vertexes, linedefs, find("THINGS").unwrap_or_default(), hexen))
}

fn i16_at(b: &[u8], at: usize) -> f64 {
    f64::from(i16::from_le_bytes([b[at], b[at + 1]]))
}

fn u16_at(b: &[u8], at: usize) -> usize {
    usize::from(u16::from_le_bytes([b[at], b[at + 1]]))
}

fn parse_classic(vertexes: &[u8], linedefs: &[u8], things: &[u8], hexen: bool) -> MapGeometry {
    let verts: Vec<(f64, f64)> = vertexes.chunks_exact(4).map(|v| (i16_at(v, 0), i16_at(v, 2))).collect();
    let line_size = if hexen { 16 } else { 14 };
    let lines = linedefs
        .chunks_exact(line_size)
        .filter_map(|l| Some((*verts.get(u16_at(l, 0))?, *verts.get(u16_at(l, 2))?)))
        .collect();
    let things = if hexen {
        things.chunks_exact(20).map(|t| (i16_at(t, 2), i16_at(t, 4), u16_at(t, 10) as u32)).collect()
    } else {
        things.chunks_exact(10).map(|t| (i16_at(t, 0), i16_at(t, 2), u16_at(t, 6) as u32)).collect()
    };
    MapGeometry { lines, things }
}

/// Blocks of a UDMF text: (`vertex`, {key: value}).
fn udmf_blocks(text: &str) -> Vec<(String, Vec<(String, String)>)> {
    let mut out = Vec::new();
    // Comments out; then split into `name { body }` blocks.
    let clean: String = text.lines().map(|l| l.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n");
    let mut rest = clean.as_str();
    while let Some(open) = rest.find('{') {
        let head = &rest[..open];
        let name = head.rsplit(';').next().unwrap_or("").trim().to_ascii_lowercase();
        let Some(close) = rest[open..].find('}') else { break };
        let body = &rest[open + 1..open + close];
        let fields = body
            .split(';')
            .filter_map(|kv| {
                let (k, v) = kv.split_once('=')?;
                Some((k.trim().to_ascii_lowercase(), v.trim().trim_matches('"').to_string()))
            })
            .collect();
        out.push((name, fields));
        rest = &rest[open + close + 1..];
    }
    out
}

fn parse_udmf(text: &str) -> MapGeometry {
    let mut verts = Vec::new();
    let mut linedefs = Vec::new();
    let mut things = Vec::new();
    for (name, fields) in udmf_blocks(text) {
        let get = |k: &str| fields.iter().find(|(n, _)| n == k).and_then(|(_, v)| v.parse::<f64>().ok());
        match name.as_str() {
            "vertex" => verts.push((get("x").unwrap_or(0.0), get("y").unwrap_or(0.0))),
            "linedef" => {
                if let (Some(a), Some(b)) = (get("v1"), get("v2")) {
                    linedefs.push((a as usize, b as usize));
                }
            }
            "thing" => {
                things.push((get("x").unwrap_or(0.0), get("y").unwrap_or(0.0), get("type").unwrap_or(0.0) as u32))
            }
            _ => {}
        }
    }
    let lines = linedefs.into_iter().filter_map(|(a, b)| Some((*verts.get(a)?, *verts.get(b)?))).collect();
    MapGeometry { lines, things }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn udmf_vertices_lines_and_things() {
        let text = "namespace = \"zdoom\";\nvertex // 0\n{\nx = 0.0;\ny = 0.0;\n}\nvertex { x = 64.0; y = -32.0; }\n\
                    linedef { v1 = 0; v2 = 1; sidefront = 0; }\nthing { x = 8.0; y = 9.0; type = 2001; dm = true; }\n";
        let g = parse_udmf(text);
        assert_eq!(g.lines, vec![((0.0, 0.0), (64.0, -32.0))]);
        assert_eq!(g.things, vec![(8.0, 9.0, 2001)]);
        assert_eq!(g.bounds(), Some((0.0, -32.0, 64.0, 0.0)));
        assert_eq!(item_class(2001), Some(8));
    }

    #[test]
    fn classic_doom_layout() {
        let mut v = Vec::new();
        for (x, y) in [(0i16, 0i16), (10, -20)] {
            v.extend(x.to_le_bytes());
            v.extend(y.to_le_bytes());
        }
        let mut l = vec![0u8; 14];
        l[2] = 1;
        let mut t = vec![0u8; 10];
        t[0] = 5;
        t[6..8].copy_from_slice(&2012u16.to_le_bytes());
        let g = parse_classic(&v, &l, &t, false);
        assert_eq!(g.lines, vec![((0.0, 0.0), (10.0, -20.0))]);
        assert_eq!(g.things, vec![(5.0, 0.0, 2012)]);
    }

    #[test]
    fn garbage_is_not_a_wad() {
        let err = lumps(Path::new("x.wad"), b"hello world, not a wad").err().unwrap();
        assert!(err.to_string().contains("not a WAD"), "{err}");
    }
}
