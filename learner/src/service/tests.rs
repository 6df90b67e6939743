//! The service's tests: the sync deadline over the intake.

use std::path::Path;

use super::*;
use crate::intake::tests::{chunk, learner};

/// Sync with three actors: one delivers, one is late, one dies mid-way.
/// Nothing of an incomplete rollout trains, and nobody waits forever.
#[test]
fn sync_updates_go_on_without_late_and_dead_actors() {
    let config: &'static LearnerConfig =
        Box::leak(Box::new(LearnerConfig { min_actors: 1, ..LearnerConfig::default() }));
    let mut l = learner(config, Path::new("/nonexistent"), &State::default());
    let all: BTreeSet<String> = ["a", "b", "c"].map(String::from).into();
    let on = |actor: &str| format!("segdoom/r/rollout/{actor}");
    assert_eq!(l.accept(&on("a"), chunk("a", 0, &[3, 3], true), 3, &all), 0);
    assert_eq!(l.accept(&on("b"), chunk("b", 0, &[3], false), 3, &all), 0);
    assert_eq!(l.accept(&on("c"), chunk("c", 0, &[3, 3, 3], false), 3, &all), 0);
    assert_eq!(l.sync_ready(&all, false), (false, 0), "b and c are still collecting");
    // c dies: its partial rollout goes, a and b remain.
    let live: BTreeSet<String> = ["a", "b"].map(String::from).into();
    assert_eq!(l.drop_gone(&live), 3);
    assert_eq!(l.counts.dropped_left, 3);
    assert_eq!(l.sync_ready(&live, false), (false, 0));
    // The deadline: b's partial rollout goes, a's trains.
    assert_eq!(l.sync_ready(&live, true), (true, 1));
    assert_eq!(l.counts.dropped_late, 1);
    let (rollout, samples, _) = l.rollout(3).unwrap();
    assert_eq!((rollout.len(), samples), (2, 2), "only a's complete rollout");
    // b's end of the old rollout comes late: stale, and not done for v4.
    assert_eq!(l.accept(&on("b"), chunk("b", 1, &[3], true), 4, &live), 1);
    assert!(!l.done.contains("b"));
    // With min_actors 2, one delivered rollout is not enough even late.
    let two: &'static LearnerConfig = Box::leak(Box::new(LearnerConfig { min_actors: 2, ..LearnerConfig::default() }));
    let mut l = learner(two, Path::new("/nonexistent"), &State::default());
    assert_eq!(l.accept(&on("a"), chunk("a", 0, &[3], true), 3, &live), 0);
    assert_eq!(l.sync_ready(&live, true), (false, 0));
    assert_eq!(rollout_timeout(two, None), Duration::from_secs(600));
    assert_eq!(rollout_timeout(two, Some(Duration::from_secs(30))), Duration::from_secs(120));
    assert_eq!(rollout_timeout(two, Some(Duration::from_secs(1))), Duration::from_secs(60));
}
