//! Roles resolved from the run config: the only place that derives what one
//! role needs from the whole run (an actor's id, seed and `rollout_steps`;
//! the learner's network spec), and one `run` per role, the same function
//! whether the role runs in a container, a terminal, a child process of
//! `segdoom train`, or a test.

use std::path::PathBuf;

use segdoom_actor::central::{InferenceMode, ServeConfig};
use segdoom_actor::service::{ActorConfig, ActorReport};
use segdoom_common::keys::{ComponentId, RunId};
use segdoom_common::shutdown::Shutdown;
use segdoom_learner::service::{Job, LearnerConfig, Mode, Progress};
use segdoom_policy::NetworkSpec;

use crate::Result;
use crate::config::RunConfig;

/// An actor's seed from the run's and its id, so replicas never play the
/// same games and a given id replays its games. `actor-<n>`, the names
/// `segdoom train` gives, keeps the launcher's historic `seed + 1000 n`.
pub fn actor_seed(run_seed: u64, id: &ComponentId) -> u64 {
    if let Some(n) = id.as_str().strip_prefix("actor-").and_then(|n| n.parse::<u32>().ok()) {
        return run_seed.wrapping_add(u64::from(n) * 1000);
    }
    run_seed ^ segdoom_torchkit::fs::fnv1a64(id.as_str().as_bytes())
}

/// What one actor runs: the run's `[actor]` with its identity resolved.
pub fn actor(run: &RunConfig, id: &ComponentId) -> ActorConfig {
    let mut a = run.actor.clone();
    a.run.clone_from(&run.run);
    a.id = Some(id.to_string());
    a.seed = actor_seed(run.actor.seed, id);
    // Sync actors wait after each rollout; async ones never do. An actor-only
    // config (no [learner]) keeps its own setting: no learner to wait for.
    if run.has_learner {
        a.rollout_steps = match run.learner.mode {
            Mode::Sync => Some(run.learner.ppo.n_steps),
            Mode::Async => None,
        };
    }
    a
}

/// What the learner runs.
#[derive(Debug, Clone)]
pub struct LearnerRole {
    /// The learner's settings.
    pub config: LearnerConfig,
    /// The run id.
    pub run: RunId,
    /// The network every actor of the run acts with.
    pub spec: NetworkSpec,
    /// The run config as saved with every checkpoint.
    pub config_toml: String,
    /// Checkpoints and metrics go here.
    pub run_dir: PathBuf,
    /// Continue from `run_dir`'s checkpoint.
    pub resume: bool,
    /// `inference = "central"`: the service the learner's process runs
    /// beside it for every actor's forward passes.
    pub central: Option<segdoom_actor::central::ServeConfig>,
}

/// Resolves the learner: its network comes from the actors' environment.
pub fn learner(run: &RunConfig, config_toml: String, run_dir: PathBuf, resume: bool) -> Result<LearnerRole> {
    let (run_id, spec) = (RunId::new(run.run.clone())?, run.actor.spec()?);
    let central = (run.actor.inference == InferenceMode::Central)
        .then(|| ServeConfig::new(run_id.clone(), spec.clone(), &run.learner.device));
    Ok(LearnerRole { config: run.learner.clone(), run: run_id, spec, config_toml, run_dir, resume, central })
}

/// Runs an actor until `max_steps` per environment or shutdown (blocking).
pub fn run_actor(
    config: &ActorConfig,
    session: &zenoh::Session,
    max_steps: Option<u64>,
    shutdown: &Shutdown,
) -> Result<ActorReport> {
    Ok(segdoom_actor::service::run(config, session, max_steps, shutdown)?)
}

/// Runs the learner until `total_steps` or shutdown (blocking), with the
/// central inference service beside it when the run asks for one;
/// `on_update` sees every update.
pub fn run_learner(
    role: &LearnerRole,
    session: &zenoh::Session,
    shutdown: &Shutdown,
    on_update: &mut dyn FnMut(&Progress),
) -> Result<Progress> {
    let job = Job {
        config: &role.config,
        config_toml: &role.config_toml,
        spec: &role.spec,
        run: &role.run,
        run_dir: &role.run_dir,
        resume: role.resume,
    };
    let Some(central) = &role.central else {
        return Ok(segdoom_learner::service::run(job, session, shutdown, on_update)?);
    };
    // The service stops once the learner has (its actors are done then).
    let (stop, serving) = Shutdown::new();
    std::thread::scope(|s| {
        let service = std::thread::Builder::new()
            .name("central-inference".into())
            .spawn_scoped(s, || segdoom_actor::central::serve(session, central, &serving))
            .map_err(|e| crate::Error::Run(format!("cannot start the central inference thread: {e}")))?;
        let learned = segdoom_learner::service::run(job, session, shutdown, on_update);
        stop.trigger();
        match service.join() {
            Ok(Ok(_)) => {}
            Ok(Err(e)) => tracing::error!(error = %e, "central inference failed"),
            Err(_) => tracing::error!("the central inference thread panicked"),
        }
        Ok(learned?)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identities_resolve_seeds_and_rollouts() {
        let mut run = RunConfig { run: "r".into(), has_learner: true, ..RunConfig::default() };
        run.actor.seed = 7;
        let a0 = actor(&run, &ComponentId::new("actor-0").unwrap());
        let a3 = actor(&run, &ComponentId::new("actor-3").unwrap());
        assert_eq!((a0.seed, a3.seed), (7, 3007), "segdoom train's seeds are kept");
        assert_eq!(a0.rollout_steps, Some(run.learner.ppo.n_steps));
        assert_eq!((a0.run.as_str(), a0.id.as_deref()), ("r", Some("actor-0")));
        let h1 = actor(&run, &ComponentId::new("host1-abc").unwrap()).seed;
        let h2 = actor(&run, &ComponentId::new("host2-abc").unwrap()).seed;
        assert_ne!(h1, h2, "replicas play different games");
        assert_eq!(h1, actor(&run, &ComponentId::new("host1-abc").unwrap()).seed, "an id replays its games");
        run.learner.mode = Mode::Async;
        assert_eq!(actor(&run, &ComponentId::new("actor-0").unwrap()).rollout_steps, None);
        // An actor-only file has no learner to wait for.
        run.learner.mode = Mode::Sync;
        run.has_learner = false;
        assert_eq!(actor(&run, &ComponentId::new("actor-0").unwrap()).rollout_steps, None);
    }
}
