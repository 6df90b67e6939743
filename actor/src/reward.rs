//! The thesis reward (DESIGN.md section 5, "Reward per agent step"), from game
//! variables, with the original code's three quirks behind `thesis_compat`.
//!
//! Per agent step: frag +1, death -1, health +0.02 per HP gained and -0.01 per
//! HP lost (health read as `max(HEALTH, 0)`: a dead player's HEALTH can be
//! -999900), ammo +0.02 per unit gained and -0.01 per unit spent, damage dealt
//! +0.01 per HP, movement +0.00005 when the (x, y) displacement since the last
//! step exceeds 3 map units, else -0.0025 (thesis: 3 units suits frame skip 4,
//! since a Doom player accelerates at most 1.5625 units/tic^2).
//!
//! Ammo: ViZDoom's AMMO0..AMMO9 are per weapon *slot*, and report the ammo of
//! the slot's weapon whether or not the player owns it, so bullets appear in
//! AMMO2 and AMMO4 and cells in AMMO6 and AMMO7. We count each ammo type once
//! (slots 2, 3, 5, 6: bullets, shells, rockets, cells), gains and losses
//! separately. The original code instead summed the changes of the slots of
//! owned weapons (WEAPON0..9) and paid the net; `thesis_compat` does that.
//!
//! The quirks, reproduced only with `thesis_compat = true`:
//! 1. health is not reset on respawn, so the step after a death pays +2.0 for
//!    the respawn's 100 HP (fixed: respawning resets the health baseline too,
//!    not only the ammo and position ones);
//! 2. ViZDoom does not reset DAMAGECOUNT between episodes while the original
//!    code started every episode from 0, so the first step of later episodes
//!    pays for all earlier damage (fixed: the baseline is read at the start);
//! 3. timeouts were terminal, with no value bootstrap (fixed: a timeout is a
//!    truncation), see [`RewardConfig::end_flags`].
//!
//! In evaluation mode the reward is the frags gained this step, so an
//! episode's return is its final frag count (the thesis' score).

use serde::{Deserialize, Serialize};

/// Number of ViZDoom ammo (and weapon) variables: AMMO0..AMMO9.
pub const AMMO_TYPES: usize = 10;

/// One slot per ammo type: bullets (pistol), shells, rockets, cells (plasma).
const AMMO_TYPE_SLOTS: [usize; 4] = [2, 3, 5, 6];

/// The game variables of a step (the reward's and the analyses').
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Vars {
    /// FRAGCOUNT.
    pub frags: f64,
    /// DEATHCOUNT.
    pub deaths: f64,
    /// HEALTH.
    pub health: f64,
    /// ARMOR.
    pub armor: f64,
    /// DAMAGECOUNT (damage dealt to others).
    pub damage_count: f64,
    /// SELECTED_WEAPON (thesis: 2 pistol, 3 shotgun).
    pub selected_weapon: f64,
    /// SELECTED_WEAPON_AMMO.
    pub selected_weapon_ammo: f64,
    /// ANGLE, degrees.
    pub angle: f64,
    /// AMMO0..AMMO9 (per weapon slot).
    pub ammo: [f64; AMMO_TYPES],
    /// WEAPON0..WEAPON9: 1 when the weapon of that slot is owned.
    pub weapons: [f64; AMMO_TYPES],
    /// POSITION_X.
    pub x: f64,
    /// POSITION_Y.
    pub y: f64,
}

/// Reward constants and switches. Defaults are the thesis values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Per frag gained (thesis: +1).
    pub frag: f64,
    /// Per death (thesis: -1).
    pub death: f64,
    /// Per HP gained (thesis: +0.02).
    pub health_gained: f64,
    /// Per HP lost (thesis: -0.01).
    pub health_lost: f64,
    /// Per ammo unit gained, any type (thesis: +0.02).
    pub ammo_gained: f64,
    /// Per ammo unit spent, any type (thesis: -0.01).
    pub ammo_spent: f64,
    /// Per HP of damage dealt (thesis: +0.01).
    pub damage: f64,
    /// When the step moved more than `move_threshold` (thesis: +0.00005).
    pub moved: f64,
    /// When it did not (thesis: -0.0025).
    pub stood_still: f64,
    /// Displacement, in map units, that counts as moving (thesis: 3).
    pub move_threshold: f64,
    /// Reproduce the original code's quirks exactly (thesis runs: true).
    pub thesis_compat: bool,
    /// Evaluation: the reward is frags gained, nothing else.
    pub evaluation: bool,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            frag: 1.0,
            death: -1.0,
            health_gained: 0.02,
            health_lost: -0.01,
            ammo_gained: 0.02,
            ammo_spent: -0.01,
            damage: 0.01,
            moved: 0.00005,
            stood_still: -0.0025,
            move_threshold: 3.0,
            thesis_compat: false,
            evaluation: false,
        }
    }
}

impl RewardConfig {
    /// `(terminated, truncated)` for a step that ended the episode by the
    /// timeout: a truncation (bootstrap from the value), or terminal under
    /// `thesis_compat` as the original runs treated it.
    pub fn end_flags(&self, timed_out: bool) -> (bool, bool) {
        match (timed_out, self.thesis_compat) {
            (false, _) => (false, false),
            (true, true) => (true, false),
            (true, false) => (false, true),
        }
    }
}

/// The reward of one step, by term.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Breakdown {
    /// Frag term.
    pub frag: f64,
    /// Death term.
    pub death: f64,
    /// Health term.
    pub health: f64,
    /// Ammo term.
    pub ammo: f64,
    /// Damage term.
    pub damage: f64,
    /// Movement term.
    pub movement: f64,
}

impl Breakdown {
    /// The step's reward.
    pub fn total(&self) -> f64 {
        self.frag + self.death + self.health + self.ammo + self.damage + self.movement
    }
}

/// Turns successive game variables into rewards.
#[derive(Debug, Clone)]
pub struct RewardShaper {
    config: RewardConfig,
    last: Vars,
}

impl RewardShaper {
    /// A shaper for an episode starting at `start`.
    pub fn new(config: RewardConfig, start: &Vars) -> Self {
        let mut s = Self { config, last: *start };
        s.new_episode(start);
        s
    }

    /// The configuration.
    pub fn config(&self) -> &RewardConfig {
        &self.config
    }

    /// A new episode starts at `start`.
    pub fn new_episode(&mut self, start: &Vars) {
        self.last = *start;
        if self.config.thesis_compat {
            // Quirk 2: the original code assumed DAMAGECOUNT starts at 0.
            self.last.damage_count = 0.0;
        }
    }

    /// The agent respawned with `after` (call after `respawn_player`, before
    /// the next step). Outside `thesis_compat` the respawn's own changes (full
    /// health, pistol ammo, a new position) are not the agent's doing and pay
    /// nothing; frags, deaths and damage keep counting.
    pub fn respawned(&mut self, after: &Vars) {
        // The original code reset the ammo and position baselines on respawn,
        // but not the health one.
        self.last.ammo = after.ammo;
        self.last.weapons = after.weapons;
        self.last.x = after.x;
        self.last.y = after.y;
        if !self.config.thesis_compat {
            self.last.health = after.health;
        }
    }

    /// The reward for the step that led to `now`.
    pub fn step(&mut self, now: &Vars) -> Breakdown {
        let c = &self.config;
        let last = self.last;
        self.last = *now;
        let frags = now.frags - last.frags;
        if c.evaluation {
            return Breakdown { frag: frags, ..Breakdown::default() };
        }
        let signed = |delta: f64, up: f64, down: f64| if delta >= 0.0 { up * delta } else { down * -delta };
        let ammo = if c.thesis_compat {
            let net: f64 = (0..AMMO_TYPES).map(|i| (now.ammo[i] - last.ammo[i]) * now.weapons[i]).sum();
            signed(net, c.ammo_gained, c.ammo_spent)
        } else {
            AMMO_TYPE_SLOTS.iter().map(|&i| signed(now.ammo[i] - last.ammo[i], c.ammo_gained, c.ammo_spent)).sum()
        };
        let displacement = (now.x - last.x).hypot(now.y - last.y);
        let health = |v: &Vars| v.health.max(0.0);
        Breakdown {
            frag: c.frag * frags,
            death: c.death * (now.deaths - last.deaths),
            health: signed(health(now) - health(&last), c.health_gained, c.health_lost),
            ammo,
            damage: c.damage * (now.damage_count - last.damage_count),
            movement: if displacement > c.move_threshold { c.moved } else { c.stood_still },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    fn shaper(compat: bool) -> RewardShaper {
        RewardShaper::new(RewardConfig { thesis_compat: compat, ..RewardConfig::default() }, &start())
    }

    /// Pistol and shotgun owned; bullets show in slots 2 and 4 as in ViZDoom.
    fn start() -> Vars {
        let mut ammo = [0.0; AMMO_TYPES];
        ammo[2] = 50.0;
        ammo[4] = 50.0;
        ammo[3] = 8.0;
        let mut weapons = [0.0; AMMO_TYPES];
        weapons[1] = 1.0;
        weapons[2] = 1.0;
        weapons[3] = 1.0;
        Vars { health: 100.0, ammo, weapons, ..Vars::default() }
    }

    #[test]
    fn each_term_of_the_thesis_table() {
        let mut s = RewardShaper::new(RewardConfig::default(), &start());
        let mut v = start();
        // Stood still: only the movement penalty.
        assert!(close(s.step(&v).total(), -0.0025));
        // Moved 4 units, took 10 damage, dealt 25, fragged once.
        v.x += 4.0;
        v.health -= 10.0;
        v.damage_count += 25.0;
        v.frags += 1.0;
        let b = s.step(&v);
        assert!(close(b.movement, 0.00005) && close(b.health, -0.1) && close(b.damage, 0.25) && close(b.frag, 1.0));
        // Exactly 3 units is not "more than 3".
        v.y += 3.0;
        assert!(close(s.step(&v).movement, -0.0025));
        // A medikit: +25 HP.
        v.health += 25.0;
        assert!(close(s.step(&v).health, 0.5));
    }

    #[test]
    fn ammo_gained_and_spent_in_the_same_step() {
        for compat in [false, true] {
            let mut s = shaper(compat);
            let mut v = start();
            // Picked up a clip (+10 bullets, seen in slots 2 and 4) and fired a shell.
            v.ammo[2] += 10.0;
            v.ammo[4] += 10.0;
            v.ammo[3] -= 1.0;
            let b = s.step(&v);
            // Fixed: each type once, gains and losses apart. Compat: the net
            // change over owned slots (no chaingun, so slot 4 is not counted).
            let want = if compat { 9.0 * 0.02 } else { 10.0 * 0.02 - 0.01 };
            assert!(close(b.ammo, want), "compat {compat}: {b:?}");
        }
    }

    fn death_and_respawn(compat: bool) -> (f64, f64) {
        let mut s = shaper(compat);
        let mut v = start();
        v.health = -999_900.0; // killed (ViZDoom's HEALTH of a telefragged player)
        v.deaths = 1.0;
        let death_step = s.step(&v).total();
        // Respawn: full health, pistol ammo, another place.
        let mut r = start();
        r.deaths = 1.0;
        r.x = 500.0;
        s.respawned(&r);
        let after = s.step(&r).total();
        (death_step, after)
    }

    #[test]
    fn death_then_respawn() {
        // Health counts down to 0 only: 100 HP lost.
        let (death, after) = death_and_respawn(false);
        assert!(close(death, -1.0 - 1.0 - 0.0025), "{death}");
        assert!(close(after, -0.0025), "fixed: the respawn pays nothing, {after}");
        let (death, after) = death_and_respawn(true);
        assert!(close(death, -1.0 - 1.0 - 0.0025));
        // Quirk 1: +0.02 * 100 HP for the respawn (the thesis' +2.0).
        assert!(close(after, 2.0 - 0.0025), "compat {after}");
    }

    #[test]
    fn damage_count_across_an_episode_boundary() {
        for compat in [false, true] {
            let mut s = shaper(compat);
            let mut v = start();
            v.damage_count = 300.0;
            s.step(&v);
            // ViZDoom keeps DAMAGECOUNT at 300 into the next episode.
            let next = Vars { damage_count: 300.0, ..start() };
            s.new_episode(&next);
            let first = s.step(&next);
            let want = if compat { 3.0 } else { 0.0 };
            assert!(close(first.damage, want), "compat {compat}: {first:?}");
        }
    }

    #[test]
    fn timeouts_and_evaluation() {
        let fixed = RewardConfig::default();
        assert_eq!(fixed.end_flags(true), (false, true));
        assert_eq!(RewardConfig { thesis_compat: true, ..fixed.clone() }.end_flags(true), (true, false));
        assert_eq!(fixed.end_flags(false), (false, false));
        let mut s = RewardShaper::new(RewardConfig { evaluation: true, ..fixed }, &start());
        let mut v = start();
        v.frags = 2.0;
        v.health = 1.0;
        assert_eq!(s.step(&v).total(), 2.0, "evaluation pays frags only");
    }

    #[test]
    fn config_is_strict() {
        let typo = toml::from_str::<RewardConfig>("thesis_compat = true\nframe = 2.0");
        assert!(typo.is_err_and(|e| e.to_string().contains("frame")), "unknown fields are errors");
        let c: RewardConfig = toml::from_str("thesis_compat = true").expect("valid");
        assert!(c.thesis_compat && c.frag == 1.0);
    }
}
