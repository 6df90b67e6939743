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

/// The 64-bit FNV-1a hash of `bytes`: stable across builds and platforms
/// (std's hasher is not), for checkpoint manifests and seeds derived from ids.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3))
}
