//! Files replaced whole: readers see the old file or the new one, never half.

use std::path::{Path, PathBuf};

/// Writes `bytes` to a temporary file beside `path` (`<path>.tmp`) and
/// renames it over `path`, so a crash never leaves half a file. Every
/// checkpoint and model file goes through here.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temporary_path(path);
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}

/// Where [`write_atomic`] (and writers that need a path of their own, such
/// as libtorch's safetensors writer) put a file before renaming it.
pub fn temporary_path(path: &Path) -> PathBuf {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    tmp.into()
}
