//! Secure by default, with real processes and zenoh on loopback.
//!
//! - At its defaults a role listens on loopback only and opens no UDP
//!   socket (no multicast scouting): checked on the learner's own sockets.
//! - With `--tls`: a peer without a certificate of the cluster's CA cannot
//!   connect to the router; the router's access control keeps an actor's
//!   (or any non-learner's) puts on `weights` and replies on
//!   `weights/latest` from every subscriber, and a learner's puts on
//!   `rollout/*`, while the owners' go through; and a whole `segdoom train
//!   --tls` run trains.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::{bin, free_endpoint, text};
use segdoom_common::bus::{BusArgs, Mode};
use segdoom_common::tls::Role;
use zenoh::Wait;

/// Kills a child process if the test ends early.
struct Reap(std::process::Child);

impl Drop for Reap {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `(local address, port)` of sockets.
type Sockets = Vec<(String, u16)>;

/// `(local address, port)` of every TCP listening socket and every UDP
/// socket of process `pid`, from its fds and /proc/net.
fn sockets(pid: u32) -> (Sockets, Sockets) {
    let inodes: std::collections::HashSet<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
        .filter_map(|l| l.to_str()?.strip_prefix("socket:[")?.strip_suffix(']').map(String::from))
        .collect();
    let read = |file: &str, listening_only: bool| -> Vec<(String, u16)> {
        let text = std::fs::read_to_string(format!("/proc/{pid}/net/{file}")).unwrap_or_default();
        text.lines()
            .skip(1)
            .filter_map(|line| {
                let f: Vec<&str> = line.split_whitespace().collect();
                // local_address rem_address st ... inode (field 9)
                let (local, state, inode) = (f.get(1)?, f.get(3)?, f.get(9)?);
                if !inodes.contains(*inode) || (listening_only && *state != "0A") {
                    return None;
                }
                let (addr, port) = local.split_once(':')?;
                Some((decode_addr(addr), u16::from_str_radix(port, 16).ok()?))
            })
            .collect()
    };
    let tcp = [read("tcp", true), read("tcp6", true)].concat();
    let udp = [read("udp", false), read("udp6", false)].concat();
    (tcp, udp)
}

/// /proc/net's hex address (little-endian words) as text.
fn decode_addr(hex: &str) -> String {
    let bytes: Vec<u8> = (0..hex.len() / 2).map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).unwrap()).collect();
    let words: Vec<u8> = bytes.chunks(4).flat_map(|w| w.iter().rev().copied().collect::<Vec<_>>()).collect();
    match words.len() {
        4 => std::net::Ipv4Addr::new(words[0], words[1], words[2], words[3]).to_string(),
        16 => std::net::Ipv6Addr::from(<[u8; 16]>::try_from(words.as_slice()).unwrap()).to_string(),
        _ => hex.to_string(),
    }
}

#[test]
fn a_role_at_its_defaults_listens_on_loopback_only() {
    let dir = tempfile::tempdir().unwrap();
    let log = std::fs::File::create(dir.path().join("learner.log")).unwrap();
    // No bus flag at all, and no router to reach: the learner still starts.
    let learner = bin()
        .args(["learner", "--preset", "cartpole", "--run", "defaults", "--run-dir"])
        .arg(dir.path().join("run"))
        .stdout(std::process::Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    let learner = Reap(learner);
    let pid = learner.0.id();
    let log = || std::fs::read_to_string(dir.path().join("learner.log")).unwrap_or_default();
    // Up once it serves weights/latest (the log says it is starting).
    let deadline = Instant::now() + Duration::from_secs(60);
    while !log().contains("learner starting") {
        assert!(Instant::now() < deadline, "the learner did not start: {}", log());
        std::thread::sleep(Duration::from_millis(200));
    }
    std::thread::sleep(Duration::from_secs(2));
    let (tcp, udp) = sockets(pid);
    eprintln!("learner at its defaults: TCP listening {tcp:?}, UDP {udp:?}");
    assert!(!tcp.is_empty(), "found no listening socket: the check would pass on anything");
    for (addr, port) in &tcp {
        assert!(addr == "127.0.0.1" || addr == "::1", "listens on {addr}:{port}, not loopback only");
    }
    assert!(udp.is_empty(), "UDP sockets open (multicast scouting?): {udp:?}");
}

/// A client session through the router at `endpoint`, showing `role`'s
/// certificate from `certs` (or none).
fn client(
    runtime: &tokio::runtime::Runtime,
    endpoint: &str,
    certs: Option<&Path>,
    role: Role,
) -> zenoh::Result<zenoh::Session> {
    let bus = BusArgs {
        mode: Some(Mode::Client),
        connect: vec![endpoint.to_string()],
        tls: certs.map(Path::to_path_buf),
        role: Some(role),
        ..BusArgs::default()
    };
    let config = bus.zenoh_config().unwrap();
    runtime.block_on(async { zenoh::open(config).await })
}

/// `segdoom certs --out dir`.
fn certs(dir: &Path) {
    let out = bin().args(["certs", "--out"]).arg(dir).args(["--hosts", "localhost"]).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
}

/// Whether `put` by `from` on `key` reaches a subscriber of `to`, trying
/// for `patience` (puts repeat: subscriptions take a moment to propagate).
fn reaches(from: &zenoh::Session, to: &zenoh::Session, key: &str, patience: Duration) -> bool {
    reaches_via(from, to, key, key, patience)
}

/// Whether a put by `from` on `put_key` (a wildcard, say) reaches a
/// subscriber of `to` on `key`.
fn reaches_via(from: &zenoh::Session, to: &zenoh::Session, put_key: &str, key: &str, patience: Duration) -> bool {
    let sub = to.declare_subscriber(key).wait().unwrap();
    let deadline = Instant::now() + patience;
    while Instant::now() < deadline {
        from.put(put_key, "x").wait().unwrap();
        if sub.recv_timeout(Duration::from_millis(200)).unwrap().is_some() {
            return true;
        }
    }
    false
}

/// Whether a `get` by `asker` on `key` gets a reply from a queryable that
/// `server` declares there.
fn answers(server: &zenoh::Session, asker: &zenoh::Session, key: &str, patience: Duration) -> bool {
    let queryable = server
        .declare_queryable(key)
        .callback({
            let key = key.to_string();
            move |q| {
                let _ = q.reply(key.clone(), "rogue").wait();
            }
        })
        .wait()
        .unwrap();
    let deadline = Instant::now() + patience;
    let mut got = false;
    while !got && Instant::now() < deadline {
        let replies = asker.get(key).timeout(Duration::from_millis(500)).wait().unwrap();
        got = replies.iter().any(|r| r.result().is_ok());
        std::thread::sleep(Duration::from_millis(100));
    }
    drop(queryable);
    got
}

#[test]
fn tls_takes_only_certified_roles_and_enforces_who_puts_what() {
    let dir = tempfile::tempdir().unwrap();
    let ours = dir.path().join("certs");
    certs(&ours);
    let theirs = dir.path().join("other-ca");
    certs(&theirs);
    let endpoint = free_endpoint().replacen("tcp/", "tls/", 1);
    let log = std::fs::File::create(dir.path().join("router.log")).unwrap();
    let router = bin()
        .args(["router", "--tls"])
        .arg(&ours)
        .args(["--listen", &endpoint])
        .stdout(std::process::Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    let _router = Reap(router);
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    // The learner's certificate connects (retrying while the router starts).
    let deadline = Instant::now() + Duration::from_secs(30);
    let learner = loop {
        match client(&runtime, &endpoint, Some(&ours), Role::Learner) {
            Ok(s) => break s,
            Err(e) if Instant::now() < deadline => {
                eprintln!("router not up yet: {e}");
                std::thread::sleep(Duration::from_millis(300));
            }
            Err(e) => panic!("the learner's certificate was refused: {e}"),
        }
    };
    // No certificate, or one from another CA: no session at all.
    assert!(client(&runtime, &endpoint, None, Role::Observer).is_err(), "a peer without TLS connected");
    assert!(client(&runtime, &endpoint, Some(&theirs), Role::Actor).is_err(), "another CA's certificate connected");
    // Plain TCP to the TLS port gets nowhere either.
    assert!(client(&runtime, &endpoint.replacen("tls/", "tcp/", 1), None, Role::Observer).is_err());

    let actor = client(&runtime, &endpoint, Some(&ours), Role::Actor).unwrap();
    let observer = client(&runtime, &endpoint, Some(&ours), Role::Observer).unwrap();
    let short = Duration::from_secs(3);
    let long = Duration::from_secs(15);
    // Weights: the learner's reach an actor; an actor's or an observer's
    // reach no one. The allowed case first: it also waits out the start.
    assert!(reaches(&learner, &actor, "segdoom/t/weights", long), "the learner's weights did not arrive");
    assert!(!reaches(&actor, &observer, "segdoom/t/weights", short), "an actor's put on weights got through");
    assert!(!reaches(&observer, &actor, "segdoom/t/weights", short), "an observer's put on weights got through");
    // Nor by a wildcard that includes the key.
    assert!(!reaches_via(&actor, &observer, "segdoom/t/**", "segdoom/t/weights", short), "a wildcard put got through");
    // weights/latest: only the learner's queryable answers.
    assert!(
        answers(&learner, &observer, "segdoom/t/weights/latest", long),
        "the learner's weights/latest went unanswered"
    );
    assert!(!answers(&actor, &observer, "segdoom/t/weights/latest", short), "an actor answered weights/latest");
    // Central inference (segdoom/<run>/act) is served by the learner's process only.
    assert!(answers(&learner, &actor, "segdoom/t/act", long), "the learner's act queryable went unanswered");
    assert!(!answers(&actor, &observer, "segdoom/t/act", short), "an actor answered act");
    // Rollouts: an actor's reach the learner; the learner's or an
    // observer's on an actor's key reach no one.
    assert!(reaches(&actor, &learner, "segdoom/t/rollout/a1", long), "an actor's rollout did not arrive");
    assert!(!reaches(&learner, &observer, "segdoom/t/rollout/a1", short), "the learner's put on rollout got through");
    assert!(!reaches(&observer, &learner, "segdoom/t/rollout/a1", short), "an observer's put on rollout got through");
    // Everything else is open to every certified role.
    assert!(reaches(&observer, &learner, "segdoom/t/stats/x", long), "stats did not arrive");
}

#[test]
fn a_whole_run_trains_under_tls() {
    let dir = tempfile::tempdir().unwrap();
    let certs_dir = dir.path().join("certs");
    certs(&certs_dir);
    let run_dir = dir.path().join("run");
    let out = bin()
        .args(["train", "--preset", "cartpole", "--run", "tls", "--actors", "2", "--total-steps", "4096", "--tls"])
        .arg(&certs_dir)
        .arg("--run-dir")
        .arg(&run_dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("checkpoint/state.json")).unwrap()).unwrap();
    let updates = state["updates"].as_u64().unwrap_or(0);
    assert!(updates >= 2, "updates under TLS: {state}");
}
