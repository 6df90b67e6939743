//! The reward on live game variables of a real Map 1 deathmatch with 8 bots:
//! every step's reward is the sum of its thesis terms computed by hand from
//! the variables ViZDoom reported, deaths are followed by respawns that pay
//! nothing outside thesis_compat, and the variables are plausible.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use segdoom_actor::game::{DoomGame, GameConfig};
use segdoom_actor::reward::{RewardConfig, RewardShaper};

#[test]
fn live_rewards_follow_the_game_variables() {
    let maps = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/maps/segdoom");
    let config = GameConfig { seed: Some(11), ..GameConfig::thesis_map(&maps, "bots_deathmatch_map1.wad") };
    let mut game = DoomGame::start(config).expect("Map 1");
    let start = game.vars().expect("vars");
    assert_eq!(start.health, 100.0, "a fresh player has 100 HP");
    assert!(start.ammo[2] > 0.0 && start.weapons[2] == 1.0, "starts with a loaded pistol: {start:?}");
    let mut shaper = RewardShaper::new(RewardConfig::default(), &start);
    let (mut moved, mut fired) = (0, false);
    for step in 0..300 {
        if game.respawn_if_dead().expect("respawn") {
            shaper.respawned(&game.vars().expect("vars"));
        }
        let before = game.vars().expect("vars");
        // Fire now and then; otherwise run forward while turning, so walls do
        // not stop us for long.
        game.step(if step % 5 == 0 { 0 } else { 10 + (step / 20) % 2 }).expect("step");
        let after = game.vars().expect("vars");
        // The fast path (the state's own variable array) reads the same values.
        if let Some(from_state) = game.with_state(|s| s.vars).expect("state") {
            assert_eq!(from_state, after, "step {step}");
        }
        let b = shaper.step(&after);
        // Recompute by hand from what ViZDoom reported.
        let dh = after.health.max(0.0) - before.health.max(0.0);
        let health = if dh >= 0.0 { 0.02 * dh } else { 0.01 * dh };
        assert!((b.health - health).abs() < 1e-9, "step {step}: {b:?} vs {before:?} -> {after:?}");
        assert!((b.frag - (after.frags - before.frags)).abs() < 1e-9);
        assert!((b.death + (after.deaths - before.deaths)).abs() < 1e-9);
        assert!((b.damage - 0.01 * (after.damage_count - before.damage_count)).abs() < 1e-9);
        let d = (after.x - before.x).hypot(after.y - before.y);
        assert_eq!(b.movement, if d > 3.0 { 0.00005 } else { -0.0025 });
        moved += usize::from(d > 3.0);
        fired |= after.ammo[2] < before.ammo[2];
        assert!(b.total().is_finite() && b.total().abs() < 10.0, "step {step}: {b:?}");
    }
    assert!(moved > 200, "running forward while turning moves: {moved} of 300 steps");
    assert!(fired, "firing spends pistol ammo");
}
