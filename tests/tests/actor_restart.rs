//! An engine that dies mid-episode (SIGKILL to its process) is restarted:
//! the broken episode is dropped and counted, the stream continues with
//! consecutive sequence numbers and a new trajectory, and when the actor
//! stops no engine process is left. On vizdoom's bundled default map.
//!
//! Its own test binary, so the only engines of this process are the actor's.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

#[test]
fn a_killed_engine_is_restarted_and_its_episode_dropped() {
    // A killed engine can leave ViZDoom's client waiting forever (when it
    // died holding the message-queue lock): then the step timeout acts.
    let (report, chunks, _) = support::disturbed_actor("t-restart", "-9", 5.0);
    assert_eq!((report.restarts, report.episodes_dropped), (1, 1));
    assert_eq!(report.steps_per_env, 400);
    assert_eq!(chunks.len() as u64, report.chunks);
    assert_eq!(chunks.iter().map(|c| c.sequence).collect::<Vec<_>>(), (0..report.chunks).collect::<Vec<u64>>());
    let steps: Vec<_> = chunks.iter().flat_map(|c| c.envs[0].steps.iter()).collect();
    // The steps of the broken episode still in the open chunk are gone; the
    // stream goes on with a fresh trajectory.
    assert!(steps.len() < 400, "{} steps kept", steps.len());
    let starts = steps.iter().filter(|s| s.episode_start).count();
    assert_eq!(starts, 2, "the first episode and the one after the restart");
    assert!(steps.iter().all(|s| s.frames.len() == 1 && s.action < 18));
    let after = support::engines();
    assert!(after.is_empty(), "engines left behind: {after:?}");
}
