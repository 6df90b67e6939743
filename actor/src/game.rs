//! One ViZDoom deathmatch, configured exactly as the thesis (DESIGN.md
//! section 5, "Game"), through the embedded `vizdoom` package.

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::PyList;
use serde::Deserialize;

use crate::{Error, Result, actions};

/// The thesis game arguments.
pub const THESIS_GAME_ARGS: &str = "-host 1 -deathmatch +viz_nocheat 0 +cl_run 1 +name AGENT +colorset 0 \
     +sv_forcerespawn 1 +sv_respawnprotect 1 +sv_nocrouch 1 +sv_noexit 1";

/// How to run the game. Defaults are the thesis values.
#[derive(Debug, Clone, PartialEq, Deserialize)]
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

    /// The game variables the reward reads, right now.
    pub fn vars(&self) -> Result<crate::reward::Vars> {
        Ok(segdoom_pyhost::with_python(|py| {
            let g = self.game.bind(py);
            let gv = py.import("vizdoom")?.getattr("GameVariable")?;
            let get =
                |name: &str| -> PyResult<f64> { g.call_method1("get_game_variable", (gv.getattr(name)?,))?.extract() };
            let mut v = crate::reward::Vars {
                frags: get("FRAGCOUNT")?,
                deaths: get("DEATHCOUNT")?,
                health: get("HEALTH")?,
                damage_count: get("DAMAGECOUNT")?,
                x: get("POSITION_X")?,
                y: get("POSITION_Y")?,
                ..Default::default()
            };
            for i in 0..crate::reward::AMMO_TYPES {
                v.ammo[i] = get(&format!("AMMO{i}"))?;
                v.weapons[i] = get(&format!("WEAPON{i}"))?;
            }
            Ok(v)
        })?)
    }

    /// Calls `f(rgb, labels_buffer, labels)` on the current state, reading
    /// ViZDoom's numpy buffers in place (no copy), or returns `None` between
    /// episodes. `labels` are `(value, object_name)` in ViZDoom's order.
    pub fn with_state<R>(&self, f: impl FnOnce(&[u8], &[u8], &[(u8, &str)]) -> R) -> Result<Option<R>> {
        let (h, w) = (self.config.height as usize, self.config.width as usize);
        Ok(segdoom_pyhost::with_python(|py| {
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
            let rgb = pyo3::buffer::PyBuffer::<u8>::get(&screen)?;
            let lb = pyo3::buffer::PyBuffer::<u8>::get(&labels_buffer)?;
            let out = with_bytes(&rgb, h * w * 3, |rgb| with_bytes(&lb, h * w, |lb| f(rgb, lb, &labels)))??;
            Ok(Some(out))
        })?)
    }

    /// The current observation, copied out, or `None` between episodes.
    pub fn observe(&self) -> Result<Option<Observation>> {
        self.with_state(|rgb, lb, labels| Observation {
            rgb: rgb.to_vec(),
            labels_buffer: lb.to_vec(),
            labels: labels.iter().map(|(v, n)| (*v, n.to_string())).collect(),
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
