//! The one tracing initialiser. Levels: per step TRACE, per chunk DEBUG,
//! lifecycle INFO, recoverable WARN, data loss ERROR.

use std::io::IsTerminal;
use std::sync::OnceLock;

use tracing_subscriber::EnvFilter;

/// How log lines look on stderr.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines; colour only when stderr is a terminal (a log
    /// file or `docker logs` then holds no escape codes).
    #[default]
    Text,
    /// One JSON object per line (timestamp, level, target, fields), for log
    /// collectors.
    Json,
}

impl LogFormat {
    /// Its name on the command line and in `SEGDOOM_LOG_FORMAT`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Text => "text",
            Self::Json => "json",
        }
    }
}

/// The format [`init_with`] chose first: child processes log the same way.
static FORMAT: OnceLock<LogFormat> = OnceLock::new();

/// The format this process logs in.
pub fn format() -> LogFormat {
    FORMAT.get().copied().unwrap_or_default()
}

/// Logs to stderr as text. See [`init_with`].
pub fn init(verbose: u8) {
    init_with(verbose, LogFormat::Text);
}

/// Logs to stderr in `format`. `SEGDOOM_LOG` (or `RUST_LOG`) overrides the
/// level, e.g. `SEGDOOM_LOG=segdoom_actor=debug`. Safe to call twice (the
/// second call is a no-op, which tests rely on).
pub fn init_with(verbose: u8, format: LogFormat) {
    let _ = FORMAT.set(format);
    let default = match verbose {
        0 => "info",
        1 => "debug",
        _ => "trace",
    };
    let filter = std::env::var("SEGDOOM_LOG")
        .or_else(|_| std::env::var("RUST_LOG"))
        .ok()
        .and_then(|s| EnvFilter::try_new(s).ok())
        .unwrap_or_else(|| EnvFilter::new(format!("{default},zenoh=warn")));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Text => builder.with_ansi(colour(std::io::stderr().is_terminal())).try_init(),
        // Fields at the top level, as collectors index them.
        LogFormat::Json => builder.json().flatten_event(true).try_init(),
    };
}

/// Colour codes only for a terminal, and never with `NO_COLOR` set
/// (<https://no-color.org>).
fn colour(terminal: bool) -> bool {
    terminal && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
}

/// Whether stderr is a terminal: progress bars for people, periodic plain
/// lines for logs.
pub fn stderr_is_terminal() -> bool {
    std::io::stderr().is_terminal()
}
