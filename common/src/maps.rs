//! Where config paths point, whoever runs segdoom from wherever.
//!
//! A config names files in one of three ways:
//! - `maps:NAME`: `NAME` in the maps directory (the thesis WADs and
//!   `bots.cfg`). The presets name maps this way, and a run directory's
//!   config keeps such names, so a run resumes on another machine or in a
//!   container, wherever the maps lie there;
//! - an absolute path, as it is;
//! - a relative path: relative to the directory of the config file that
//!   names it (never to the working directory).
//!
//! The maps directory is, first found: `--maps-dir`, `SEGDOOM_MAPS`, or the
//! checkout's `../shared/maps/segdoom`, baked in at build time as the
//! virtualenv is.
//!
//! `--wad` takes the thesis maps by name ([`THESIS_MAPS`]: `map1`,
//! `map1-alt-wall`, `map1-alt-all`, `map2`, `map3`), which [`wad_arg`] turns
//! into `maps:` names, or a path to any WAD.

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The prefix of a path inside the maps directory.
pub const SCHEME: &str = "maps:";

/// The environment variable naming the maps directory.
pub const ENV: &str = "SEGDOOM_MAPS";

/// The checkout's maps, beside it at build time (`<checkout>/../shared`).
const BUILT_IN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/maps/segdoom");

/// One of the thesis' deathmatch maps (thesis section "Selected Maps").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ThesisMap {
    /// The name `--wad` takes and preset names end in.
    pub name: &'static str,
    /// The WAD in the maps directory.
    pub file: &'static str,
    /// The thesis' own ViZDoom config for it, in the maps directory.
    pub cfg: &'static str,
    /// What the thesis calls it and what it is.
    pub about: &'static str,
}

impl ThesisMap {
    /// The WAD as a config names it: `maps:FILE`, portable across machines.
    pub fn wad(&self) -> PathBuf {
        PathBuf::from(format!("{SCHEME}{}", self.file))
    }
}

/// The thesis maps. Every one plays its `MAP01` lump (the thesis configs
/// set no `doom_map`, so ViZDoom's default; Map 3's WAD also holds an unused
/// MAP02) with the same game settings: the thesis' `bots_deathmatch_{1,2s,3}.cfg`
/// differ in `doom_scenario_path` only ("For all of our maps, we used the
/// following configurations", section "ViZDoom Configurations"). What makes a
/// map different is in its WAD: Map 2's ACS ENTER and RESPAWN scripts give
/// everyone a shotgun and select it ("all players would receive a shotgun upon
/// respawn", section "Map 2"). The two Map 1 variants swap textures only
/// (`replacement_mapping.txt`) and were played with the Map 1 config.
pub const THESIS_MAPS: [ThesisMap; 5] = [
    ThesisMap {
        name: "map1",
        file: "bots_deathmatch_map1.wad",
        cfg: "bots_deathmatch_1.cfg",
        about: "Map 1, the training map (medium navigation, medium combat)",
    },
    ThesisMap {
        name: "map1-alt-wall",
        file: "bots_deathmatch_map1_alt_wall_texture.wad",
        cfg: "bots_deathmatch_1.cfg",
        about: "Map 1 with its wall textures altered (thesis \"1w\")",
    },
    ThesisMap {
        name: "map1-alt-all",
        file: "bots_deathmatch_map1_alt_all_texture.wad",
        cfg: "bots_deathmatch_1.cfg",
        about: "Map 1 with wall and floor textures altered (thesis \"1wf\")",
    },
    ThesisMap {
        name: "map2",
        file: "bots_deathmatch_map2_shotgun.wad",
        cfg: "bots_deathmatch_2s.cfg",
        about: "Map 2, an open arena where every (re)spawn gets a shotgun (low navigation, high combat)",
    },
    ThesisMap {
        name: "map3",
        file: "bots_deathmatch_map3.wad",
        cfg: "bots_deathmatch_3.cfg",
        about: "Map 3, corridors with a see-through window (high navigation, low combat)",
    },
];

/// The thesis map called `name` (case-insensitive).
pub fn thesis_map(name: &str) -> Option<&'static ThesisMap> {
    THESIS_MAPS.iter().find(|m| m.name.eq_ignore_ascii_case(name))
}

/// The thesis map names, comma-separated (for help texts and errors).
pub fn thesis_map_names() -> String {
    THESIS_MAPS.iter().map(|m| m.name).collect::<Vec<_>>().join(", ")
}

/// `--wad`'s value as a config path: a thesis map name becomes `maps:FILE`
/// (so a run directory stays portable); `maps:NAME` stays; anything that
/// looks like a path (a `/`, an extension, or an existing file) is made
/// absolute against the working directory, where the user typed it. A bare
/// word that is none of these is a mistyped name: the error lists the names.
pub fn wad_arg(value: &str) -> std::result::Result<PathBuf, String> {
    if let Some(m) = thesis_map(value) {
        return Ok(m.wad());
    }
    let path = Path::new(value);
    if value.is_empty() {
        return Err(format!("give a thesis map ({}) or a path to a WAD", thesis_map_names()));
    }
    if map_name(path).is_some() {
        return Ok(path.to_path_buf());
    }
    if value.contains(std::path::MAIN_SEPARATOR) || value.contains('/') || path.extension().is_some() || path.is_file()
    {
        return Ok(absolute(path));
    }
    // `MAP01` is the lump `--map` takes; say so rather than only "no map".
    let is_lump = value.len() == 5
        && value.get(..3).is_some_and(|p| p.eq_ignore_ascii_case("map"))
        && value.get(3..).is_some_and(|d| d.bytes().all(|b| b.is_ascii_digit()));
    let lump = if is_lump { format!(" ({value} looks like a map inside a WAD: that is --map)") } else { String::new() };
    Err(format!(
        "no thesis map {value:?}{lump}: the thesis maps are {}; or give a path to a WAD file (with a / or a .wad extension)",
        thesis_map_names()
    ))
}

/// [`wad_arg`], resolved to a file in the maps directory found without a
/// flag (`SEGDOOM_MAPS`, else the checkout's), for tools that write no run
/// directory (`codec record`, the benchmarks). The file must exist.
pub fn wad_file_arg(value: &str) -> std::result::Result<PathBuf, String> {
    let named = wad_arg(value)?;
    let file = resolve(&named, None, find(None).as_deref()).map_err(|e| e.to_string())?;
    if !file.is_file() {
        let hint = if map_name(&named).is_some() {
            format!(": point {ENV} at the thesis maps (../shared/maps/segdoom beside a checkout)")
        } else {
            String::new()
        };
        return Err(format!("{value} is {}, which does not exist{hint}", file.display()));
    }
    Ok(file)
}

/// The maps directory: `flag`, else `SEGDOOM_MAPS`, else the checkout's
/// `../shared/maps/segdoom` when it exists. `None` when none is set or found.
pub fn find(flag: Option<&Path>) -> Option<PathBuf> {
    if let Some(dir) = flag {
        return Some(dir.to_path_buf());
    }
    if let Some(dir) = std::env::var_os(ENV).filter(|v| !v.is_empty()) {
        return Some(PathBuf::from(dir));
    }
    let built = Path::new(BUILT_IN);
    built.is_dir().then(|| built.canonicalize().unwrap_or_else(|_| built.to_path_buf()))
}

/// `NAME` when `path` is `maps:NAME`.
pub fn map_name(path: &Path) -> Option<&str> {
    path.to_str().and_then(|s| s.strip_prefix(SCHEME))
}

/// `path` as it must be written into a config that may be read elsewhere:
/// `maps:` names kept, relative paths made absolute against `base` (the
/// directory of the config that named them).
pub fn portable(path: &Path, base: Option<&Path>) -> PathBuf {
    if map_name(path).is_some() || path.is_absolute() {
        return path.to_path_buf();
    }
    match base {
        Some(b) => absolute(&b.join(path)),
        None => path.to_path_buf(),
    }
}

fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

/// The file `path` names: `maps:NAME` in `maps` (an error saying how to
/// point at the maps when there is none), a relative path against `base`.
pub fn resolve(path: &Path, base: Option<&Path>, maps: Option<&Path>) -> Result<PathBuf> {
    match map_name(path) {
        Some(name) => match maps {
            Some(dir) => Ok(dir.join(name)),
            None => Err(Error::ConfigValue {
                field: "maps",
                message: format!(
                    "{} is in the maps directory, and none was found: pass --maps-dir DIR or set {ENV}=DIR \
                     (a checkout finds the thesis maps in ../shared/maps/segdoom beside it)",
                    path.display()
                ),
            }),
        },
        None => Ok(portable(path, base)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_resolve_against_the_maps_and_the_config_file() {
        let maps = Path::new("/srv/maps");
        let base = Path::new("/home/u/runs");
        let name = Path::new("maps:bots_deathmatch_map1.wad");
        assert_eq!(resolve(name, Some(base), Some(maps)).unwrap(), maps.join("bots_deathmatch_map1.wad"));
        assert_eq!(resolve(Path::new("my.wad"), Some(base), Some(maps)).unwrap(), base.join("my.wad"));
        assert_eq!(resolve(Path::new("/abs/x.wad"), Some(base), None).unwrap(), Path::new("/abs/x.wad"));
        let err = resolve(name, Some(base), None).unwrap_err().to_string();
        assert!(err.contains("--maps-dir") && err.contains(ENV), "{err}");
        // What goes into a run directory: names kept, nothing relative.
        assert_eq!(portable(name, Some(base)), name);
        assert_eq!(portable(Path::new("a/b.wad"), Some(base)), base.join("a/b.wad"));
    }

    #[test]
    fn wad_names_become_maps_names_and_typos_list_the_names() {
        assert_eq!(wad_arg("map2").unwrap(), Path::new("maps:bots_deathmatch_map2_shotgun.wad"));
        assert_eq!(wad_arg("MAP1-ALT-WALL").unwrap(), Path::new("maps:bots_deathmatch_map1_alt_wall_texture.wad"));
        assert_eq!(wad_arg("maps:x.wad").unwrap(), Path::new("maps:x.wad"));
        assert_eq!(wad_arg("/abs/x.wad").unwrap(), Path::new("/abs/x.wad"));
        let rel = wad_arg("mine.wad").unwrap();
        assert!(rel.is_absolute() && rel.ends_with("mine.wad"), "{rel:?}");
        for typo in ["map4", "map-2", "mapp2"] {
            let err = wad_arg(typo).unwrap_err();
            assert!(err.contains(typo) && err.contains(&thesis_map_names()), "{err}");
        }
        assert!(wad_arg("MAP01").unwrap_err().contains("--map"));
        let names: Vec<&str> = THESIS_MAPS.iter().map(|m| m.name).collect();
        assert_eq!(names, ["map1", "map1-alt-wall", "map1-alt-all", "map2", "map3"]);
    }

    #[test]
    fn the_flag_wins() {
        assert_eq!(find(Some(Path::new("/x"))), Some(PathBuf::from("/x")));
    }
}
