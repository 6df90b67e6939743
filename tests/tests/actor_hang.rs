//! An engine that stops answering (SIGSTOP: alive, but its step never
//! returns, as when an engine dies holding ViZDoom's message-queue lock) is
//! given up on after `step_timeout_s` and replaced; the actor goes on.
//!
//! Its own test binary, so the only engines of this process are the actor's.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::{Arc, Mutex};
use std::time::Duration;

use prost::Message;
use segdoom_actor::acting::PolicyKind;
use segdoom_actor::service::{self, ActorConfig};
use segdoom_common::bus::BusArgs;
use segdoom_common::keys::{self, RunId};
use segdoom_common::shutdown::Shutdown;
use segdoom_proto::v1::RolloutChunk;
use zenoh::Wait;

/// Live (not zombie) `vizdoom` children of this process.
fn engines() -> Vec<i32> {
    let me = std::process::id() as i32;
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else { continue };
        // pid (comm) state ppid ...
        let Some((head, rest)) = stat.rsplit_once(") ") else { continue };
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let comm = head.split_once(" (").map_or("", |(_, c)| c);
        if comm == "vizdoom" && fields.get(1) == Some(&me.to_string().as_str()) && fields[0] != "Z" {
            out.push(head.split_once(' ').unwrap().0.parse().unwrap());
        }
    }
    out
}

#[test]
fn a_hung_engine_is_replaced_after_the_step_timeout() {
    let run = RunId::new("t-hang").unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let test = zenoh::open(BusArgs::loopback(vec![ep.clone()], vec![]).zenoh_config().unwrap()).wait().unwrap();
    let actor_session = zenoh::open(BusArgs::loopback(vec![], vec![ep]).zenoh_config().unwrap()).wait().unwrap();
    let chunks = Arc::new(Mutex::new(Vec::<RolloutChunk>::new()));
    let c = chunks.clone();
    let _sub = test
        .declare_subscriber(keys::rollout_all(&run).unwrap())
        .callback(move |s| c.lock().unwrap().push(RolloutChunk::decode(&*s.payload().to_bytes()).unwrap()))
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));

    // The default config plays vizdoom's bundled multi_deathmatch.wad.
    let config = ActorConfig {
        run: run.to_string(),
        id: Some("h0".into()),
        envs: 1,
        chunk_steps: 40,
        policy: PolicyKind::Random,
        weights_query_ms: 100,
        // A killed engine can leave ViZDoom's client waiting forever (when
        // it died holding the message-queue lock): then this timeout acts.
        step_timeout_s: 3.0,
        ..ActorConfig::default()
    };
    let actor = std::thread::spawn(move || {
        let (_t, shutdown) = Shutdown::new();
        service::run(&config, &actor_session, Some(400), &shutdown).expect("the actor survives its engine")
    });
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    while chunks.lock().unwrap().len() < 2 {
        assert!(std::time::Instant::now() < deadline, "no chunks within 120 s");
        std::thread::sleep(Duration::from_millis(5));
    }
    let victims = engines();
    assert_eq!(victims.len(), 1, "one engine: {victims:?}");
    std::process::Command::new("kill").args(["-STOP", &victims[0].to_string()]).status().unwrap();
    let report = actor.join().unwrap();
    // The replaced engine is still stopped: end it.
    std::process::Command::new("kill").args(["-9", &victims[0].to_string()]).status().unwrap();
    std::thread::sleep(Duration::from_millis(500));

    assert_eq!((report.restarts, report.episodes_dropped), (1, 1));
    assert_eq!(report.steps_per_env, 400);
    let chunks = chunks.lock().unwrap();
    assert_eq!(chunks.len() as u64, report.chunks);
    assert_eq!(chunks.iter().map(|c| c.sequence).collect::<Vec<_>>(), (0..report.chunks).collect::<Vec<u64>>());
    let steps: Vec<_> = chunks.iter().flat_map(|c| c.envs[0].steps.iter()).collect();
    // The steps of the broken episode still in the open chunk are gone; the
    // stream goes on with a fresh trajectory.
    assert!(steps.len() < 400, "{} steps kept", steps.len());
    let starts = steps.iter().filter(|s| s.episode_start).count();
    assert_eq!(starts, 2, "the first episode and the one after the restart");
    assert!(steps.iter().all(|s| s.frames.len() == 1 && s.action < 18));
    let after = engines();
    assert!(after.is_empty(), "engines left behind: {after:?}");
}
