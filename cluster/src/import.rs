//! Bringing in agents trained elsewhere (`segdoom import`).
//!
//! [`sb3`]: a Stable-Baselines3 PPO agent with the thesis network (read by
//! `segdoom_learner::import`) as a segdoom run directory, `checkpoint/` and
//! `config.toml`, which `segdoom eval --checkpoint RUN` plays, so the
//! thesis' published agents are scored next to segdoom's own. The run
//! config is the thesis preset of the agent's representation unless one is
//! given, and its environment must build the imported network.

use std::fmt;
use std::path::PathBuf;

use segdoom_learner::checkpoint;
use segdoom_learner::import::Sb3Agent;
use segdoom_policy::{NetworkSpec, Representation};

use crate::config::{Maps, Source, load_for};

/// Errors of `segdoom import`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The agent could not be read, is not one segdoom can import, or its
    /// checkpoint could not be written.
    #[error(transparent)]
    Agent(#[from] segdoom_learner::import::Error),
    /// The run config, or the run directory already holds a run.
    #[error(transparent)]
    Run(#[from] crate::Error),
    /// A file of the run directory could not be written.
    #[error("{what}")]
    Io {
        /// What was being done.
        what: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
}

/// Result alias for this module.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// What `segdoom import sb3` imports, and where to.
#[derive(Debug, Clone)]
pub struct Sb3Job {
    /// The SB3 model: the `.zip` that `PPO.save()` writes.
    pub model: PathBuf,
    /// The run directory to create: `checkpoint/` and `config.toml`.
    pub out: PathBuf,
    /// The input representation (`None`: inferred from the network, see
    /// `segdoom_learner::import::read`).
    pub representation: Option<Representation>,
    /// The preset written into the run (`None`, without `config`: the
    /// thesis preset of the representation).
    pub preset: Option<String>,
    /// A run config file instead of `preset`.
    pub config: Option<PathBuf>,
    /// The thesis maps, for `maps:NAME` paths.
    pub maps_dir: Option<PathBuf>,
    /// Replace a checkpoint already in `out` and its config.toml.
    pub force: bool,
}

/// What [`sb3`] imported; its `Display` is the summary `segdoom import sb3`
/// prints.
#[derive(Debug)]
pub struct Imported {
    /// The SB3 model read.
    pub model: PathBuf,
    /// The run directory written.
    pub out: PathBuf,
    /// The SB3 version that saved the model, if it says.
    pub version: Option<String>,
    /// The imported network.
    pub spec: NetworkSpec,
    /// The network's tensors, each copied from the model.
    pub tensors: usize,
    /// Tensors of SB3's extra copies of the shared extractor, checked equal.
    pub shared: usize,
    /// Where the run config came from.
    pub source: Source,
    /// Environment steps the agent was trained for.
    pub steps: u64,
}

impl fmt::Display for Imported {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let spec = &self.spec;
        let config = match &self.source {
            Source::File(p) => p.display().to_string(),
            Source::Preset(p) => format!("preset {p}"),
            Source::Defaults => "the defaults".into(),
        };
        writeln!(
            f,
            "imported   {} (SB3 {})",
            self.model.display(),
            self.version.as_deref().unwrap_or("of unknown version")
        )?;
        writeln!(
            f,
            "network    {:?}{} {}x{}, heads {} wide, {} actions ({} tensors{})",
            spec.representation,
            if spec.representation == Representation::SsStack { format!("({})", spec.stack) } else { String::new() },
            spec.width,
            spec.height,
            spec.head_width,
            spec.num_actions,
            self.tensors,
            if self.shared > 0 { ", the shared extractor's copies checked" } else { "" }
        )?;
        writeln!(f, "config     {config}")?;
        writeln!(f, "trained    {} steps", self.steps)?;
        writeln!(f, "run        {}  (play it: segdoom eval --checkpoint {})", self.out.display(), self.out.display())
    }
}

/// The thesis preset that builds `spec`'s environment.
fn thesis_preset(spec: &NetworkSpec) -> Option<&'static str> {
    match (spec.representation, spec.stack) {
        (Representation::Rgb, _) => Some("thesis-rgb"),
        (Representation::Ss, _) => Some("thesis-ss"),
        (Representation::RgbSs, _) => Some("thesis-rgb-ss"),
        (Representation::SsStack, 4) => Some("thesis-ss4"),
        _ => None,
    }
}

/// Runs `segdoom import sb3`: reads the agent, resolves the run config
/// (which must build the agent's network), and writes the run directory.
/// Nothing is written unless the agent and the config are both right.
pub fn sb3(job: &Sb3Job) -> Result<Imported> {
    if !job.force && checkpoint::latest(&job.out).is_ok() {
        return Err(crate::Error::Run(format!(
            "{} already holds a checkpoint: choose another --out, or pass --force to replace it",
            job.out.display()
        ))
        .into());
    }
    let agent: Sb3Agent = segdoom_learner::import::read(&job.model, job.representation)?;
    let spec = agent.policy.spec().clone();

    let source = match (&job.config, &job.preset) {
        (Some(p), _) => Source::File(p.clone()),
        (None, Some(p)) => Source::Preset(p.clone()),
        (None, None) => match thesis_preset(&spec) {
            Some(p) => Source::Preset(p.into()),
            None => {
                return Err(crate::Error::Run(format!(
                    "no thesis preset plays {:?} with {} channels: give a run config with --config",
                    spec.representation,
                    spec.channels()
                ))
                .into());
            }
        },
    };
    let loaded = load_for(&source, job.maps_dir.as_deref(), Maps::NotNeeded, |_| {})?;
    let wants = loaded.config.actor.env.spec().map_err(crate::Error::from)?;
    if wants != spec {
        return Err(crate::Error::Run(format!(
            "the imported network is {spec:?}, but the run config's environment builds {wants:?}: give a run \
             config (--config or --preset) whose [actor.env] matches"
        ))
        .into());
    }
    let toml = loaded.portable_toml()?;
    std::fs::create_dir_all(&job.out)
        .map_err(|source| Error::Io { what: format!("cannot create {}", job.out.display()), source })?;
    let config_path = job.out.join("config.toml");
    segdoom_policy::weights::write_atomic(&config_path, toml.as_bytes())
        .map_err(|source| Error::Io { what: format!("cannot write {}", config_path.display()), source })?;
    agent.save(&job.out, toml, loaded.config.learner.ppo.learning_rate, job.force)?;
    Ok(Imported {
        model: job.model.clone(),
        out: job.out.clone(),
        version: agent.version,
        tensors: agent.policy.var_store().variables().len(),
        spec,
        shared: agent.shared,
        source,
        steps: agent.steps,
    })
}
