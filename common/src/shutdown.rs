//! One shutdown signal for a whole process: async tasks await it, engine
//! threads poll it between steps. Triggered by Ctrl-C/SIGTERM in the binary,
//! by the test itself in tests.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use tokio::sync::watch;

/// Fires the shutdown; dropping it does not.
#[derive(Debug, Clone)]
pub struct ShutdownTrigger {
    flag: Arc<AtomicBool>,
    tx: Arc<watch::Sender<bool>>,
}

impl ShutdownTrigger {
    /// Asks everything holding a [`Shutdown`] to stop.
    pub fn trigger(&self) {
        self.flag.store(true, Ordering::SeqCst);
        self.tx.send_replace(true);
    }
}

/// Cheap to clone; every task and thread keeps one.
#[derive(Debug, Clone)]
pub struct Shutdown {
    flag: Arc<AtomicBool>,
    rx: watch::Receiver<bool>,
}

impl Shutdown {
    /// A new, untriggered signal and its trigger.
    pub fn new() -> (ShutdownTrigger, Shutdown) {
        let flag = Arc::new(AtomicBool::new(false));
        let (tx, rx) = watch::channel(false);
        (ShutdownTrigger { flag: flag.clone(), tx: Arc::new(tx) }, Shutdown { flag, rx })
    }

    /// True once triggered (for threads that poll between steps).
    pub fn is_triggered(&self) -> bool {
        self.flag.load(Ordering::SeqCst)
    }

    /// Resolves when triggered.
    pub async fn wait(&mut self) {
        // An error means every trigger is gone: nobody can stop us any more,
        // so treat it as "never", which is what the caller's select expects.
        if self.rx.wait_for(|&v| v).await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}

/// Ctrl-C/SIGTERM, and with `stdin_eof` the end of standard input (how
/// `segdoom train` stops the roles it starts, and why they stop if it
/// dies), trigger `trigger` (spawned on the current runtime).
pub fn stop_signals(trigger: ShutdownTrigger, stdin_eof: bool) {
    if stdin_eof {
        let t = trigger.clone();
        std::thread::spawn(move || {
            let _ = std::io::copy(&mut std::io::stdin(), &mut std::io::sink());
            tracing::info!("standard input closed: stopping");
            t.trigger();
        });
    }
    trigger_on_signals(trigger);
}

/// Triggers `trigger` on the first Ctrl-C or SIGTERM (spawned on the current
/// runtime).
pub fn trigger_on_signals(trigger: ShutdownTrigger) {
    tokio::spawn(async move {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            let mut term = match signal(SignalKind::terminate()) {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!(error = %e, "cannot listen for SIGTERM; Ctrl-C still works");
                    let _ = tokio::signal::ctrl_c().await;
                    trigger.trigger();
                    return;
                }
            };
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
        tracing::info!("shutdown requested");
        trigger.trigger();
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn trigger_reaches_tasks_and_threads() {
        let (trigger, shutdown) = Shutdown::new();
        let mut task_side = shutdown.clone();
        let task = tokio::spawn(async move { task_side.wait().await });
        let thread_side = shutdown.clone();
        let thread = std::thread::spawn(move || {
            while !thread_side.is_triggered() {
                std::thread::yield_now();
            }
        });
        assert!(!shutdown.is_triggered());
        trigger.trigger();
        tokio::time::timeout(std::time::Duration::from_secs(5), task).await.expect("task woke").expect("join");
        thread.join().expect("thread stopped");
    }
}
