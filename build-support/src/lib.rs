//! Build-script helper shared by every crate whose binaries or tests link
//! libtorch or libpython.
//!
//! segdoom binaries must run with an empty environment: no `LD_LIBRARY_PATH`,
//! no activated virtualenv. So at build time we ask the project's Python
//! (`SEGDOOM_PYTHON`, set by `.cargo/config.toml` to `.venv/bin/python`) where
//! torch's shared libraries, the base interpreter's `libpython` and the
//! virtualenv's `site-packages` are, add rpaths for the first two, and bake the
//! last into the binary as `SEGDOOM_SITE_PACKAGES` for `segdoom-pyhost`.
//!
//! Without the libpython rpath the loader silently picks Debian's libpython
//! 3.11.2 instead of the venv's 3.11.7 (DESIGN.md section 6).
//!
//! # Layout
//! - [`link_runtime`]: the one call a `build.rs` makes.
//! - [`PythonPaths`]: what the interpreter reported.

use std::path::{Path, PathBuf};
use std::process::Command;

/// Paths reported by the project's Python interpreter.
#[derive(Debug, Clone)]
pub struct PythonPaths {
    /// The virtualenv's interpreter: `<canonical venv>/bin/python` (not the
    /// resolved link, which is the base interpreter without the venv).
    pub executable: PathBuf,
    /// The base interpreter's prefix (its standard library lives below it).
    pub base_prefix: PathBuf,
    /// `torch/lib` inside the virtualenv (libtorch_cpu.so, libc10.so, ...).
    pub torch_lib: PathBuf,
    /// The base interpreter's `LIBDIR`, holding `libpython3.x.so`.
    pub libpython_dir: PathBuf,
    /// The virtualenv's `site-packages`.
    pub site_packages: PathBuf,
}

const QUERY: &str = r#"
import os, site, sys, sysconfig
import torch
print(sys.prefix)
print(sys.base_prefix)
print(os.path.join(os.path.dirname(torch.__file__), "lib"))
print(sysconfig.get_config_var("LIBDIR"))
print([p for p in site.getsitepackages() if p.endswith("site-packages")][0])
"#;

/// Asks the interpreter named by `SEGDOOM_PYTHON` for its paths.
pub fn query_python() -> Result<PythonPaths, String> {
    let python = std::env::var_os("SEGDOOM_PYTHON").ok_or_else(|| {
        "SEGDOOM_PYTHON is not set: build through cargo inside the segdoom repository \
         (its .cargo/config.toml sets it) after running scripts/setup"
            .to_string()
    })?;
    let python = PathBuf::from(python);
    if !python.exists() {
        return Err(format!("{} does not exist: run scripts/setup first to create the virtualenv", python.display()));
    }
    let out = Command::new(&python)
        .args(["-c", QUERY])
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    if !out.status.success() {
        return Err(format!(
            "{} could not import torch (run scripts/setup): {}",
            python.display(),
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<&str> = text.lines().collect();
    let [prefix, base_prefix, torch_lib, libpython_dir, site_packages] = lines[..] else {
        return Err(format!("unexpected answer from {}: {text}", python.display()));
    };
    let canon = |p: &str| std::fs::canonicalize(p).unwrap_or_else(|_| PathBuf::from(p));
    Ok(PythonPaths {
        executable: canon(prefix).join("bin").join("python"),
        base_prefix: canon(base_prefix),
        torch_lib: canon(torch_lib),
        libpython_dir: canon(libpython_dir),
        site_packages: canon(site_packages),
    })
}

/// Emits the rpaths and baked-in paths; call it from `build.rs`. Panics (the
/// build-script way of failing) with a message that says what to run.
pub fn link_runtime() {
    println!("cargo:rerun-if-env-changed=SEGDOOM_PYTHON");
    let paths = match query_python() {
        Ok(paths) => paths,
        Err(message) => panic!("segdoom-build: {message}"),
    };
    for dir in [&paths.torch_lib, &paths.libpython_dir] {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
    println!("cargo:rustc-env=SEGDOOM_SITE_PACKAGES={}", paths.site_packages.display());
    println!("cargo:rustc-env=SEGDOOM_PYTHON_EXE={}", paths.executable.display());
    println!("cargo:rustc-env=SEGDOOM_PYTHON_BASE={}", paths.base_prefix.display());
    println!("cargo:rerun-if-changed={}", Path::new(&paths.site_packages).join("torch").display());
}
