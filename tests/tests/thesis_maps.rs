//! Every thesis map, chosen by the name `--wad` takes, plays a real
//! deathmatch with 8 bots for a few hundred tics; Map 2 hands the agent a
//! shotgun on every (re)spawn through its own ACS (thesis section "Map 2"),
//! which no other map does; and the thesis' per-map ViZDoom configs differ
//! in their WAD only, with the settings segdoom plays by default.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use segdoom_actor::game::{DoomGame, GameConfig};
use segdoom_common::maps::{self, THESIS_MAPS};

fn maps_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/maps/segdoom")
}

/// SELECTED_WEAPON and the weapon slots count from 0 (fist): the pistol is
/// 2, the shotgun 3 (the thesis' weapon-usage table reads these values).
const SHOTGUN: usize = 3;

#[test]
fn every_thesis_map_plays_and_only_map2_spawns_with_a_shotgun() {
    let dir = maps_dir();
    // The first frame of each map, same seed: the Map 1 variants share the
    // geometry (the same labels) and differ in textures (other pixels).
    let mut first: Vec<(Vec<u8>, Vec<u8>)> = Vec::new();
    for m in THESIS_MAPS {
        let wad = maps::resolve(&maps::wad_arg(m.name).unwrap(), None, Some(&dir)).unwrap();
        let config = GameConfig { seed: Some(5), ..GameConfig::thesis_map(&dir, m.file) };
        assert_eq!(config.wad.as_deref(), Some(wad.as_path()), "{}", m.name);
        let mut game = DoomGame::start(config).unwrap_or_else(|e| panic!("{}: {e}", m.name));
        let o = game.observe().unwrap().expect("a state after the start");
        first.push((o.rgb, o.labels_buffer));
        // Per life: the weapon state over its first steps.
        let mut lives: Vec<Vec<(f64, f64, f64)>> = vec![Vec::new()];
        let (mut walls, mut players) = (0usize, 0usize);
        // 80 steps x 4 tics = 320 tics, with two deaths forced (a console
        // `kill`) so that respawns are seen whatever the bots do.
        for step in 0..80 {
            if step == 30 || step == 55 {
                game.send_game_command("kill").unwrap();
            }
            if game.respawn_if_dead().unwrap() {
                lives.push(Vec::new());
            }
            assert!(!game.is_episode_finished().unwrap(), "{}: 320 tics are within the 5250-tic episode", m.name);
            game.step(if step % 4 == 0 { 0 } else { 10 }).unwrap();
            if game.is_player_dead().unwrap() {
                continue;
            }
            let v = game.vars().unwrap();
            lives.last_mut().unwrap().push((v.selected_weapon, v.weapons[SHOTGUN], v.ammo[SHOTGUN]));
            game.with_state(|s| {
                walls += s.labels_buffer.iter().filter(|&&l| l == 1).count();
                players += s.labels.iter().filter(|(_, n)| *n == "DoomPlayer").count();
            })
            .unwrap();
        }
        assert!(walls > 0, "{}: walls in the labels buffer", m.name);
        let lives: Vec<_> = lives.into_iter().filter(|l| !l.is_empty()).collect();
        assert!(lives.len() >= 3, "{}: the forced deaths respawned the agent: {lives:?}", m.name);
        for (i, life) in lives.iter().enumerate() {
            // The first alive step of a life: too early to have picked a
            // shotgun up anywhere.
            let (selected, has_shotgun, shells) = life[0];
            if m.name == "map2" {
                assert!(has_shotgun == 1.0 && shells > 0.0, "map2 life {i}: spawned with a loaded shotgun: {life:?}");
                // SetWeapon raises it; a switch from the pistol takes a few tics.
                assert!(
                    life.iter().take(3).any(|w| w.0 == SHOTGUN as f64),
                    "map2 life {i}: the shotgun is in hand: {life:?}"
                );
            } else {
                assert!(
                    selected == 2.0 && has_shotgun == 0.0,
                    "{} life {i}: spawned with the pistol: {life:?}",
                    m.name
                );
            }
        }
        assert!(players > 0, "{}: the 8 bots are seen in play", m.name);
    }
    let (map1, wall, all) = (&first[0], &first[1], &first[2]);
    assert!(map1.1 == wall.1 && map1.1 == all.1, "the Map 1 variants share Map 1's geometry");
    assert!(map1.0 != wall.0 && wall.0 != all.0 && map1.0 != all.0, "each variant has its own textures");
}

/// The thesis' ViZDoom config of each map (`bots_deathmatch_{1,2s,3}.cfg`)
/// names that map's WAD and otherwise holds the settings segdoom plays every
/// map with (its resolution, 320x240, is the one setting the thesis code
/// overrode: it played 256x144, DESIGN.md section 5).
#[test]
fn the_thesis_configs_differ_in_their_wad_only() {
    let dir = maps_dir();
    let defaults = GameConfig::default();
    let mut bodies = Vec::new();
    for m in THESIS_MAPS {
        let text = std::fs::read_to_string(dir.join(m.cfg)).unwrap();
        let setting = |key: &str| {
            text.lines().find_map(|l| {
                let (k, v) = l.split_once('=')?;
                (k.trim() == key).then(|| v.trim().to_string())
            })
        };
        let scenario = setting("doom_scenario_path").unwrap();
        let map1_variant = m.name.starts_with("map1-alt");
        if !map1_variant {
            assert_eq!(scenario, m.file, "{}", m.cfg);
        }
        assert_eq!(setting("doom_map"), None, "{}: ViZDoom's default map, MAP01", m.cfg);
        assert_eq!(defaults.map, "MAP01");
        assert_eq!(setting("episode_timeout"), Some(defaults.episode_timeout.to_string()), "{}", m.cfg);
        assert_eq!(setting("render_hud"), Some(defaults.render_hud.to_string()), "{}", m.cfg);
        for (key, value) in [("death_penalty", "0"), ("living_reward", "0"), ("render_crosshair", "false")] {
            assert_eq!(setting(key).as_deref(), Some(value), "{}: {key}", m.cfg);
        }
        bodies.push(text.replace(&scenario, "WAD").trim_end().to_string());
    }
    assert!(bodies.windows(2).all(|w| w[0] == w[1]), "the thesis configs differ beyond their WAD");
}
