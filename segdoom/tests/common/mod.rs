//! Helpers shared by the `segdoom` binary's integration tests.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::{Command, Output};

/// The built `segdoom` binary with an empty environment (what a user's
/// installed binary must cope with).
pub fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_segdoom"));
    c.env_clear();
    c
}

/// stdout and stderr of a finished command, for failure messages.
pub fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// A loopback TCP endpoint on a free port.
pub fn free_endpoint() -> String {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    format!("tcp/127.0.0.1:{port}")
}

/// Waits (up to 60 s) until a role of `kind` is live on `run`, reached as a
/// peer through `endpoint`: what `segdoom status --wait` is for.
pub fn wait_for_role(endpoint: &str, run: &str, kind: &str) {
    let out = bin()
        .args(["status", "--run", run, "--mode", "peer", "--connect", endpoint, "--no-multicast-scouting"])
        .args(["--wait", kind, "--timeout", "60"])
        .output()
        .unwrap();
    assert!(out.status.success(), "no {kind} came up on run {run}: {}", text(&out));
}

/// The thesis maps beside the checkout.
pub fn maps() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/maps/segdoom").canonicalize().unwrap()
}

/// Every live role's stats on `run`: `(kind, id) -> stats`, as `segdoom
/// status --json` prints them, reached as a peer through `endpoint`.
pub fn run_status(endpoint: &str, run: &str) -> BTreeMap<(String, String), BTreeMap<String, f64>> {
    let out = bin()
        .args(["status", "--run", run, "--mode", "peer", "--connect", endpoint, "--no-multicast-scouting", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["roles"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            let stats = r["stats"].as_object().unwrap().iter().map(|(k, v)| (k.clone(), v.as_f64().unwrap()));
            ((r["kind"].as_str().unwrap().into(), r["id"].as_str().unwrap().into()), stats.collect())
        })
        .collect()
}

/// One of the learner's stats in a [`run_status`] answer (0 when absent).
pub fn learner_stat(s: &BTreeMap<(String, String), BTreeMap<String, f64>>, key: &str) -> f64 {
    s.iter().find(|((kind, _), _)| kind == "learner").and_then(|(_, v)| v.get(key).copied()).unwrap_or(0.0)
}
