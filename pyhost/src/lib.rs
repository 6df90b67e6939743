//! Embedded CPython for segdoom (pyo3), wired to the project virtualenv.
//!
//! segdoom runs ViZDoom, numpy and (in tests and benchmarks) PyTorch inside
//! its own process. The binary must work with an empty environment, so the
//! build bakes in the virtualenv's `site-packages` (see `segdoom-build`), and
//! [`init`] puts it at the *front* of `sys.path` before the first import, with
//! its `.pth` files processed — ahead of the base interpreter's own
//! site-packages, whose numpy may be a different version.
//!
//! `SEGDOOM_VENV=/path/to/venv` at run time points at another virtualenv.
//!
//! # Layout
//! - [`init`]: one-time interpreter set-up; every entry point calls it.
//! - [`with_python`]: run a closure holding the GIL, after [`init`].
//! - [`with_python_serialized`]: the same, one caller at a time (imports).
//! - [`site_packages`]: which directory is used.

// Tests may panic on failure; library code may not.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

use std::path::PathBuf;
use std::sync::OnceLock;

use pyo3::prelude::*;

/// Errors of the embedded interpreter.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The virtualenv's site-packages is missing.
    #[error("python packages not found at {0}: run scripts/setup (or set SEGDOOM_VENV to a virtualenv)")]
    MissingVenv(PathBuf),
    /// Python raised.
    #[error("python: {0}")]
    Python(String),
}

impl From<PyErr> for Error {
    fn from(e: PyErr) -> Self {
        Python::attach(|py| {
            let tb = e.traceback(py).and_then(|tb| tb.format().ok()).unwrap_or_default();
            Error::Python(format!("{tb}{e}"))
        })
    }
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// The `site-packages` segdoom loads Python packages from.
pub fn site_packages() -> PathBuf {
    if let Some(venv) = std::env::var_os("SEGDOOM_VENV") {
        let lib = PathBuf::from(venv).join("lib");
        // The one pythonX.Y directory of the venv.
        if let Ok(entries) = std::fs::read_dir(&lib) {
            for e in entries.flatten() {
                let sp = e.path().join("site-packages");
                if e.file_name().to_string_lossy().starts_with("python") && sp.is_dir() {
                    return sp;
                }
            }
        }
        return lib;
    }
    PathBuf::from(env!("SEGDOOM_SITE_PACKAGES"))
}

const SETUP: &str = r#"
import site, sys
before = list(sys.path)
# Processes the .pth files too; the directory may already be on the path (the
# interpreter finds the venv itself when its python is first on PATH).
site.addsitedir(SITE)
front = [SITE] + [p for p in sys.path if p not in before and p != SITE]
sys.path[:] = front + [p for p in sys.path if p not in front]
# Embedded interpreters have no argv; some packages read sys.argv[0].
if not getattr(sys, "argv", None):
    sys.argv = ["segdoom"]
"#;

static INIT: OnceLock<Result<(), String>> = OnceLock::new();

/// Starts the interpreter (once per process) with the virtualenv on `sys.path`.
pub fn init() -> Result<()> {
    INIT.get_or_init(|| {
        let sp = site_packages();
        if !sp.is_dir() {
            return Err(Error::MissingVenv(sp).to_string());
        }
        set_home();
        Python::attach(|py| -> PyResult<()> {
            let globals = pyo3::types::PyDict::new(py);
            globals.set_item("SITE", sp.to_string_lossy().as_ref())?;
            let code =
                std::ffi::CString::new(SETUP).map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))?;
            py.run(&code, Some(&globals), None)
        })
        .map_err(|e| Error::from(e).to_string())
    })
    .clone()
    .map_err(Error::Python)
}

/// Points the interpreter at the standard library of the libpython it was
/// built against (the venv's base interpreter), unless `PYTHONHOME` says
/// otherwise. Left to itself, an embedded interpreter guesses its prefix
/// from PATH: with `PATH=/usr/bin:/bin` it took Debian's Python 3.11.2
/// standard library for our 3.11.7 libpython, and numpy failed to import
/// ("PyCapsule_Import could not import module datetime").
fn set_home() {
    // SAFETY: a read-only query, allowed before initialisation.
    if unsafe { pyo3::ffi::Py_IsInitialized() } != 0 || std::env::var_os("PYTHONHOME").is_some() {
        return;
    }
    let Ok(home) = std::ffi::CString::new(env!("SEGDOOM_PYTHON_BASE")) else { return };
    // SAFETY: both calls are made before the interpreter starts, as the
    // embedding API requires (`init` runs once, before any `attach`). The
    // decoded string is never freed: Python keeps the pointer for the
    // process's life.
    unsafe {
        let wide = pyo3::ffi::Py_DecodeLocale(home.as_ptr(), std::ptr::null_mut());
        if !wide.is_null() {
            #[allow(deprecated)] // PyConfig.home replaces it from 3.11; pyo3 initialises without a PyConfig.
            pyo3::ffi::Py_SetPythonHome(wide);
        }
    }
}

/// Gives the calling thread one Python thread state for the rest of its life.
///
/// pyo3 creates a thread state on every outermost `attach` and deletes it on
/// the way out. pybind11 extensions (vizdoom) cache the thread state they
/// first saw in their own thread-local storage and use it on later calls, so
/// with per-call thread states they end up on a freed one (seen: SIGSEGV in
/// vizdoom's first numpy conversion). Holding one `PyGILState_Ensure` per
/// thread, with the GIL released, keeps that state alive; pyo3's own
/// ensure/release pairs then nest inside it.
fn keep_thread_state() {
    thread_local!(static KEPT: std::cell::Cell<bool> = const { std::cell::Cell::new(false) });
    KEPT.with(|kept| {
        if kept.get() {
            return;
        }
        // SAFETY: `init` has initialised the interpreter. We only take the
        // extra reference when this thread does not hold the GIL (not inside
        // an `attach`), so releasing it right after leaves every caller's view
        // of the GIL unchanged.
        unsafe {
            if pyo3::ffi::PyGILState_Check() == 0 {
                let _ = pyo3::ffi::PyGILState_Ensure();
                pyo3::ffi::PyEval_SaveThread();
                kept.set(true);
            }
        }
    });
}

/// Like [`with_python`], but one caller at a time across the process: for
/// work that imports packages. Two threads importing the same package at once
/// can see it half-initialised (seen: gymnasium's "partially initialized
/// module" when two environments were made together), because the GIL is
/// released during imports. The lock is taken before the GIL, never while
/// holding it, so it cannot deadlock with the GIL.
pub fn with_python_serialized<R>(f: impl for<'py> FnOnce(Python<'py>) -> PyResult<R>) -> Result<R> {
    static IMPORTS: std::sync::Mutex<()> = std::sync::Mutex::new(());
    init()?;
    // SAFETY: the interpreter is initialised; PyGILState_Check only reads
    // this thread's state.
    if unsafe { pyo3::ffi::PyGILState_Check() } != 0 {
        return Err(Error::Python(
            "with_python_serialized called while holding the GIL (it would deadlock): call it outside with_python"
                .into(),
        ));
    }
    let _one_at_a_time = IMPORTS.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    with_python(f)
}

/// Runs `f` with the GIL held, after [`init`].
pub fn with_python<R>(f: impl for<'py> FnOnce(Python<'py>) -> PyResult<R>) -> Result<R> {
    init()?;
    keep_thread_state();
    Python::attach(f).map_err(Error::from)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn venv_packages_come_first() {
        let (numpy_file, first, os) = with_python(|py| {
            let np = py.import("numpy")?;
            let file: String = np.getattr("__file__")?.extract()?;
            let path: Vec<String> = py.import("sys")?.getattr("path")?.extract()?;
            let os: String = py.import("os")?.getattr("__file__")?.extract()?;
            Ok((file, path[0].clone(), os))
        })
        .expect("numpy imports");
        let sp = site_packages();
        assert!(numpy_file.starts_with(&*sp.to_string_lossy()), "{numpy_file} not under {}", sp.display());
        assert_eq!(PathBuf::from(first), sp);
        // The standard library of the venv's own base interpreter, not
        // whichever python3 is first on PATH (or Debian's).
        assert!(os.starts_with(env!("SEGDOOM_PYTHON_BASE")), "os from {os}");
    }
}
