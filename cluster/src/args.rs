//! The arguments every role, `train` and `eval` share: which run config,
//! which run, where the maps are, and the bus.

use std::path::{Path, PathBuf};

use segdoom_common::bus::BusArgs;

use crate::Result;
use crate::config::{self, Loaded, Maps, RunConfig, Source};

/// `--config/--preset/--run/--maps-dir` and the bus flags.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RunArgs {
    /// The run config (TOML: `[actor]`, `[learner]`, `[bus]`, `[train]`...;
    /// see configs/ and deploy/actor-map1.toml).
    #[arg(long, value_name = "FILE", conflicts_with = "preset")]
    pub config: Option<PathBuf>,
    /// A built-in run config instead of --config: quick (Map 1, SS, 600k
    /// steps, ~35-40 min on 2 cores), cartpole, thesis-rgb, thesis-ss,
    /// thesis-rgb-ss, thesis-ss4.
    #[arg(long)]
    pub preset: Option<String>,
    /// The run id: every key is segdoom/<run>/... [default: the config's].
    #[arg(long)]
    pub run: Option<String>,
    /// The thesis maps, for `maps:NAME` paths [default: SEGDOOM_MAPS, else
    /// ../shared/maps/segdoom beside the checkout segdoom was built in].
    #[arg(long, value_name = "DIR")]
    pub maps_dir: Option<PathBuf>,
    /// The bus flags (over the run config's `[bus]`).
    #[command(flatten)]
    pub bus: BusArgs,
}

impl RunArgs {
    /// Where the config comes from; `default` without --config or --preset.
    pub fn source(&self, default: Source) -> Source {
        match (&self.config, &self.preset) {
            (Some(p), _) => Source::File(p.clone()),
            (None, Some(name)) => Source::Preset(name.clone()),
            (None, None) => default,
        }
    }

    /// The config a learner or `train` reads without --config or --preset: a
    /// resumed run's own `config.toml` (so `--resume` continues the run it
    /// names, not the default preset), else the default preset.
    pub fn resume_source(&self, run_dir: Option<&Path>, resume: bool) -> Source {
        let default_dir = || PathBuf::from("runs").join(self.run.as_deref().unwrap_or(config::DEFAULT_PRESET));
        let saved = run_dir.map_or_else(default_dir, Path::to_path_buf).join("config.toml");
        let preset = Source::Preset(config::DEFAULT_PRESET.into());
        if resume && saved.is_file() { self.source(Source::File(saved)) } else { self.source(preset) }
    }

    /// Loads the run config with `--run` and then `edit` applied; `maps`
    /// says whether this role needs the map files.
    pub fn load(&self, default: Source, maps: Maps, edit: impl FnOnce(&mut RunConfig)) -> Result<Loaded> {
        config::load_for(&self.source(default), self.maps_dir.as_deref(), maps, |c| {
            if let Some(run) = &self.run {
                c.run.clone_from(run);
            }
            edit(c);
        })
    }

    /// The bus: these flags over the run config's `[bus]`.
    pub fn bus(&self, config: &RunConfig) -> BusArgs {
        self.bus.over(&config.bus)
    }
}
