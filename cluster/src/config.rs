//! The run config: the one schema every role of a run reads (`[actor]`,
//! `[learner]`, `[segmenter]`, `[recorder]`, `[bus]`, and `[train]` for what
//! only the local launcher uses), strict and validated once at load.
//!
//! Paths in it follow [`segdoom_common::maps`]: `maps:NAME` in the maps
//! directory, relative paths against the file's own directory. What
//! `segdoom train` writes into a run directory keeps `maps:` names and makes
//! every other path absolute, so a run resumes on another machine or in a
//! container that has the maps.

use std::path::{Path, PathBuf};

use segdoom_actor::config::ActorConfig;
use segdoom_actor::env::EnvConfig;
use segdoom_common::Error::ConfigValue;
use segdoom_common::bus::BusConfig;
use segdoom_common::config::Validate;
use segdoom_common::keys::RunId;
use segdoom_common::maps;
use segdoom_learner::service::LearnerConfig;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The presets in `configs/`, built in so `--preset` works anywhere. The
/// thesis runs on the other maps, `thesis-REPR-MAP`, are made from these
/// (see [`preset_names`]).
pub const PRESETS: [(&str, &str); 9] = [
    ("quick", include_str!("../../configs/quick.toml")),
    ("cartpole", include_str!("../../configs/cartpole.toml")),
    ("cartpole-novel", include_str!("../../configs/cartpole-novel.toml")),
    ("thesis-rgb", include_str!("../../configs/thesis-rgb.toml")),
    ("thesis-ss", include_str!("../../configs/thesis-ss.toml")),
    ("thesis-rgb-ss", include_str!("../../configs/thesis-rgb-ss.toml")),
    ("thesis-ss4", include_str!("../../configs/thesis-ss4.toml")),
    ("rppo-ss", include_str!("../../configs/rppo-ss.toml")),
    ("rppo-ss-2xdr", include_str!("../../configs/rppo-ss-2xdr.toml")),
];

/// The preset used without `--config` or `--preset`.
pub const DEFAULT_PRESET: &str = "quick";

/// The thesis representations as the thesis presets spell them
/// (`thesis-REPR`, each a Map 1 run).
pub const THESIS_REPRESENTATIONS: [&str; 4] = ["rgb", "ss", "rgb-ss", "ss4"];

/// `thesis-REPR-MAP`: the Map 1 preset `thesis-REPR` on thesis map `MAP`
/// (`segdoom_common::maps::THESIS_MAPS`), run id `thesis-REPR-MAP`. Made
/// from the Map 1 file rather than kept as 20 copies, because the maps
/// differ only in their WAD: the thesis used one ViZDoom config on every map
/// (see `THESIS_MAPS`), and trained and evaluated with the same settings.
fn thesis_map_preset(name: &str) -> Result<Option<String>> {
    let Some(rest) = name.strip_prefix("thesis-") else { return Ok(None) };
    let Some((repr, map)) = maps::THESIS_MAPS.iter().find_map(|m| {
        let repr = rest.strip_suffix(m.name)?.strip_suffix('-')?;
        THESIS_REPRESENTATIONS.contains(&repr).then_some((repr, m))
    }) else {
        return Ok(None);
    };
    let base = format!("thesis-{repr}");
    let Some((_, text)) = PRESETS.iter().find(|(n, _)| *n == base) else { return Ok(None) };
    let broken = |what: &str| Error::Run(format!("preset {base} has no {what}, which {name} is made from"));
    let mut table: toml::Table = toml::from_str(text).map_err(|e| Error::Run(format!("preset {base}: {e}")))?;
    table.insert("run".into(), toml::Value::String(name.into()));
    let game = ["actor", "env", "game"]
        .iter()
        .try_fold(&mut table, |t, key| t.get_mut(*key).and_then(toml::Value::as_table_mut))
        .ok_or_else(|| broken("[actor.env.game]"))?;
    if !game.contains_key("wad") {
        return Err(broken("actor.env.game.wad"));
    }
    game.insert("wad".into(), toml::Value::String(map.wad().display().to_string()));
    let body = toml::to_string(&table).map_err(|e| Error::Run(format!("preset {name}: {e}")))?;
    Ok(Some(format!("# {base} (see configs/{base}.toml) on {}.\n\n{body}", map.about)))
}

/// Every preset name: the files in `configs/`, then `thesis-REPR-MAP`.
pub fn preset_names() -> Vec<String> {
    let mut names: Vec<String> = PRESETS.iter().map(|(n, _)| (*n).to_string()).collect();
    for repr in THESIS_REPRESENTATIONS {
        names.extend(maps::THESIS_MAPS.iter().map(|m| format!("thesis-{repr}-{}", m.name)));
    }
    names
}

/// What only `segdoom train`, the single-machine launcher, reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSection {
    /// Actor processes to start (`actor-0` ... `actor-N-1`).
    pub actors: u32,
    /// ViZDoom runs: before training, play this many episodes with a random
    /// policy into `baseline-random.csv`, the line `frags.png` compares
    /// training with (0: no baseline).
    pub baseline_episodes: u32,
}

impl Default for TrainSection {
    fn default() -> Self {
        Self { actors: 1, baseline_episodes: 0 }
    }
}

/// `segdoom segmenter serve` settings; its flags override them.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SegmenterSection {
    /// The model to serve (a training run's directory or a `.safetensors`).
    pub model: Option<PathBuf>,
    /// Frames per forward pass at most [default: 32].
    pub max_batch: Option<usize>,
    /// Milliseconds a batch waits for more requests after its first [default: 5].
    pub max_wait_ms: Option<f64>,
    /// Compute in bfloat16.
    pub bf16: bool,
    /// MiB of requests queued at most; what does not fit is answered with
    /// an error at once [default: 256].
    pub queue_mib: Option<u32>,
    /// Milliseconds a request may wait before it is answered with an error
    /// instead [default: 4000, below the actors' 5 s `segment_timeout_s`].
    pub request_timeout_ms: Option<u64>,
}

/// `segdoom recorder` settings; its flags override them.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecorderSection {
    /// Directory the MCAP files go to.
    pub out: Option<PathBuf>,
    /// Viewer images for every n-th step only [default: 1].
    pub image_every: Option<u32>,
    /// Record rollout chunks too (the bulk of a run's traffic; off by default).
    pub rollouts: bool,
    /// MiB of messages queued for the writer at most; what does not fit is
    /// dropped and counted, never waited for [default: 256].
    pub queue_mib: Option<u32>,
}

/// A run: every role's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// The run id: every key of the run is `segdoom/<run>/...`.
    pub run: String,
    /// The local launcher's settings.
    pub train: TrainSection,
    /// Every actor's settings (`run`, `id`, `seed` and `rollout_steps` are
    /// resolved per actor, see [`crate::role`]).
    pub actor: ActorConfig,
    /// The learner's settings.
    pub learner: LearnerConfig,
    /// The segmentation service's settings.
    pub segmenter: SegmenterSection,
    /// The recorder's settings.
    pub recorder: RecorderSection,
    /// How every role reaches the bus (flags override).
    pub bus: BusConfig,
    /// Whether the file has a `[learner]` section: an actor-only file (no
    /// learner in it) acts freely, never waiting for a learner's rollouts.
    #[serde(skip)]
    pub has_learner: bool,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            run: "default".into(),
            train: TrainSection::default(),
            actor: ActorConfig::default(),
            learner: LearnerConfig::default(),
            segmenter: SegmenterSection::default(),
            recorder: RecorderSection::default(),
            bus: BusConfig::default(),
            has_learner: false,
        }
    }
}

impl Validate for RunConfig {
    fn validate(&self) -> segdoom_common::Result<()> {
        RunId::new(self.run.clone())?;
        if !(1..=64).contains(&self.train.actors) {
            return Err(ConfigValue { field: "train.actors", message: format!("{}: use 1 to 64", self.train.actors) });
        }
        self.actor.validate()?;
        self.learner.validate()?;
        let p = &self.learner.ppo;
        if p.batch_size < 2 && !matches!(self.actor.env, EnvConfig::Gym(_)) {
            return Err(ConfigValue {
                field: "learner.ppo.batch_size",
                message: "1: the image policies' batch norm needs at least 2 samples per minibatch (thesis: 32)".into(),
            });
        }
        Ok(())
    }
}

impl RunConfig {
    /// What only the launcher can check, knowing how many actors it starts:
    /// a minibatch no larger than the rollout.
    pub fn check_rollout(&self) -> segdoom_common::Result<()> {
        let p = &self.learner.ppo;
        let rollout = u64::from(p.n_steps) * u64::from(self.actor.envs) * u64::from(self.train.actors);
        if u64::from(p.batch_size) > rollout {
            return Err(ConfigValue {
                field: "learner.ppo.batch_size",
                message: format!(
                    "{} is larger than the rollout ({} steps x {} envs x {} actors = {rollout})",
                    p.batch_size, p.n_steps, self.actor.envs, self.train.actors
                ),
            });
        }
        Ok(())
    }
}

/// Where a run config comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// A TOML file.
    File(PathBuf),
    /// A built-in preset by name.
    Preset(String),
    /// Every default (an actor on vizdoom's bundled map).
    Defaults,
}

impl Source {
    /// `--config` if given, else `--preset`, else the default preset.
    pub fn of(config: Option<&Path>, preset: Option<&str>) -> Self {
        match config {
            Some(p) => Self::File(p.to_path_buf()),
            None => Self::Preset(preset.unwrap_or(DEFAULT_PRESET).to_string()),
        }
    }

    /// The text and the directory its relative paths are relative to.
    fn read(&self) -> Result<(String, PathBuf, Option<PathBuf>)> {
        match self {
            Self::File(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|source| Error::Io { what: format!("cannot read {}", path.display()), source })?;
                let base = path.parent().map(|p| if p.as_os_str().is_empty() { Path::new(".") } else { p });
                Ok((text, path.clone(), base.map(|b| std::path::absolute(b).unwrap_or_else(|_| b.to_path_buf()))))
            }
            Self::Defaults => Ok((String::new(), PathBuf::from("defaults"), None)),
            Self::Preset(name) => {
                let text = match PRESETS.iter().find(|(n, _)| n == name) {
                    Some((_, text)) => (*text).to_string(),
                    None => thesis_map_preset(name)?.ok_or_else(|| {
                        let files: Vec<&str> = PRESETS.iter().map(|(n, _)| *n).collect();
                        Error::Run(format!(
                            "no preset {name:?}: the presets are {}, and thesis-REPR-MAP with REPR one of {} and \
                             MAP one of {} (e.g. thesis-ss-map2)",
                            files.join(", "),
                            THESIS_REPRESENTATIONS.join(", "),
                            maps::thesis_map_names()
                        ))
                    })?,
                };
                Ok((text, PathBuf::from(format!("preset {name}")), None))
            }
        }
    }
}

/// A loaded run config.
#[derive(Debug, Clone)]
pub struct Loaded {
    /// Paths resolved to files on this machine, validated.
    pub config: RunConfig,
    /// The same config with `maps:` names kept and other paths absolute:
    /// what goes into a run directory.
    pub portable: RunConfig,
    /// The maps directory used.
    pub maps_dir: Option<PathBuf>,
}

impl Loaded {
    /// The portable config as TOML (a run directory's `config.toml`).
    pub fn portable_toml(&self) -> Result<String> {
        toml::to_string(&self.portable).map_err(|e| Error::Run(format!("cannot write the run config: {e}")))
    }
}

/// Every path a run config holds.
fn paths_mut(c: &mut RunConfig) -> Vec<&mut PathBuf> {
    let mut out: Vec<&mut PathBuf> = Vec::new();
    if let EnvConfig::Doom(d) = &mut c.actor.env {
        out.extend([&mut d.game.wad, &mut d.game.bots_cfg].into_iter().flatten());
    }
    out.extend(
        [&mut c.segmenter.model, &mut c.recorder.out, &mut c.bus.zenoh_config, &mut c.bus.tls].into_iter().flatten(),
    );
    out
}

/// Whether the role loading a config plays the game (actors, evaluation,
/// the launcher) and so needs its map files, or only reads the run (the
/// learner, the recorder, the segmentation service: a GPU host without maps).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Maps {
    /// The WAD and bots file must exist here.
    Needed,
    /// Map paths are resolved where they can be, never required.
    NotNeeded,
}

/// Reads, resolves and validates a run config for a role that plays.
/// `edit` changes the parsed config (command-line overrides) before anything
/// is checked; `maps_flag` is `--maps-dir`.
pub fn load(source: &Source, maps_flag: Option<&Path>, edit: impl FnOnce(&mut RunConfig)) -> Result<Loaded> {
    load_for(source, maps_flag, Maps::Needed, edit)
}

/// [`load`] for a role that may or may not need the map files.
pub fn load_for(
    source: &Source,
    maps_flag: Option<&Path>,
    maps: Maps,
    edit: impl FnOnce(&mut RunConfig),
) -> Result<Loaded> {
    let (text, name, base) = source.read()?;
    if matches!(source, Source::File(_)) && text.trim().is_empty() {
        // Every field has a default, so an empty file would silently be
        // "an actor on vizdoom's bundled map": say so instead.
        return Err(Error::Run(format!("{} is empty: a run config names at least its run", name.display())));
    }
    let mut parsed: RunConfig = toml::from_str(&text).map_err(|e| {
        let mut message = e.to_string();
        if ["`actors`", "`baseline_episodes`"].iter().any(|f| message.contains(&format!("unknown field {f}"))) {
            message.push_str("\n(actors and baseline_episodes moved into a [train] section)");
        }
        segdoom_common::Error::ConfigParse { path: name.clone(), message }
    })?;
    parsed.has_learner = toml::from_str::<toml::Table>(&text).is_ok_and(|t| t.contains_key("learner"));
    edit(&mut parsed);
    let maps_dir = maps::find(maps_flag);
    let mut portable = parsed.clone();
    for p in paths_mut(&mut portable) {
        *p = maps::portable(p, base.as_deref());
    }
    let mut config = parsed;
    let game_files = |c: &mut RunConfig| {
        if let EnvConfig::Doom(d) = &mut c.actor.env {
            d.game.wad = None;
            d.game.bots_cfg = None;
        }
    };
    if maps == Maps::NotNeeded {
        // Checked without the game's files; resolved where the maps are.
        let mut check = config.clone();
        game_files(&mut check);
        check.validate()?;
        for p in paths_mut(&mut config) {
            if let Ok(r) = maps::resolve(p, base.as_deref(), maps_dir.as_deref()) {
                *p = r;
            }
        }
        config.actor.run.clone_from(&config.run);
        portable.actor.run.clone_from(&portable.run);
        return Ok(Loaded { config, portable, maps_dir });
    }
    for p in paths_mut(&mut config) {
        let named = p.clone();
        *p = maps::resolve(p, base.as_deref(), maps_dir.as_deref())?;
        if maps::map_name(&named).is_some() && !p.exists() {
            return Err(segdoom_common::Error::ConfigValue {
                field: "maps",
                message: format!(
                    "{} is {}, which does not exist: point --maps-dir or {} at the thesis maps \
                     (../shared/maps/segdoom beside a checkout)",
                    named.display(),
                    p.display(),
                    maps::ENV
                ),
            }
            .into());
        }
    }
    config.actor.run.clone_from(&config.run);
    portable.actor.run.clone_from(&portable.run);
    config.validate()?;
    Ok(Loaded { config, portable, maps_dir })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn maps() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/maps/segdoom")
    }

    /// Every preset parses and validates, with the thesis values, from any
    /// working directory: maps come from the maps directory.
    #[test]
    fn presets_are_valid_anywhere() {
        let maps = maps();
        for (name, _) in PRESETS {
            let l = load(&Source::Preset(name.into()), Some(&maps), |_| {}).unwrap_or_else(|e| panic!("{name}: {e}"));
            let c = &l.config;
            if let Some(repr) = name.strip_prefix("thesis-") {
                let p = &c.learner.ppo;
                assert_eq!((p.n_steps, c.actor.envs, p.n_epochs, p.total_steps), (4096, 4, 3, 4_000_000), "{name}");
                assert_eq!(p.batch_size, if repr == "ss4" { 64 } else { 32 }, "{name}");
                assert_eq!(p.learning_rate, if repr == "rgb" { 9e-4 } else { 1e-3 }, "{name}");
                let EnvConfig::Doom(d) = &c.actor.env else { panic!("{name}: doom") };
                assert!(d.reward.thesis_compat && d.game.bots == 8 && d.game.episode_timeout == 5250);
            }
            if let EnvConfig::Doom(d) = &l.portable.actor.env {
                let wad = d.game.wad.as_ref().unwrap();
                assert!(maps::map_name(wad).is_some(), "{name}: the run directory keeps {wad:?} portable");
                let EnvConfig::Doom(r) = &c.actor.env else { unreachable!() };
                assert!(r.game.wad.as_ref().unwrap().is_file(), "{name}");
            }
        }
        let err = load(&Source::Preset("nope".into()), None, |_| {}).unwrap_err().to_string();
        assert!(err.contains("quick") && err.contains("cartpole"), "{err}");
        for typo in ["thesis-ss-map4", "thesis-ss5-map2", "thesis-ss-map2-"] {
            let err = load(&Source::Preset(typo.into()), None, |_| {}).unwrap_err().to_string();
            assert!(err.contains("map1-alt-wall") && err.contains("rgb-ss"), "{typo}: {err}");
        }
    }

    /// The recurrent presets: the thesis' RPPO(1, SS) and RPPO(1, SS, 2xDR),
    /// and rl-zoo's RecurrentPPO CartPoleNoVel-v1 on CartPole's positions.
    #[test]
    fn recurrent_presets_are_the_thesis_rppo_and_rl_zoos_cartpole_novel() {
        let maps = maps();
        let load_preset = |name: &str| load(&Source::Preset(name.into()), Some(&maps), |_| {}).unwrap().config;
        let (ss, dr) = (load_preset("rppo-ss"), load_preset("rppo-ss-2xdr"));
        for c in [&ss, &dr] {
            let p = &c.learner.ppo;
            assert_eq!(c.actor.lstm_hidden, 64);
            assert_eq!((p.n_steps, p.batch_size, p.learning_rate, c.actor.envs), (2048, 64, 5e-4, 4));
            let EnvConfig::Doom(d) = &c.actor.env else { panic!("doom") };
            assert_eq!(d.representation, segdoom_policy::Representation::Ss);
            assert!(d.reward.thesis_compat);
        }
        let (EnvConfig::Doom(a), EnvConfig::Doom(b)) = (&ss.actor.env, &dr.actor.env) else { panic!("doom") };
        assert_eq!((b.reward.frag, b.reward.damage), (2.0 * a.reward.frag, 2.0 * a.reward.damage));
        assert_eq!(
            segdoom_actor::reward::RewardConfig { frag: a.reward.frag, damage: a.reward.damage, ..b.reward.clone() },
            a.reward,
            "only frag and damage doubled"
        );
        let novel = load_preset("cartpole-novel");
        assert_eq!(novel.actor.lstm_hidden, 64);
        let EnvConfig::Gym(g) = &novel.actor.env else { panic!("gym") };
        assert_eq!((g.id.as_str(), g.obs_indices.as_deref()), ("CartPole-v1", Some(&[0, 2][..])));
        let p = &novel.learner.ppo;
        assert_eq!((novel.actor.envs, p.n_steps, p.batch_size, p.n_epochs), (8, 32, 256, 20));
        assert!(p.total_steps <= 300_000);
        assert!(preset_names().iter().any(|n| n == "cartpole-novel"));
    }

    /// `thesis-REPR-MAP` is `thesis-REPR` on that map, under its own run id:
    /// every setting but the run and the WAD equal.
    #[test]
    fn every_thesis_representation_has_a_preset_on_every_map() {
        let maps = maps();
        let names = preset_names();
        assert_eq!(names.len(), PRESETS.len() + 20);
        for repr in THESIS_REPRESENTATIONS {
            let base = load(&Source::Preset(format!("thesis-{repr}")), Some(&maps), |_| {}).unwrap().portable;
            for m in maps::THESIS_MAPS {
                let name = format!("thesis-{repr}-{}", m.name);
                assert!(names.contains(&name), "{name}");
                let l =
                    load(&Source::Preset(name.clone()), Some(&maps), |_| {}).unwrap_or_else(|e| panic!("{name}: {e}"));
                let EnvConfig::Doom(d) = &l.config.actor.env else { panic!("{name}: doom") };
                assert_eq!(d.game.wad.as_deref(), Some(maps.join(m.file).as_path()), "{name}");
                assert!(d.game.wad.as_ref().unwrap().is_file(), "{name}");
                let mut same = l.portable.clone();
                assert_eq!(same.run, name);
                assert!(same.has_learner, "{name}: a training preset");
                same.run.clone_from(&base.run);
                same.actor.run.clone_from(&base.actor.run);
                let EnvConfig::Doom(d) = &mut same.actor.env else { unreachable!() };
                assert_eq!(d.game.wad, Some(m.wad()), "{name}: portable");
                d.game.wad = Some(maps::THESIS_MAPS[0].wad());
                assert_eq!(same, base, "{name}");
            }
        }
    }

    /// Roles that only read the run load it without the maps; the batch
    /// check needs the actor count only the launcher knows.
    #[test]
    fn the_learner_needs_no_maps_and_actors_no_batch_check() {
        let nowhere = Path::new("/nonexistent/maps");
        assert!(load(&Source::Preset("quick".into()), Some(nowhere), |_| {}).is_err());
        let l = load_for(&Source::Preset("quick".into()), Some(nowhere), Maps::NotNeeded, |_| {}).unwrap();
        assert!(l.config.actor.env.spec().is_ok(), "the learner still knows its network");
        let one = load(&Source::Preset("cartpole".into()), None, |c| c.actor.envs = 1).unwrap().config;
        let err = one.check_rollout().unwrap_err().to_string();
        assert!(err.contains("batch_size") && err.contains("1 envs"), "{err}");
    }

    /// deploy/actor-map1.toml is a run config with only `[actor]`, and its
    /// comments say its values are the defaults.
    #[test]
    fn the_example_actor_config_is_valid() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/actor-map1.toml");
        let l = load(&Source::File(file), Some(&maps()), |_| {}).unwrap();
        assert_eq!(l.config.run, "map1");
        let a = &l.config.actor;
        let EnvConfig::Doom(d) = &a.env else { panic!("doom") };
        assert_eq!(
            ActorConfig { run: "default".into(), env: EnvConfig::default(), ..a.clone() },
            ActorConfig::default()
        );
        assert_eq!(
            segdoom_actor::game::GameConfig { wad: None, bots_cfg: None, ..d.game.clone() },
            segdoom_actor::game::GameConfig::default()
        );
    }

    #[test]
    fn paths_are_relative_to_the_file_and_old_layouts_are_explained() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("wads")).unwrap();
        std::fs::copy(maps().join("bots_deathmatch_map1.wad"), dir.path().join("wads/m.wad")).unwrap();
        let file = dir.path().join("run.toml");
        std::fs::write(&file, "run = \"r\"\n[actor.env]\nkind = \"doom\"\n[actor.env.game]\nwad = \"wads/m.wad\"\n")
            .unwrap();
        // Loaded from elsewhere: the path is the file's, not the working directory's.
        let l = load(&Source::File(file.clone()), None, |_| {}).unwrap();
        let EnvConfig::Doom(d) = &l.portable.actor.env else { panic!("doom") };
        assert_eq!(d.game.wad.as_deref(), Some(dir.path().join("wads/m.wad").as_path()));
        assert_eq!(l.config.actor.run, "r", "the actor's run is the run's");
        std::fs::write(&file, "actors = 2\n").unwrap();
        let err = load(&Source::File(file.clone()), None, |_| {}).unwrap_err().to_string();
        assert!(err.contains("[train]"), "{err}");
        std::fs::write(&file, "[actor.env]\nkind = \"doom\"\n[actor.env.game]\nwad = \"maps:x.wad\"\n").unwrap();
        let err = load(&Source::File(file), Some(Path::new("/nonexistent")), |_| {}).unwrap_err().to_string();
        assert!(err.contains("/nonexistent/x.wad") && err.contains("--maps-dir"), "{err}");
    }
}
