//! One ViZDoom deathmatch, configured exactly as the thesis (DESIGN.md
//! section 5, "Game"), through the embedded `vizdoom` package.

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::PyList;
use serde::{Deserialize, Serialize};

use crate::reward::Vars;
use crate::{Error, Result, actions};

/// The thesis game arguments.
pub const THESIS_GAME_ARGS: &str = "-host 1 -deathmatch +viz_nocheat 0 +cl_run 1 +name AGENT +colorset 0 \
     +sv_forcerespawn 1 +sv_respawnprotect 1 +sv_nocrouch 1 +sv_noexit 1";

/// The game variables segdoom reads every step, in this order: the reward's
/// and the analyses' (DESIGN.md section 5). They come with each state as one
/// array (`set_available_game_variables`), so a step reads them in one go.
pub const VARIABLES: [&str; 30] = [
    "FRAGCOUNT",
    "DEATHCOUNT",
    "HEALTH",
    "ARMOR",
    "DAMAGECOUNT",
    "SELECTED_WEAPON",
    "SELECTED_WEAPON_AMMO",
    "POSITION_X",
    "POSITION_Y",
    "ANGLE",
    "AMMO0",
    "AMMO1",
    "AMMO2",
    "AMMO3",
    "AMMO4",
    "AMMO5",
    "AMMO6",
    "AMMO7",
    "AMMO8",
    "AMMO9",
    "WEAPON0",
    "WEAPON1",
    "WEAPON2",
    "WEAPON3",
    "WEAPON4",
    "WEAPON5",
    "WEAPON6",
    "WEAPON7",
    "WEAPON8",
    "WEAPON9",
];

/// [`Vars`] from values in the order of [`VARIABLES`].
pub fn vars_from(values: &[f64]) -> Result<Vars> {
    if values.len() != VARIABLES.len() {
        return Err(Error::Config(format!("{} game variables, expected {}", values.len(), VARIABLES.len())));
    }
    let mut v = Vars {
        frags: values[0],
        deaths: values[1],
        health: values[2],
        armor: values[3],
        damage_count: values[4],
        selected_weapon: values[5],
        selected_weapon_ammo: values[6],
        x: values[7],
        y: values[8],
        angle: values[9],
        ..Vars::default()
    };
    v.ammo.copy_from_slice(&values[10..20]);
    v.weapons.copy_from_slice(&values[20..30]);
    Ok(v)
}

/// How to run the game. Defaults are the thesis values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GameConfig {
    /// The WAD; `None` uses `multi_deathmatch.wad` bundled with vizdoom.
    pub wad: Option<PathBuf>,
    /// The map inside the WAD (thesis: MAP01).
    pub map: String,
    /// A ZCajun bots file (`+viz_bots_path`); `None` uses vizdoom's own. The
    /// thesis maps come with theirs (`maps/segdoom/bots.cfg`).
    pub bots_cfg: Option<PathBuf>,
    /// Screen width (thesis: 256).
    pub width: u32,
    /// Screen height (thesis: 144).
    pub height: u32,
    /// Tics per agent step (thesis: 4).
    pub frame_skip: u32,
    /// Bots added after every new episode (thesis: 8).
    pub bots: u32,
    /// Episode length in tics (thesis: 5250 = 150 s).
    pub episode_timeout: u32,
    /// Engine arguments (thesis: [`THESIS_GAME_ARGS`]).
    pub game_args: String,
    /// Render the HUD (thesis: on).
    pub render_hud: bool,
    /// Seed of the engine's RNG.
    pub seed: Option<u32>,
}

impl Default for GameConfig {
    fn default() -> Self {
        Self {
            wad: None,
            map: "MAP01".into(),
            bots_cfg: None,
            width: 256,
            height: 144,
            frame_skip: 4,
            bots: 8,
            episode_timeout: 5250,
            game_args: THESIS_GAME_ARGS.into(),
            render_hud: true,
            seed: None,
        }
    }
}

impl GameConfig {
    /// The thesis Map 1 from a `maps/segdoom` directory.
    pub fn thesis_map(maps_dir: &std::path::Path, wad: &str) -> Self {
        Self { wad: Some(maps_dir.join(wad)), bots_cfg: Some(maps_dir.join("bots.cfg")), ..Self::default() }
    }

    /// Checks the values before an engine is started.
    pub fn validate(&self) -> Result<()> {
        for (what, p) in [("wad", &self.wad), ("bots_cfg", &self.bots_cfg)] {
            if let Some(p) = p
                && !p.is_file()
            {
                return Err(Error::Config(format!("{what} {} does not exist", p.display())));
            }
        }
        // ViZDoom splits game arguments on spaces, so +viz_bots_path cannot
        // carry a path with whitespace.
        if let Some(p) = &self.bots_cfg
            && p.to_string_lossy().chars().any(char::is_whitespace)
        {
            return Err(Error::Config(format!(
                "bots_cfg {} contains whitespace, which ViZDoom's argument parser splits: move or link it",
                p.display()
            )));
        }
        if self.frame_skip == 0 {
            return Err(Error::Config("frame_skip must be at least 1".into()));
        }
        if self.bots > 15 {
            return Err(Error::Config(format!("{} bots: a deathmatch holds at most 15 besides the agent", self.bots)));
        }
        Ok(())
    }
}

/// One observation: RGB (H x W x 3) and the labels it was rendered with.
#[derive(Debug, Clone, Default)]
pub struct Observation {
    /// RGB24 pixels.
    pub rgb: Vec<u8>,
    /// The labels buffer (H x W).
    pub labels_buffer: Vec<u8>,
    /// `(value, object_name)` of every visible object, in ViZDoom's order.
    pub labels: Vec<(u8, String)>,
}

/// The current state, borrowed from ViZDoom's buffers.
#[derive(Debug, Clone, Copy)]
pub struct State<'a> {
    /// RGB24 pixels, H x W x 3.
    pub rgb: &'a [u8],
    /// The labels buffer, H x W.
    pub labels_buffer: &'a [u8],
    /// `(value, object_name)` of every visible object, in ViZDoom's order.
    pub labels: &'a [(u8, &'a str)],
    /// The game variables of this state.
    pub vars: Vars,
}

/// A running engine.
pub struct DoomGame {
    game: Py<PyAny>,
    config: GameConfig,
    buttons: Vec<Py<PyList>>,
}

impl DoomGame {
    /// Starts an engine for `config` (headless).
    pub fn start(config: GameConfig) -> Result<Self> {
        config.validate()?;
        // Serialized: engines started from several threads import vizdoom.
        let (game, buttons) = segdoom_pyhost::with_python_serialized(|py| {
            let vzd = py.import("vizdoom")?;
            let game = vzd.getattr("DoomGame")?.call0()?;
            let wad = match &config.wad {
                Some(p) => p.to_string_lossy().into_owned(),
                None => {
                    let dir: String = vzd.getattr("scenarios_path")?.extract()?;
                    format!("{dir}/multi_deathmatch.wad")
                }
            };
            game.call_method1("set_doom_scenario_path", (wad,))?;
            game.call_method1("set_doom_map", (&config.map,))?;
            let res_name = format!("RES_{}X{}", config.width, config.height);
            let res = vzd.getattr("ScreenResolution")?.getattr(res_name.as_str()).map_err(|_| {
                pyo3::exceptions::PyValueError::new_err(format!(
                    "ViZDoom has no {}x{} resolution (see vizdoom.ScreenResolution)",
                    config.width, config.height
                ))
            })?;
            game.call_method1("set_screen_resolution", (res,))?;
            game.call_method1("set_screen_format", (vzd.getattr("ScreenFormat")?.getattr("RGB24")?,))?;
            for (m, on) in [
                ("set_labels_buffer_enabled", true),
                ("set_depth_buffer_enabled", false),
                ("set_automap_buffer_enabled", false),
                ("set_render_hud", config.render_hud),
                ("set_render_crosshair", false),
                ("set_render_weapon", true),
                ("set_render_decals", false),
                ("set_render_particles", false),
                ("set_window_visible", false),
            ] {
                game.call_method1(m, (on,))?;
            }
            game.call_method1("set_episode_timeout", (config.episode_timeout,))?;
            game.call_method1("set_death_penalty", (0.0,))?;
            game.call_method1("set_living_reward", (0.0,))?;
            let gv = vzd.getattr("GameVariable")?;
            for v in VARIABLES {
                game.call_method1("add_available_game_variable", (gv.getattr(v)?,))?;
            }
            let button = vzd.getattr("Button")?;
            for b in actions::BUTTONS {
                game.call_method1("add_available_button", (button.getattr(b)?,))?;
            }
            let mut args = config.game_args.clone();
            if let Some(bots) = &config.bots_cfg {
                args.push_str(&format!(" +viz_bots_path {}", bots.display()));
            }
            game.call_method1("add_game_args", (args,))?;
            game.call_method1("set_mode", (vzd.getattr("Mode")?.getattr("PLAYER")?,))?;
            if let Some(seed) = config.seed {
                game.call_method1("set_seed", (seed,))?;
            }
            game.call_method0("init")?;
            let buttons = (0..actions::ACTIONS.len())
                .map(|i| PyList::new(py, actions::buttons(i).unwrap_or_default()).map(|l| l.unbind()))
                .collect::<PyResult<Vec<_>>>()?;
            Ok((game.unbind(), buttons))
        })?;
        let mut g = Self { game, config, buttons };
        g.add_bots()?;
        Ok(g)
    }

    /// `removebots`, then `addbot` once per configured bot (the thesis does
    /// this after every `new_episode()`).
    fn add_bots(&mut self) -> Result<()> {
        segdoom_pyhost::with_python(|py| {
            let g = self.game.bind(py);
            g.call_method1("send_game_command", ("removebots",))?;
            for _ in 0..self.config.bots {
                g.call_method1("send_game_command", ("addbot",))?;
            }
            Ok(())
        })?;
        Ok(())
    }

    /// Sends a console command to the engine (ViZDoom's `send_game_command`),
    /// as the thesis sent `addbot`/`removebots`; it takes effect on the next tic.
    pub fn send_game_command(&mut self, command: &str) -> Result<()> {
        segdoom_pyhost::with_python(|py| self.game.bind(py).call_method1("send_game_command", (command,)).map(drop))?;
        Ok(())
    }

    /// Lets `tics` tics pass with no button pressed: the bot-only
    /// baseline's observer (the 18 thesis actions have no idle one).
    pub fn idle(&mut self, tics: u32) -> Result<()> {
        let none = vec![0.0_f64; actions::BUTTONS.len()];
        segdoom_pyhost::with_python(|py| {
            self.game.bind(py).call_method1("make_action", (none, tics.max(1))).map(drop)
        })?;
        Ok(())
    }

    /// One game variable by its ViZDoom name (`PLAYER3_FRAGCOUNT`, ...),
    /// read from the engine whether or not it is among [`VARIABLES`].
    pub fn variable(&self, name: &str) -> Result<f64> {
        Ok(segdoom_pyhost::with_python(|py| {
            let v = py.import("vizdoom")?.getattr("GameVariable")?.getattr(name)?;
            self.game.bind(py).call_method1("get_game_variable", (v,))?.extract()
        })?)
    }

    /// The configuration this engine runs.
    pub fn config(&self) -> &GameConfig {
        &self.config
    }

    /// Starts a new episode with fresh bots.
    pub fn new_episode(&mut self) -> Result<()> {
        segdoom_pyhost::with_python(|py| self.game.bind(py).call_method0("new_episode").map(drop))?;
        self.add_bots()
    }

    /// True when the episode timed out.
    pub fn is_episode_finished(&self) -> Result<bool> {
        Ok(segdoom_pyhost::with_python(|py| self.game.bind(py).call_method0("is_episode_finished")?.extract())?)
    }

    /// Respawns the agent if it is dead; returns whether it was.
    pub fn respawn_if_dead(&mut self) -> Result<bool> {
        Ok(segdoom_pyhost::with_python(|py| {
            let g = self.game.bind(py);
            let dead: bool = g.call_method0("is_player_dead")?.extract()?;
            if dead {
                g.call_method0("respawn_player")?;
            }
            Ok(dead)
        })?)
    }

    /// Plays action `index` of the thesis set for `frame_skip` tics. The engine
    /// releases the GIL while it runs.
    pub fn step(&mut self, index: usize) -> Result<f64> {
        let Some(buttons) = self.buttons.get(index) else {
            return Err(Error::Config(format!("action {index} out of range (0..{})", self.buttons.len())));
        };
        Ok(segdoom_pyhost::with_python(|py| {
            self.game.bind(py).call_method1("make_action", (buttons.bind(py), self.config.frame_skip))?.extract()
        })?)
    }

    /// The game variables right now, one engine call each: for the moments
    /// without a state (an episode just ended) and right after a respawn.
    pub fn vars(&self) -> Result<Vars> {
        let values = segdoom_pyhost::with_python(|py| {
            let g = self.game.bind(py);
            let gv = py.import("vizdoom")?.getattr("GameVariable")?;
            VARIABLES
                .iter()
                .map(|name| g.call_method1("get_game_variable", (gv.getattr(*name)?,))?.extract())
                .collect::<PyResult<Vec<f64>>>()
        })?;
        vars_from(&values)
    }

    /// True while the agent is dead.
    pub fn is_player_dead(&self) -> Result<bool> {
        Ok(segdoom_pyhost::with_python(|py| self.game.bind(py).call_method0("is_player_dead")?.extract())?)
    }

    /// Calls `f` on the current state, reading ViZDoom's numpy buffers in
    /// place (no copy), or returns `None` between episodes.
    pub fn with_state<R>(&self, f: impl FnOnce(State<'_>) -> R) -> Result<Option<R>> {
        let (h, w) = (self.config.height as usize, self.config.width as usize);
        let out = segdoom_pyhost::with_python(|py| {
            let state = self.game.bind(py).call_method0("get_state")?;
            if state.is_none() {
                return Ok(None);
            }
            let screen = state.getattr("screen_buffer")?;
            let labels_buffer = state.getattr("labels_buffer")?;
            let mut labels: Vec<(u8, String)> = Vec::new();
            for l in state.getattr("labels")?.try_iter()? {
                let l = l?;
                labels.push((l.getattr("value")?.extract()?, l.getattr("object_name")?.extract()?));
            }
            let labels: Vec<(u8, &str)> = labels.iter().map(|(v, n)| (*v, n.as_str())).collect();
            let values = pyo3::buffer::PyBuffer::<f64>::get(&state.getattr("game_variables")?)?.to_vec(py)?;
            let Ok(vars) = vars_from(&values) else {
                return Err(pyo3::exceptions::PyValueError::new_err(format!(
                    "the state has {} game variables, segdoom asked for {}",
                    values.len(),
                    VARIABLES.len()
                )));
            };
            let rgb = pyo3::buffer::PyBuffer::<u8>::get(&screen)?;
            let lb = pyo3::buffer::PyBuffer::<u8>::get(&labels_buffer)?;
            let out = with_bytes(&rgb, h * w * 3, |rgb| {
                with_bytes(&lb, h * w, |labels_buffer| f(State { rgb, labels_buffer, labels: &labels, vars }))
            })??;
            Ok(Some(out))
        })?;
        Ok(out)
    }

    /// The current observation, copied out, or `None` between episodes.
    pub fn observe(&self) -> Result<Option<Observation>> {
        self.with_state(|s| Observation {
            rgb: s.rgb.to_vec(),
            labels_buffer: s.labels_buffer.to_vec(),
            labels: s.labels.iter().map(|(v, n)| (*v, n.to_string())).collect(),
        })
    }
}

/// Runs `f` on the bytes of a C-contiguous buffer of `len` bytes, in place.
fn with_bytes<R>(buf: &pyo3::buffer::PyBuffer<u8>, len: usize, f: impl FnOnce(&[u8]) -> R) -> PyResult<R> {
    if !buf.is_c_contiguous() || buf.len_bytes() != len {
        return Err(pyo3::exceptions::PyValueError::new_err(format!(
            "ViZDoom buffer of {} bytes (contiguous: {}), expected {len}: does the resolution match the config?",
            buf.len_bytes(),
            buf.is_c_contiguous()
        )));
    }
    // SAFETY: the buffer is C-contiguous with `len` bytes and stays alive
    // for the call (we hold the PyBuffer). Nothing writes it meanwhile: the
    // state's arrays are fresh copies owned by this GameState, and the only
    // call that renders (`step`, needing `&mut DoomGame`) cannot run while
    // `with_state` borrows the game.
    let bytes = unsafe { std::slice::from_raw_parts(buf.buf_ptr() as *const u8, len) };
    Ok(f(bytes))
}

impl Drop for DoomGame {
    fn drop(&mut self) {
        let _ = segdoom_pyhost::with_python(|py| self.game.bind(py).call_method0("close").map(drop));
    }
}
