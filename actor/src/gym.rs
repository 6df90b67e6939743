//! Any Gymnasium environment with a discrete action space and a Box
//! observation, through the embedded `gymnasium` package (CartPole-v1 is what
//! the learner validates PPO on).

use pyo3::prelude::*;

use crate::{Error, Result};

/// One step's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct GymStep {
    /// The observation after the step, flattened to f32.
    pub obs: Vec<f32>,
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
    obs_dim: usize,
    num_actions: usize,
}

fn flat_f32(obs: &Bound<'_, PyAny>) -> PyResult<Vec<f32>> {
    let np = obs.py().import("numpy")?;
    np.call_method1("asarray", (obs, np.getattr("float32")?))?.call_method0("ravel")?.call_method0("tolist")?.extract()
}

impl GymEnv {
    /// Makes the environment and checks its spaces.
    pub fn make(id: &str) -> Result<Self> {
        let made = segdoom_pyhost::with_python_serialized(|py| {
            let gym = py.import("gymnasium")?;
            let env = gym.call_method1("make", (id,))?;
            let spaces = gym.getattr("spaces")?;
            let action_space = env.getattr("action_space")?;
            let observation_space = env.getattr("observation_space")?;
            if !action_space.is_instance(&spaces.getattr("Discrete")?)? {
                return Ok(Err(format!("{id}: action space {action_space} is not Discrete")));
            }
            if !observation_space.is_instance(&spaces.getattr("Box")?)? {
                return Ok(Err(format!("{id}: observation space {observation_space} is not a Box")));
            }
            let n: usize = action_space.getattr("n")?.extract()?;
            let start: i64 = action_space.getattr("start")?.extract()?;
            if start != 0 {
                return Ok(Err(format!("{id}: Discrete actions starting at {start} are not supported (only 0..n)")));
            }
            let shape: Vec<usize> = observation_space.getattr("shape")?.extract()?;
            Ok(Ok((env.unbind(), n, shape.iter().product::<usize>())))
        })?;
        let (env, num_actions, obs_dim) = made.map_err(Error::Config)?;
        Ok(Self { env, id: id.to_string(), obs_dim, num_actions })
    }

    /// The environment id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Length of the flattened observation.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Number of discrete actions.
    pub fn num_actions(&self) -> usize {
        self.num_actions
    }

    /// Starts an episode; `seed` makes it reproducible.
    pub fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f32>> {
        Ok(segdoom_pyhost::with_python(|py| {
            let kwargs = pyo3::types::PyDict::new(py);
            if let Some(seed) = seed {
                kwargs.set_item("seed", seed)?;
            }
            let out = self.env.bind(py).call_method("reset", (), Some(&kwargs))?;
            flat_f32(&out.get_item(0)?)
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
                obs: flat_f32(&out.get_item(0)?)?,
                reward: out.get_item(1)?.extract()?,
                terminated: out.get_item(2)?.extract()?,
                truncated: out.get_item(3)?.extract()?,
            })
        })?)
    }
}

impl Drop for GymEnv {
    fn drop(&mut self) {
        let _ = segdoom_pyhost::with_python(|py| self.env.bind(py).call_method0("close").map(drop));
    }
}
