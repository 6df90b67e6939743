//! `segdoom status`: the live roles of a run (from liveliness) with each
//! one's latest `ComponentStats` (served by every role on its stats key),
//! and waiting until given roles are up, which is what a compose
//! healthcheck or a script waits on.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::{Duration, Instant};

use segdoom_common::bus::BusArgs;
use segdoom_common::keys::{ComponentKind, RunId};
use segdoom_common::presence::{latest_stats, live_roles};
use segdoom_proto::v1::ComponentStats;
use serde::Serialize;

use crate::{Error, Result};

/// One live role.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RoleStatus {
    /// `learner`, `actor`, `segmenter` or `recorder`.
    pub kind: String,
    /// Its component id.
    pub id: String,
    /// Its latest stats (empty until it published any).
    pub stats: BTreeMap<String, f64>,
}

/// A run as the bus shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunStatus {
    /// The run id.
    pub run: String,
    /// Every live role, learner first.
    pub roles: Vec<RoleStatus>,
}

impl RunStatus {
    /// How many roles of `kind` are live.
    pub fn count(&self, kind: ComponentKind) -> usize {
        self.roles.iter().filter(|r| r.kind == kind.as_str()).count()
    }

    /// The run as a table: one line per role with what matters for its kind.
    pub fn table(&self) -> String {
        let mut out = format!("run {}: {} live role(s)\n", self.run, self.roles.len());
        for r in &self.roles {
            let v = |k: &str| r.stats.get(k).map_or("-".to_string(), |x| format!("{x:.0}"));
            let detail = match r.kind.as_str() {
                "learner" => format!(
                    "policy v{}  updates {}  steps {}  samples/s {}  actors {}",
                    v("policy_version"),
                    v("updates"),
                    v("steps"),
                    v("samples_per_second"),
                    v("live_actors")
                ),
                "actor" => format!(
                    "policy v{}  steps {}  steps/s {}  episodes {}  restarts {}",
                    v("policy_version"),
                    v("steps"),
                    v("steps_per_second"),
                    v("episodes"),
                    v("engine_restarts")
                ),
                "segmenter" => format!(
                    "requests {}  frames/s {}  queue {}",
                    v("requests"),
                    v("frames_per_second"),
                    v("queue_depth")
                ),
                "recorder" => format!(
                    "messages {}  messages/s {}  files {}  write errors {}",
                    v("messages"),
                    v("messages_per_second"),
                    v("files"),
                    v("write_errors")
                ),
                _ => format!("messages {}  messages/s {}", v("messages"), v("messages_per_second")),
            };
            let _ = writeln!(out, "  {:<9} {:<24} {detail}{}", r.kind, r.id, refusals(&r.stats));
        }
        out
    }
}

/// What a role refused (`rejected_<reason>`, messages) and dropped
/// (`dropped_<reason>`, samples), the non-zero counters only.
fn refusals(stats: &BTreeMap<String, f64>) -> String {
    let mut out = String::new();
    for (prefix, label) in [("rejected_", "rejected"), ("dropped_", "dropped")] {
        let parts: Vec<String> = stats
            .iter()
            .filter_map(|(k, v)| Some((k.strip_prefix(prefix)?, v)))
            .filter(|(_, v)| **v > 0.0)
            .map(|(k, v)| format!("{k} {v:.0}"))
            .collect();
        if !parts.is_empty() {
            let _ = write!(out, "  {label}: {}", parts.join(", "));
        }
    }
    out
}

/// The live roles of `run` and their latest stats.
pub fn query(session: &zenoh::Session, run: &RunId, timeout: Duration) -> Result<RunStatus> {
    let live = live_roles(session, run, timeout)?;
    let mut stats: BTreeMap<String, BTreeMap<String, f64>> = BTreeMap::new();
    for (id, bytes) in latest_stats(session, run, timeout)? {
        if let Ok(s) = segdoom_proto::decode::<ComponentStats>(&bytes) {
            stats.insert(id, s.values.into_iter().collect());
        }
    }
    let roles = live
        .into_iter()
        .map(|(kind, id)| RoleStatus {
            kind: kind.as_str().into(),
            stats: stats.get(&id).cloned().unwrap_or_default(),
            id,
        })
        .collect();
    Ok(RunStatus { run: run.to_string(), roles })
}

/// The session `status` reads through: a client of the router when
/// `--connect` names one (the mode can still be given).
pub fn status_bus(bus: &BusArgs) -> BusArgs {
    let mut b = bus.clone();
    if b.mode.is_none() && !b.connect.is_empty() {
        b.mode = Some(segdoom_common::bus::Mode::Client);
    }
    b
}

/// Opens a session and reads `run`; with `wait`, retries (the session too:
/// the router may not be up yet) until at least one role of each kind in
/// `wait` is live, or `timeout` passes.
pub fn wait_for(bus: &BusArgs, run: &RunId, wait: &[ComponentKind], timeout: Duration) -> Result<RunStatus> {
    let deadline = Instant::now() + timeout;
    // zenoh needs a multi-thread runtime.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|source| Error::Io { what: "cannot start the async runtime".into(), source })?;
    let bus = status_bus(bus);
    let mut session: Option<zenoh::Session> = None;
    let mut last_error = String::from("no answer yet");
    loop {
        if session.is_none() {
            match runtime.block_on(bus.open()) {
                Ok(s) => session = Some(s),
                Err(e) => last_error = e.to_string(),
            }
        }
        if let Some(s) = &session {
            let left = deadline.saturating_duration_since(Instant::now());
            let status = query(s, run, left.clamp(Duration::from_millis(200), Duration::from_secs(2)))?;
            let missing: Vec<&str> = wait.iter().filter(|k| status.count(**k) == 0).map(|k| k.as_str()).collect();
            if missing.is_empty() {
                let _ = runtime.block_on(async { s.close().await });
                return Ok(status);
            }
            last_error = format!("not live yet: {}", missing.join(", "));
        }
        if Instant::now() >= deadline {
            if let Some(s) = session {
                let _ = runtime.block_on(async { s.close().await });
            }
            return Err(Error::Run(format!("run {run}: {last_error} after {:.0} s", timeout.as_secs_f64())));
        }
        std::thread::sleep(Duration::from_millis(300));
    }
}

/// `segdoom status`: waits as [`wait_for`] does (`timeout` in seconds,
/// checked) and prints the run as a table, or as JSON.
pub fn show(bus: &BusArgs, run: &str, wait: &[ComponentKind], timeout: f64, json: bool) -> Result<()> {
    let run = RunId::new(run.to_string())?;
    if !(timeout > 0.0 && timeout <= 86_400.0) {
        return Err(Error::Run(format!("--timeout {timeout}: give a number of seconds from 0 to 86400")));
    }
    let status = wait_for(bus, &run, wait, Duration::from_secs_f64(timeout))?;
    if json {
        let text = serde_json::to_string_pretty(&status)
            .map_err(|e| Error::Run(format!("cannot write the status as JSON: {e}")))?;
        println!("{text}");
    } else {
        print!("{}", status.table());
    }
    Ok(())
}
