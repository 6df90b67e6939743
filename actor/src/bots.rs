//! The thesis' non-neural baseline (§Additional Game Arguments & Bots, the
//! "ZCajun bots" row of every results table; DESIGN.md section 5): bot-only
//! matches of 9 ZCajun bots, watched by a passive, invulnerable observer in
//! the agent's seat, scored by the best bot's frags.
//!
//! The observer is the host player: `+sv_cheats 1` lets `iddqd` make it
//! invulnerable to stray shots, and `bot_observer 1` makes the bots ignore
//! it. Both go in after every `new_episode()`: the engine's deathmatch
//! rebirth on a new map clears cheats, and the bots are re-added then. Seen
//! here: without `bot_observer` the observer died 5 to 12 times per episode
//! (telefragged by respawning bots, which `iddqd` does not stop); with both,
//! never, provided no bots are in the game when the engine starts: with the
//! agent games' bots added at `init()`, some seeds telefragged the observer
//! in every `new_episode()`'s restart (seed 1000000: once per episode, 6 of
//! 6), before any command can reach the engine. So the engine starts with
//! none, and each episode adds its 9 after the restart (0 deaths in 48
//! episodes over 8 seeds).

use crate::game::{DoomGame, GameConfig};
use crate::{Error, Result};

/// Bots in a bot-only match (thesis: 9, where agent matches have 8).
pub const BOTS: u32 = 9;

/// Tics per observer step. The observer never acts, so it only needs to
/// look in (for a respawn it should never need) once a second (35 tics);
/// the bots play every tic whatever this is.
pub const OBSERVER_TICS: u32 = 35;

/// The engine argument that allows cheats (the thesis' bot-only matches).
const CHEATS: &str = "+sv_cheats 1";

/// One bot-only episode, as the game counted it.
#[derive(Debug, Clone, PartialEq)]
pub struct BotEpisode {
    /// Each bot's frags (`PLAYER2_FRAGCOUNT`...: the observer is player 1),
    /// in player order.
    pub bot_frags: Vec<f64>,
    /// The observer's frags (must stay 0: it never shoots).
    pub observer_frags: f64,
    /// The observer's deaths (must stay 0: it is invulnerable and ignored).
    pub observer_deaths: f64,
    /// Players in the game at the end, the observer included
    /// (`PLAYER_COUNT`; 10 when all 9 bots joined).
    pub players: u32,
}

impl BotEpisode {
    /// The episode's score: the best bot's frags (the thesis' baseline).
    pub fn best(&self) -> f64 {
        self.bot_frags.iter().copied().fold(f64::NAN, f64::max)
    }
}

/// An engine that plays bot-only matches.
pub struct BotMatch {
    game: DoomGame,
}

impl BotMatch {
    /// Starts an engine for `game` with the thesis' bot-only settings: 9
    /// bots and cheats allowed; everything else (map, timeout, respawn
    /// rules) as the agents played.
    pub fn start(mut game: GameConfig) -> Result<Self> {
        // None at init (see the module's notes); `play_episode` adds them.
        game.bots = 0;
        if !game.game_args.contains(CHEATS) {
            game.game_args = format!("{} {CHEATS}", game.game_args.trim_end());
        }
        Ok(Self { game: DoomGame::start(game)? })
    }

    /// Plays one whole episode and reads every player's frags.
    pub fn play_episode(&mut self) -> Result<BotEpisode> {
        // `new_episode` removes the last episode's bots after the restart.
        self.game.new_episode()?;
        for _ in 0..BOTS {
            self.game.send_game_command("addbot")?;
        }
        self.game.send_game_command("iddqd")?;
        self.game.send_game_command("bot_observer 1")?;
        while !self.game.is_episode_finished()? {
            self.game.idle(OBSERVER_TICS)?;
            self.game.respawn_if_dead()?;
        }
        let players = self.game.variable("PLAYER_COUNT")?;
        if !(1.0..=16.0).contains(&players) {
            return Err(Error::Config(format!("the game reports {players} players")));
        }
        let players = players as u32;
        let bot_frags =
            (2..=players).map(|p| self.game.variable(&format!("PLAYER{p}_FRAGCOUNT"))).collect::<Result<_>>()?;
        Ok(BotEpisode {
            bot_frags,
            observer_frags: self.game.variable("FRAGCOUNT")?,
            observer_deaths: self.game.variable("DEATHCOUNT")?,
            players,
        })
    }
}
