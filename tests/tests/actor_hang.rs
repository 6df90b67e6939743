//! An engine that stops answering (SIGSTOP: alive, but its step never
//! returns, as when an engine dies holding ViZDoom's message-queue lock) is
//! given up on after `step_timeout_s` and replaced; the actor goes on.
//!
//! Its own test binary, so the only engines of this process are the actor's.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

#[test]
fn a_hung_engine_is_replaced_after_the_step_timeout() {
    let (report, chunks, victim) = support::disturbed_actor("t-hang", "-STOP", 3.0);
    // The replaced engine is still stopped: end it.
    std::process::Command::new("kill").args(["-9", &victim.to_string()]).status().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(300));
    assert_eq!((report.restarts, report.episodes_dropped), (1, 1));
    assert_eq!(report.steps_per_env, 400);
    assert_eq!(chunks.iter().map(|c| c.sequence).collect::<Vec<_>>(), (0..report.chunks).collect::<Vec<u64>>());
    let starts = chunks.iter().flat_map(|c| c.envs[0].steps.iter()).filter(|s| s.episode_start).count();
    assert_eq!(starts, 2, "the first episode and the replacement's");
    // ViZDoom's close() returns before its process has exited (seen: ~0.2 s
    // later): give the engines a bounded moment to go.
    let t0 = std::time::Instant::now();
    while !support::engines().is_empty() && t0.elapsed() < std::time::Duration::from_secs(5) {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let after = support::engines();
    let states: Vec<String> =
        after.iter().map(|p| std::fs::read_to_string(format!("/proc/{p}/stat")).unwrap_or_default()).collect();
    assert!(after.is_empty(), "engines left behind: {after:?} (victim {victim}): {states:?}");
}
