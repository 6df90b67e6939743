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

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The prefix of a path inside the maps directory.
pub const SCHEME: &str = "maps:";

/// The environment variable naming the maps directory.
pub const ENV: &str = "SEGDOOM_MAPS";

/// The checkout's maps, beside it at build time (`<checkout>/../shared`).
const BUILT_IN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/maps/segdoom");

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
    fn the_flag_wins() {
        assert_eq!(find(Some(Path::new("/x"))), Some(PathBuf::from("/x")));
    }
}
