//! A resolved role as a process of its own (`segdoom actor|learner|
//! recorder|segmenter serve`, what compose's entrypoint and `segdoom train`
//! start): a runtime for zenoh, the bus opened patiently, Ctrl-C/SIGTERM
//! (and with `--stop-on-stdin-eof` the end of standard input) as its
//! shutdown, [`role::run`] on a blocking thread, and its summary at the end.

use std::time::Duration;

use segdoom_common::shutdown::{Shutdown, stop_signals};

use crate::role::{self, Report, Resolved, Role};
use crate::{Error, Result};

/// How long a role keeps trying to reach its router before it gives up.
pub const BUS_PATIENCE: Duration = Duration::from_secs(60);

/// A runtime for one role: two workers (zenoh's I/O), the role's own work
/// runs on a blocking thread.
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|source| Error::Io { what: "cannot start the async runtime".into(), source })
}

/// How a role runs as a process.
#[derive(Debug, Clone, Copy, Default)]
pub struct Process {
    /// Stop when standard input closes (how `segdoom train` stops its
    /// roles, and why they stop if it dies).
    pub stop_on_stdin_eof: bool,
    /// Print the final report as JSON on standard output instead of
    /// logging it (the segmentation service's `--json`).
    pub json: bool,
}

/// Runs `resolved` until it is done or stopped, then logs (or prints) what
/// it did. A recording that stopped early is an error, after its summary.
pub fn main(resolved: Resolved, process: Process) -> Result<()> {
    let Resolved { role, bus } = resolved;
    let kind = role.kind().as_str();
    let run_dir = match &role {
        Role::Learner(l) => Some(l.run_dir.clone()),
        _ => None,
    };
    let runtime = runtime()?;
    let report = runtime.block_on(async {
        let session = bus.open_patiently(BUS_PATIENCE).await?;
        let (trigger, shutdown) = Shutdown::new();
        stop_signals(trigger, process.stop_on_stdin_eof);
        if let Role::Learner(l) = &role {
            tracing::info!(run = %l.run, dir = %l.run_dir.display(), total_steps = l.config.ppo.total_steps, "learner starting");
        }
        let (report, session) = tokio::task::spawn_blocking(move || (role::run(role, &session, &shutdown), session))
            .await
            .map_err(|_| Error::Run(format!("the {kind} thread panicked")))?;
        let _ = session.close().await;
        report
    })?;
    match report {
        Report::Actor(report) => tracing::info!(
            steps = report.steps,
            seconds = format!("{:.1}", report.seconds),
            steps_per_second = format!("{:.0}", report.steps_per_second()),
            bytes_per_step = format!("{:.0}", report.rollout_bytes as f64 / report.steps.max(1) as f64),
            restarts = report.restarts,
            weights_rejected = report.weights_rejected,
            "done"
        ),
        Report::Learner(progress) => tracing::info!(
            steps = progress.steps,
            updates = progress.updates,
            ep_rew_mean = progress.ep_rew_mean.map_or("-".into(), |r| format!("{r:.2}")),
            metrics = %run_dir.unwrap_or_default().join("metrics.csv").display(),
            "training stopped"
        ),
        Report::Segmenter(report) if process.json => {
            let text = serde_json::to_string_pretty(&report)
                .map_err(|e| Error::Run(format!("cannot write the report as JSON: {e}")))?;
            println!("{text}");
        }
        Report::Segmenter(report) => tracing::info!(
            requests = report.requests,
            frames = report.frames,
            errors = report.errors,
            rejected_queue_full = report.rejected_queue_full,
            expired = report.expired,
            mean_batch = format!("{:.1}", report.mean_batch),
            p50_ms = format!("{:.1}", report.latency_ms.p50),
            p99_ms = format!("{:.1}", report.latency_ms.p99),
            "segmentation service stopped"
        ),
        Report::Recorder(report) => {
            tracing::info!(
                messages = report.written.messages,
                images = report.written.image_messages,
                skipped = report.skipped,
                dropped_queue_full = report.dropped_queue_full,
                messages_per_second = format!("{:.0}", report.messages_per_second()),
                megabytes_per_second = format!("{:.1}", report.megabytes_per_second()),
                files = ?report.written.files,
                "recording stopped"
            );
            if let Some(why) = &report.failure {
                let file = report.ended_file.as_ref().map_or_else(|| "the file".into(), |f| f.display().to_string());
                return Err(Error::Run(format!(
                    "the recording stopped early: {why}. {file} reads up to its last complete chunk; {} messages \
                     that came after were not recorded",
                    report.dropped_write_failed
                )));
            }
        }
    }
    Ok(())
}
