//! What makes a report fail. A missing or malformed input never does (its
//! cell says why); only the output directory, the figure spec and the
//! plotting interpreter can.

use std::path::PathBuf;

/// Errors of writing a report.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The pipeline directory is not a directory.
    #[error("--in {}: not a directory (scripts/reproduce --out DIR writes one)", path.display())]
    NotADirectory {
        /// What `--in` named.
        path: PathBuf,
    },
    /// An output directory could not be created.
    #[error("cannot create {}", path.display())]
    Create {
        /// The directory.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// An output file could not be written.
    #[error("cannot write {}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The figures' spec for the plotting script could not be serialised.
    #[error(transparent)]
    FigureSpec(serde_json::Error),
    /// The plotting interpreter could not be started.
    #[error("cannot start the plotting interpreter (the virtualenv's python; run scripts/setup)")]
    StartPython {
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The plotting script failed.
    #[error("drawing the figures failed: {stderr}")]
    Figures {
        /// What it wrote to stderr, trimmed.
        stderr: String,
    },
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Maps an I/O error of writing `path` to [`Error::Write`].
pub(crate) fn write_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Write { path: path.to_path_buf(), source }
}

/// Maps an I/O error of creating `path` to [`Error::Create`].
pub(crate) fn create_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Create { path: path.to_path_buf(), source }
}
