//! The arguments every role, `train` and `eval` share: which run config,
//! which run, where the maps are, and the bus.

use std::path::{Path, PathBuf};

use segdoom_actor::env::EnvConfig;
use segdoom_common::bus::BusArgs;
use segdoom_common::maps;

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
    /// steps, ~35-40 min on 2 cores), cartpole, cartpole-novel (recurrent
    /// PPO on CartPole's positions only), thesis-rgb, thesis-ss,
    /// thesis-rgb-ss, thesis-ss4 (the thesis runs on Map 1), rppo-ss and
    /// rppo-ss-2xdr (the thesis' recurrent PPO agents, Map 1), and
    /// thesis-REPR-MAP for the four thesis-REPR on each thesis map (map1,
    /// map1-alt-wall, map1-alt-all, map2, map3; e.g. thesis-ss-map2).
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

/// `--wad/--map`: which map a ViZDoom run plays, over its config's.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct WadArgs {
    /// The WAD to play, over the config's: a thesis map by name (map1,
    /// map1-alt-wall, map1-alt-all, map2, map3: the maps directory's WADs,
    /// kept as maps:NAME in the run directory) or a path to a WAD file.
    #[arg(long, value_name = "NAME|PATH", value_parser = maps::wad_arg)]
    pub wad: Option<PathBuf>,
    /// The map inside the WAD [default: the config's; MAP01 on every thesis map].
    #[arg(long, value_name = "LUMP")]
    pub map: Option<String>,
}

impl WadArgs {
    /// Sets the config's WAD and map; an error when a flag is given and the
    /// config plays no ViZDoom (cartpole).
    pub fn apply(&self, c: &mut RunConfig) -> Result<()> {
        if self.wad.is_none() && self.map.is_none() {
            return Ok(());
        }
        let EnvConfig::Doom(d) = &mut c.actor.env else {
            return Err(crate::Error::Run(format!(
                "--wad/--map choose a ViZDoom map, and run {:?} plays no ViZDoom: drop them or choose a ViZDoom \
                 preset (quick, thesis-ss, ...)",
                c.run
            )));
        };
        if let Some(w) = &self.wad {
            d.game.wad = Some(w.clone());
        }
        if let Some(m) = &self.map {
            m.clone_into(&mut d.game.map);
        }
        Ok(())
    }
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
