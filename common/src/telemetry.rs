//! The one tracing initialiser. Levels: per step TRACE, per chunk DEBUG,
//! lifecycle INFO, recoverable WARN, data loss ERROR.

use tracing_subscriber::EnvFilter;

/// Logs to stderr. `SEGDOOM_LOG` (or `RUST_LOG`) overrides the level, e.g.
/// `SEGDOOM_LOG=segdoom_actor=debug`. Safe to call twice (the second call is a
/// no-op, which tests rely on).
pub fn init(verbose: u8) {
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
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}
