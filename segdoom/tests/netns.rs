//! A run spread over three hosts: network namespaces on this machine, joined
//! by veth pairs. The router and the learner live in `hub`; one actor in each
//! of `a1` and `a2`. Every process is bound to its own namespace's address,
//! the actors and the learner are zenoh clients of the router, multicast
//! scouting is off, and all traffic stays on the namespaces this test made
//! (needs root and `ip`, as CI has; `SEGDOOM_SKIP_NETNS=1` skips it).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_segdoom");
/// The hub's address towards a1 and a2 (a /24 each, inside our namespaces only).
const HUB1: &str = "10.231.1.1";
const HUB2: &str = "10.231.2.1";

fn sh(args: &[&str]) -> Output {
    let out = Command::new("ip").args(args).output().expect("run ip");
    assert!(out.status.success(), "ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
    out
}

/// The namespaces and every process in them; dropping it (the test passed or
/// panicked) kills the processes and removes the namespaces.
struct Hosts {
    names: [String; 3],
    children: Vec<(String, Child)>,
}

impl Hosts {
    fn create() -> Self {
        let p = format!("sd{}", std::process::id() % 100_000);
        let names = [format!("{p}-hub"), format!("{p}-a1"), format!("{p}-a2")];
        let hosts = Self { names, children: Vec::new() };
        for n in &hosts.names {
            // One left by a killed run of a process with the same pid.
            let _ = Command::new("ip").args(["netns", "del", n]).output();
            sh(&["netns", "add", n]);
            sh(&["-n", n, "link", "set", "lo", "up"]);
        }
        for (i, (hub_ip, actor)) in [(HUB1, &hosts.names[1]), (HUB2, &hosts.names[2])].into_iter().enumerate() {
            let (h, a) = (format!("{p}h{i}"), format!("{p}a{i}"));
            sh(&["link", "add", &h, "type", "veth", "peer", "name", &a]);
            sh(&["link", "set", &h, "netns", &hosts.names[0]]);
            sh(&["link", "set", &a, "netns", actor]);
            sh(&["-n", &hosts.names[0], "addr", "add", &format!("{hub_ip}/24"), "dev", &h]);
            sh(&["-n", &hosts.names[0], "link", "set", &h, "up"]);
            let actor_ip = hub_ip.replace(".1.1", ".1.2").replace(".2.1", ".2.2");
            sh(&["-n", actor, "addr", "add", &format!("{actor_ip}/24"), "dev", &a]);
            sh(&["-n", actor, "link", "set", &a, "up"]);
        }
        hosts
    }

    /// `segdoom ARGS` in namespace `host`, with an empty environment, its
    /// log in `logs/<name>.log`. It stops when this test's end of its stdin
    /// closes, so even a killed test leaves nothing running.
    fn spawn(&mut self, host: usize, name: &str, args: &[&str], logs: &Path) {
        let log = std::fs::File::create(logs.join(format!("{name}.log"))).unwrap();
        let child = Command::new("ip")
            .args(["netns", "exec", &self.names[host], "env", "-i", BIN])
            .args(args)
            .arg("--stop-on-stdin-eof")
            .stdin(Stdio::piped())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .unwrap();
        self.children.push((name.to_string(), child));
    }

    /// `segdoom ARGS` in `host`, run to the end.
    fn run(&self, host: usize, args: &[&str]) -> Output {
        Command::new("ip").args(["netns", "exec", &self.names[host], "env", "-i", BIN]).args(args).output().unwrap()
    }

    /// Takes the hub's end of actor host `host`'s link down (a partition)
    /// or up again (healed).
    fn link(&self, host: usize, up: bool) {
        let p = self.names[0].trim_end_matches("-hub");
        let dev = format!("{p}h{}", host - 1);
        sh(&["-n", &self.names[0], "link", "set", &dev, if up { "up" } else { "down" }]);
    }

    /// Every TCP listener of `host` (`ss -ltnp`).
    fn listeners(&self, host: usize) -> Vec<String> {
        let out = Command::new("ip").args(["netns", "exec", &self.names[host], "ss", "-Hltnp"]).output().unwrap();
        String::from_utf8_lossy(&out.stdout).lines().map(str::to_string).collect()
    }

    fn assert_running(&mut self, logs: &Path) {
        for (name, child) in &mut self.children {
            if let Some(status) = child.try_wait().unwrap() {
                let log = std::fs::read_to_string(logs.join(format!("{name}.log"))).unwrap_or_default();
                panic!("{name} exited ({status}):\n{log}");
            }
        }
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for (_, c) in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
        for n in &self.names {
            let _ = Command::new("ip").args(["netns", "del", n]).status();
        }
    }
}

/// `segdoom status --json` from `host`, waiting for `wait` up to `timeout` s.
fn status(hosts: &Hosts, host: usize, router: &str, wait: &[&str], timeout: &str) -> Option<serde_json::Value> {
    let mut args = vec!["status", "--run", "netns", "--connect", router, "--json", "--timeout", timeout];
    if !wait.is_empty() {
        args.push("--wait");
        args.extend_from_slice(wait);
    }
    let out = hosts.run(host, &args);
    if !out.status.success() {
        eprintln!("status from {}: {}", hosts.names[host], String::from_utf8_lossy(&out.stderr).trim());
    }
    out.status.success().then(|| serde_json::from_slice(&out.stdout).unwrap())
}

/// `(kind, id) -> stats` of a status document.
fn roles(doc: &serde_json::Value) -> Vec<(String, String, serde_json::Value)> {
    doc["roles"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["kind"].as_str().unwrap().into(), r["id"].as_str().unwrap().into(), r["stats"].clone()))
        .collect()
}

#[test]
fn a_run_spread_over_three_hosts_trains() {
    if std::env::var_os("SEGDOOM_SKIP_NETNS").is_some() {
        eprintln!("skipped: SEGDOOM_SKIP_NETNS is set");
        return;
    }
    let root = Command::new("id").arg("-u").output().map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
    assert!(root.unwrap_or(false), "needs root for ip netns (CI runs as root); SEGDOOM_SKIP_NETNS=1 skips it");
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    std::fs::create_dir(&logs).unwrap();
    // The cartpole preset, run long enough to watch it (it is stopped below)
    // with actor stats every half second.
    let preset =
        std::fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/cartpole.toml")).unwrap();
    let config = dir.path().join("run.toml");
    let body = preset
        .replace("run = \"cartpole\"", "run = \"netns\"")
        .replace("[actor]\n", "[actor]\nstats_interval_s = 0.5\n")
        .replace("total_steps = 200000", "total_steps = 10000000");
    assert!(body.contains("run = \"netns\"") && body.contains("total_steps = 10000000"));
    std::fs::write(&config, body).unwrap();
    let config = config.to_str().unwrap().to_string();
    let run_dir = dir.path().join("run");

    let mut hosts = Hosts::create();
    let r1 = format!("tcp/{HUB1}:7447");
    let r2 = format!("tcp/{HUB2}:7447");
    // Nothing to wait for yet: status says so and exits non-zero.
    let out = hosts.run(1, &["status", "--run", "netns", "--connect", &r1, "--wait", "learner", "--timeout", "2"]);
    assert!(!out.status.success(), "no router, no learner: {}", String::from_utf8_lossy(&out.stdout));

    hosts.spawn(0, "router", &["router", "--listen", &r1, "--listen", &r2], &logs);
    // The router is up once status opens a session through it (the roles
    // would wait for it anyway; this checks status can tell).
    assert!(status(&hosts, 2, &r2, &[], "30").is_some(), "the router did not come up");
    let client = ["--mode", "client", "--no-multicast-scouting"];
    let learner: Vec<&str> = ["learner", "--config", &config, "--run-dir", run_dir.to_str().unwrap(), "--connect", &r1]
        .into_iter()
        .chain(client)
        .collect();
    hosts.spawn(0, "learner", &learner, &logs);
    for (host, router) in [(1, &r1), (2, &r2)] {
        let actor: Vec<&str> = ["actor", "--config", &config, "--connect", router].into_iter().chain(client).collect();
        hosts.spawn(host, &format!("actor-host{host}"), &actor, &logs);
    }

    // From an actor host: the learner and the actors come up.
    let up = status(&hosts, 1, &r1, &["learner", "actor"], "60");
    hosts.assert_running(&logs);
    assert!(up.is_some(), "status --wait learner actor timed out");

    // Watch until the learner has done 20 updates with both actors, and each
    // actor host has acted with two increasing policy versions.
    let deadline = Instant::now() + Duration::from_secs(150);
    let mut versions: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    let (mut updates, mut learner_saw) = (0.0, 0.0f64);
    let last = loop {
        hosts.assert_running(&logs);
        let doc = status(&hosts, 2, &r2, &[], "5");
        if let Some(doc) = &doc {
            for (kind, id, stats) in roles(doc) {
                match kind.as_str() {
                    "learner" => {
                        updates = stats["updates"].as_f64().unwrap_or(0.0);
                        learner_saw = learner_saw.max(stats["live_actors"].as_f64().unwrap_or(0.0));
                    }
                    "actor" => {
                        if let Some(v) = stats["policy_version"].as_f64() {
                            let seen = versions.entry(id).or_default();
                            if seen.last() != Some(&v) {
                                seen.push(v);
                            }
                        }
                    }
                    _ => {}
                }
            }
        }
        let increasing =
            versions.len() == 2 && versions.values().all(|v| v.len() >= 2 && v.windows(2).all(|w| w[0] < w[1]));
        if updates >= 20.0 && learner_saw >= 2.0 && increasing {
            break doc.unwrap();
        }
        assert!(
            Instant::now() < deadline,
            "after 150 s: {updates} updates, the learner saw {learner_saw} actors, versions {versions:?}"
        );
        std::thread::sleep(Duration::from_millis(500));
    };
    println!("{}", serde_json::to_string_pretty(&last).unwrap());
    let rs = roles(&last);
    let actors: Vec<&String> = rs.iter().filter(|r| r.0 == "actor").map(|r| &r.1).collect();
    assert_eq!(actors.len(), 2, "status lists both actors: {rs:?}");
    assert_ne!(actors[0], actors[1], "default ids differ on one host name");

    // Every listener is its own namespace's address or loopback.
    let own = [vec![HUB1, HUB2], vec!["10.231.1.2"], vec!["10.231.2.2"]];
    for (host, addrs) in own.iter().enumerate() {
        println!("{} listeners: {:?}", hosts.names[host], hosts.listeners(host));
        for line in hosts.listeners(host) {
            let local = line.split_whitespace().nth(3).unwrap_or_default();
            let ok =
                local.starts_with("127.") || local.starts_with("[::1]") || addrs.iter().any(|a| local.starts_with(a));
            assert!(ok, "{}: listener on {local}: {line}", hosts.names[host]);
            assert!(!local.starts_with("0.0.0.0") && !local.starts_with("[::]") && !local.starts_with('*'), "{line}");
        }
    }
    let hub = hosts.listeners(0);
    assert!(hub.iter().any(|l| l.contains(&format!("{HUB1}:7447"))), "the router listens on the hub: {hub:?}");

    // Partitions: actor host 2 cut off from the router and healed. The run
    // never stalls (the learner goes on without it once zenoh's lease, 10 s,
    // says it is gone), and it is back in training within the lease + 5 s
    // of healing. CI cuts it once for 15 s; scripts/faults for 2, 15, 60 s.
    let full = std::env::var_os("SEGDOOM_FAULTS_FULL").is_some();
    let cuts: &[u64] = if full { &[2, 15, 60] } else { &[15] };
    let learner_updates = |doc: &serde_json::Value| {
        roles(doc).iter().find(|r| r.0 == "learner").and_then(|r| r.2["updates"].as_f64()).unwrap_or(0.0)
    };
    let learner_version = |doc: &serde_json::Value| {
        roles(doc).iter().find(|r| r.0 == "learner").and_then(|r| r.2["policy_version"].as_f64()).unwrap_or(0.0)
    };
    let actor_versions = |doc: &serde_json::Value| -> Vec<f64> {
        roles(doc).iter().filter(|r| r.0 == "actor").map(|r| r.2["policy_version"].as_f64().unwrap_or(-1.0)).collect()
    };
    for &secs in cuts {
        let before = status(&hosts, 1, &r1, &[], "5").expect("status before the cut");
        let cut_at = Instant::now();
        hosts.link(2, false);
        // While it lasts, from the other actor host: updates go on (once the
        // lease has run out, for cuts longer than it).
        let (mut during, mut version) = (learner_updates(&before), learner_version(&before));
        while cut_at.elapsed() < Duration::from_secs(secs) {
            if let Some(doc) = status(&hosts, 1, &r1, &[], "2") {
                during = during.max(learner_updates(&doc));
                version = version.max(learner_version(&doc));
            }
            std::thread::sleep(Duration::from_millis(500));
        }
        hosts.link(2, true);
        let healed = Instant::now();
        hosts.assert_running(&logs);
        if secs >= 15 {
            assert!(during > learner_updates(&before), "the run stalled during a {secs} s partition");
        }
        // Back: both actors live and each acting with a version newer than
        // the learner's at the heal.
        let back = loop {
            let doc = status(&hosts, 1, &r1, &[], "2");
            if let Some(doc) = &doc {
                let versions = actor_versions(doc);
                if versions.len() == 2 && versions.iter().all(|v| *v > version) && learner_updates(doc) > during + 1.0 {
                    break healed.elapsed();
                }
            }
            assert!(healed.elapsed() < Duration::from_secs(60), "not back 60 s after a {secs} s partition: {doc:?}");
            std::thread::sleep(Duration::from_millis(500));
        };
        println!(
            "partition {secs} s: updates {} -> {during} during it; both actors training again {:.1} s after healing",
            learner_updates(&before),
            back.as_secs_f64()
        );
        assert!(back < Duration::from_secs(15), "back only {back:?} after healing a {secs} s partition");
    }
}
