//! Any Gymnasium environment with a discrete action space and a Box
//! observation, through the embedded `gymnasium` package (CartPole-v1 is what
//! the learner validates PPO on).
//!
//! A float Box is a vector observation (SB3's `MlpPolicy`); a uint8 Box of
//! shape `(H, W, 3)` is an RGB image (the thesis CNN). A `Dict` observation
//! (ViZDoom's own Gymnasium environments: `screen` and `gamevariables`) is
//! read through one of its keys, `screen` unless configured otherwise.

use pyo3::prelude::*;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Which Gymnasium environment to run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GymConfig {
    /// The id passed to `gymnasium.make` (e.g. `CartPole-v1`, `VizdoomBasic-v1`).
    pub id: String,
    /// For `Dict` observations: the key to observe (default `screen`).
    #[serde(default)]
    pub obs_key: Option<String>,
    /// Modules to import first, so they register their environments. ViZDoom's
    /// (`vizdoom.gymnasium_wrapper`) is imported for ids starting `Vizdoom`.
    #[serde(default)]
    pub imports: Vec<String>,
    /// Cut episodes at this many steps (Gymnasium's `max_episode_steps`;
    /// default: the environment's own limit).
    #[serde(default)]
    pub max_episode_steps: Option<u32>,
    /// Vector observations: keep only these positions of the flattened
    /// observation, in this order (every observation, final ones included;
    /// the network's `obs_dim` follows). CartPole without its velocities:
    /// `[0, 2]` (cart position and pole angle). Default: all.
    #[serde(default)]
    pub obs_indices: Option<Vec<u32>>,
}

impl GymConfig {
    /// A config for `id` with the defaults.
    pub fn new(id: impl Into<String>) -> Self {
        Self { id: id.into(), obs_key: None, imports: Vec::new(), max_episode_steps: None, obs_indices: None }
    }
}

/// The shape of an observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObsKind {
    /// A flat float vector of this length.
    Vector(usize),
    /// An RGB image, `height x width x 3` bytes.
    Image {
        /// Rows.
        height: u32,
        /// Columns.
        width: u32,
    },
}

/// One observation.
#[derive(Debug, Clone, PartialEq)]
pub enum GymObs {
    /// Flattened to f32.
    Vector(Vec<f32>),
    /// HWC bytes.
    Image(Vec<u8>),
}

impl GymObs {
    /// The vector, or an empty slice for images.
    pub fn vector(&self) -> &[f32] {
        match self {
            Self::Vector(v) => v,
            Self::Image(_) => &[],
        }
    }
}

/// One step's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct GymStep {
    /// The observation after the step.
    pub obs: GymObs,
    /// The environment's reward.
    pub reward: f64,
    /// The episode reached a terminal state.
    pub terminated: bool,
    /// The episode was cut short (time limit): bootstrap from the value.
    pub truncated: bool,
}

/// A running `gymnasium.make(id)` environment.
pub struct GymEnv {
    env: Py<PyAny>,
    id: String,
    obs_key: Option<String>,
    kind: ObsKind,
    /// `obs_indices`, checked against the space (vectors only).
    keep: Option<Vec<usize>>,
    num_actions: usize,
}

impl GymEnv {
    /// Makes the environment and checks its spaces.
    pub fn make(id: &str) -> Result<Self> {
        Self::from_config(&GymConfig::new(id))
    }

    /// Makes the environment of `config` and checks its spaces.
    pub fn from_config(config: &GymConfig) -> Result<Self> {
        let id = config.id.as_str();
        let made = segdoom_pyhost::with_python_serialized(|py| {
            for m in &config.imports {
                py.import(m.as_str())?;
            }
            if id.starts_with("Vizdoom") {
                py.import("vizdoom.gymnasium_wrapper")?;
            }
            let gym = py.import("gymnasium")?;
            let kwargs = pyo3::types::PyDict::new(py);
            if let Some(n) = config.max_episode_steps {
                kwargs.set_item("max_episode_steps", n)?;
            }
            let env = gym.call_method("make", (id,), Some(&kwargs))?;
            let spaces = gym.getattr("spaces")?;
            let action_space = env.getattr("action_space")?;
            let mut observation_space = env.getattr("observation_space")?;
            if !action_space.is_instance(&spaces.getattr("Discrete")?)? {
                return Ok(Err(format!("{id}: action space {action_space} is not Discrete")));
            }
            let n: usize = action_space.getattr("n")?.extract()?;
            let start: i64 = action_space.getattr("start")?.extract()?;
            if start != 0 {
                return Ok(Err(format!("{id}: Discrete actions starting at {start} are not supported (only 0..n)")));
            }
            let mut obs_key = None;
            if observation_space.is_instance(&spaces.getattr("Dict")?)? {
                let key = config.obs_key.clone().unwrap_or_else(|| "screen".into());
                let keys: Vec<String> = py
                    .import("builtins")?
                    .getattr("list")?
                    .call1((observation_space.getattr("spaces")?,))?
                    .extract()?;
                if !keys.contains(&key) {
                    return Ok(Err(format!(
                        "{id}: the Dict observation has no key {key:?} (it has {keys:?}): set obs_key"
                    )));
                }
                observation_space = observation_space.get_item(&key)?;
                obs_key = Some(key);
            }
            if !observation_space.is_instance(&spaces.getattr("Box")?)? {
                return Ok(Err(format!("{id}: observation space {observation_space} is not a Box")));
            }
            let shape: Vec<usize> = observation_space.getattr("shape")?.extract()?;
            let dtype: String = observation_space.getattr("dtype")?.str()?.extract()?;
            let kind = match (dtype.as_str(), shape.as_slice()) {
                ("uint8", &[h, w, 3]) => ObsKind::Image { height: h as u32, width: w as u32 },
                ("uint8", _) => {
                    return Ok(Err(format!("{id}: uint8 observations of shape {shape:?}: only (H, W, 3) RGB images")));
                }
                _ => ObsKind::Vector(shape.iter().product::<usize>()),
            };
            Ok(Ok((env.unbind(), n, obs_key, kind)))
        })?;
        let (env, num_actions, obs_key, mut kind) = made.map_err(Error::Config)?;
        let keep = match (&config.obs_indices, kind) {
            (None, _) => None,
            (Some(indices), ObsKind::Vector(n)) => {
                let keep = check_indices(id, indices, n).map_err(Error::Config)?;
                kind = ObsKind::Vector(keep.len());
                Some(keep)
            }
            (Some(_), ObsKind::Image { .. }) => {
                return Err(Error::Config(format!(
                    "{id}: obs_indices selects values of vector observations; this one is an RGB image"
                )));
            }
        };
        Ok(Self { env, id: id.to_string(), obs_key, kind, keep, num_actions })
    }

    /// The environment id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// What observations look like.
    pub fn obs_kind(&self) -> ObsKind {
        self.kind
    }

    /// Length of the flattened observation (vectors; `H * W * 3` for images).
    pub fn obs_dim(&self) -> usize {
        match self.kind {
            ObsKind::Vector(n) => n,
            ObsKind::Image { height, width } => (height * width * 3) as usize,
        }
    }

    /// Number of discrete actions.
    pub fn num_actions(&self) -> usize {
        self.num_actions
    }

    fn read_obs(&self, obs: &Bound<'_, PyAny>) -> PyResult<GymObs> {
        let obs = match &self.obs_key {
            Some(k) => obs.get_item(k)?,
            None => obs.clone(),
        };
        let np = obs.py().import("numpy")?;
        match self.kind {
            ObsKind::Vector(n) => {
                let v: Vec<f32> = np
                    .call_method1("asarray", (obs, np.getattr("float32")?))?
                    .call_method0("ravel")?
                    .call_method0("tolist")?
                    .extract()?;
                let v = match &self.keep {
                    Some(keep) => {
                        keep.iter().map(|&i| v.get(i).copied()).collect::<Option<Vec<f32>>>().unwrap_or_default()
                    }
                    None => v,
                };
                check_len(&self.id, v.len(), n)?;
                Ok(GymObs::Vector(v))
            }
            ObsKind::Image { .. } => {
                let a = np.call_method1("ascontiguousarray", (obs, np.getattr("uint8")?))?;
                let bytes = pyo3::buffer::PyBuffer::<u8>::get(&a)?.to_vec(a.py())?;
                check_len(&self.id, bytes.len(), self.obs_dim())?;
                Ok(GymObs::Image(bytes))
            }
        }
    }

    /// Starts an episode; `seed` makes it reproducible.
    pub fn reset(&mut self, seed: Option<u64>) -> Result<GymObs> {
        Ok(segdoom_pyhost::with_python(|py| {
            let kwargs = pyo3::types::PyDict::new(py);
            if let Some(seed) = seed {
                kwargs.set_item("seed", seed)?;
            }
            let out = self.env.bind(py).call_method("reset", (), Some(&kwargs))?;
            self.read_obs(&out.get_item(0)?)
        })?)
    }

    /// Plays `action`.
    pub fn step(&mut self, action: usize) -> Result<GymStep> {
        if action >= self.num_actions {
            return Err(Error::Config(format!("{}: action {action} out of range (0..{})", self.id, self.num_actions)));
        }
        Ok(segdoom_pyhost::with_python(|py| {
            let out = self.env.bind(py).call_method1("step", (action,))?;
            Ok(GymStep {
                obs: self.read_obs(&out.get_item(0)?)?,
                reward: out.get_item(1)?.extract()?,
                terminated: out.get_item(2)?.extract()?,
                truncated: out.get_item(3)?.extract()?,
            })
        })?)
    }
}

/// `obs_indices` against a vector of `n` values: each in range, none twice.
fn check_indices(id: &str, indices: &[u32], n: usize) -> std::result::Result<Vec<usize>, String> {
    if indices.is_empty() {
        return Err(format!("{id}: obs_indices is empty: list the positions to keep, or leave it out for all {n}"));
    }
    let mut keep: Vec<usize> = Vec::with_capacity(indices.len());
    for &i in indices {
        let i = i as usize;
        if i >= n {
            return Err(format!(
                "{id}: obs_indices has {i}, but observations have {n} values (indices 0 to {})",
                n.saturating_sub(1)
            ));
        }
        if keep.contains(&i) {
            return Err(format!("{id}: obs_indices lists {i} twice"));
        }
        keep.push(i);
    }
    Ok(keep)
}

fn check_len(id: &str, got: usize, want: usize) -> PyResult<()> {
    if got == want {
        Ok(())
    } else {
        Err(pyo3::exceptions::PyValueError::new_err(format!(
            "{id}: an observation of {got} values, its space declares {want}"
        )))
    }
}

impl Drop for GymEnv {
    fn drop(&mut self) {
        let _ = segdoom_pyhost::with_python(|py| self.env.bind(py).call_method0("close").map(drop));
    }
}
