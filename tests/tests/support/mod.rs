//! What the engine-failure tests share: an actor on loopback zenoh whose
//! engine the test disturbs with a signal once two chunks are out.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use prost::Message;
use segdoom_actor::config::ActorConfig;
use segdoom_actor::service::{self, ActorReport};
use segdoom_common::bus::BusArgs;
use segdoom_common::keys::{self, RunId};
use segdoom_common::shutdown::Shutdown;
use segdoom_inference::PolicyKind;
use segdoom_proto::v1::RolloutChunk;
use zenoh::Wait;

/// Live (not zombie) `vizdoom` children of this process.
pub fn engines() -> Vec<i32> {
    let me = std::process::id().to_string();
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else { continue };
        // pid (comm) state ppid ...
        let Some((head, rest)) = stat.rsplit_once(") ") else { continue };
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let comm = head.split_once(" (").map_or("", |(_, c)| c);
        if comm == "vizdoom" && fields.get(1) == Some(&me.as_str()) && fields[0] != "Z" {
            out.push(head.split_once(' ').unwrap().0.parse().unwrap());
        }
    }
    out
}

/// Runs a 1-env random actor for 400 steps on vizdoom's bundled default map
/// (the default config), sends `signal` to its engine after two chunks, and
/// returns the report, every chunk received and the signalled engine's pid.
pub fn disturbed_actor(run: &str, signal: &str, step_timeout_s: f64) -> (ActorReport, Vec<RolloutChunk>, i32) {
    let run = RunId::new(run).unwrap();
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
    let config = ActorConfig {
        run: run.to_string(),
        id: Some("a0".into()),
        envs: 1,
        chunk_steps: 40,
        policy: PolicyKind::Random,
        weights_query_ms: 100,
        step_timeout_s,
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
    std::process::Command::new("kill").args([signal, &victims[0].to_string()]).status().unwrap();
    let report = actor.join().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let chunks = chunks.lock().unwrap().clone();
    (report, chunks, victims[0])
}
