//! `segdoom train`: a learner and N actor processes on loopback, the same
//! services and messages a cluster uses, behind one progress bar.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use segdoom_actor::service::ActorConfig;
use segdoom_common::bus::BusArgs;
use segdoom_common::config::{Validate, parse_toml};
use segdoom_common::keys::RunId;
use segdoom_common::shutdown::{Shutdown, trigger_on_signals};
use segdoom_learner::service::LearnerConfig;
use serde::{Deserialize, Serialize};

/// The presets in `configs/`, built in so `--preset` works anywhere.
const PRESETS: [(&str, &str); 6] = [
    ("quick", include_str!("../../configs/quick.toml")),
    ("cartpole", include_str!("../../configs/cartpole.toml")),
    ("thesis-rgb", include_str!("../../configs/thesis-rgb.toml")),
    ("thesis-ss", include_str!("../../configs/thesis-ss.toml")),
    ("thesis-rgb-ss", include_str!("../../configs/thesis-rgb-ss.toml")),
    ("thesis-ss4", include_str!("../../configs/thesis-ss4.toml")),
];

/// The preset `segdoom train` runs without --config or --preset.
pub const DEFAULT_PRESET: &str = "quick";

/// A training run: `segdoom train --config FILE.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// The run id: every key of the run is `segdoom/<run>/...`.
    pub run: String,
    /// Actor processes to start.
    pub actors: u32,
    /// Each actor's settings (`run` and `rollout_steps` are set from here).
    pub actor: ActorConfig,
    /// The learner's settings.
    pub learner: LearnerConfig,
    /// ViZDoom runs: before training, play this many episodes with a random
    /// policy into `baseline-random.csv`, the line `frags.png` compares
    /// training with (0: no baseline).
    pub baseline_episodes: u32,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            run: "train".into(),
            actors: 1,
            actor: ActorConfig::default(),
            learner: LearnerConfig::default(),
            baseline_episodes: 0,
        }
    }
}

impl Validate for TrainConfig {
    fn validate(&self) -> segdoom_common::Result<()> {
        use segdoom_common::Error::ConfigValue;
        RunId::new(self.run.clone())?;
        if !(1..=64).contains(&self.actors) {
            return Err(ConfigValue { field: "actors", message: format!("{}: use 1 to 64", self.actors) });
        }
        self.actor.validate()?;
        let p = &self.learner.ppo;
        for (field, v) in [
            ("learner.ppo.n_steps", p.n_steps),
            ("learner.ppo.batch_size", p.batch_size),
            ("learner.ppo.n_epochs", p.n_epochs),
        ] {
            if v == 0 {
                return Err(ConfigValue { field, message: "must be at least 1".into() });
            }
        }
        if p.batch_size < 2 && !matches!(self.actor.env, segdoom_actor::env::EnvConfig::Gym(_)) {
            return Err(ConfigValue {
                field: "learner.ppo.batch_size",
                message: "1: the image policies' batch norm needs at least 2 samples per minibatch (thesis: 32)".into(),
            });
        }
        let rollout = u64::from(p.n_steps) * u64::from(self.actor.envs) * u64::from(self.actors);
        if u64::from(p.batch_size) > rollout {
            return Err(ConfigValue {
                field: "learner.ppo.batch_size",
                message: format!(
                    "{} is larger than the rollout ({} steps x {} envs x {} actors = {rollout})",
                    p.batch_size, p.n_steps, self.actor.envs, self.actors
                ),
            });
        }
        let rates = [("learner.ppo.learning_rate", p.learning_rate), ("learner.ppo.clip_range", p.clip_range)];
        for (field, v) in rates {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigValue { field, message: format!("{v}: must be positive") });
            }
        }
        if !(0.0..=1.0).contains(&p.gamma) || !(0.0..=1.0).contains(&p.gae_lambda) {
            return Err(ConfigValue {
                field: "learner.ppo.gamma",
                message: "gamma and gae_lambda lie in [0, 1]".into(),
            });
        }
        Ok(())
    }
}

/// `segdoom train` arguments.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// The run's config (TOML; see configs/).
    #[arg(long, value_name = "FILE", conflicts_with = "preset")]
    config: Option<PathBuf>,
    /// A built-in preset instead of --config [default: quick]: quick (Map 1, SS,
    /// 600k steps, ~35-40 min on 2 cores), cartpole, thesis-rgb,
    /// thesis-ss, thesis-rgb-ss, thesis-ss4 (the ViZDoom presets read
    /// ../shared/maps/segdoom relative to the working directory).
    #[arg(long)]
    preset: Option<String>,
    /// The run id [default: the config's].
    #[arg(long)]
    run: Option<String>,
    /// Where checkpoints, metrics and logs go [default: runs/<run>].
    #[arg(long, value_name = "DIR")]
    run_dir: Option<PathBuf>,
    /// Continue from the run directory's checkpoint (same step count).
    #[arg(long)]
    resume: bool,
    /// Actor processes [default: the config's].
    #[arg(long)]
    actors: Option<u32>,
    /// Stop after this many environment steps [default: the config's total_steps].
    #[arg(long)]
    total_steps: Option<u64>,
}

/// Reads a config file or a built-in preset (the default one without either).
pub(crate) fn load_config(config: Option<&Path>, preset: Option<&str>) -> anyhow::Result<(TrainConfig, String)> {
    let (name, text) = match (config, preset) {
        (Some(path), _) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            (path.to_path_buf(), text)
        }
        (None, preset) => {
            let name = preset.unwrap_or(DEFAULT_PRESET);
            let Some((_, text)) = PRESETS.iter().find(|(n, _)| *n == name) else {
                let names: Vec<&str> = PRESETS.iter().map(|(n, _)| *n).collect();
                bail!("no preset {name:?}: the presets are {}", names.join(", "));
            };
            (PathBuf::from(format!("configs/{name}.toml")), (*text).to_string())
        }
    };
    let config: TrainConfig = parse_toml(&name, &text)?;
    Ok((config, text))
}

fn load(args: &TrainArgs) -> anyhow::Result<(TrainConfig, String)> {
    let (mut config, text) = load_config(args.config.as_deref(), args.preset.as_deref())?;
    if let Some(run) = &args.run {
        config.run.clone_from(run);
    }
    if let Some(n) = args.actors {
        config.actors = n;
    }
    if let Some(n) = args.total_steps {
        config.learner.ppo.total_steps = n;
    }
    config.actor.run.clone_from(&config.run);
    // Sync actors wait after each rollout; async ones never do.
    config.actor.rollout_steps = match config.learner.mode {
        segdoom_learner::service::Mode::Sync => Some(config.learner.ppo.n_steps),
        segdoom_learner::service::Mode::Async => None,
    };
    config.validate()?;
    Ok((config, text))
}

/// A free TCP endpoint on loopback for a session of our own to listen on.
pub(crate) fn loopback_endpoint() -> anyhow::Result<String> {
    Ok(format!("tcp/127.0.0.1:{}", std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port()))
}

/// One actor child: its stdin is the stop signal (closing it stops the actor).
struct ActorChild {
    name: String,
    child: Child,
}

fn spawn_actor(
    i: u32,
    config: &TrainConfig,
    run_dir: &Path,
    endpoint: &str,
    bar: &ProgressBar,
) -> anyhow::Result<ActorChild> {
    let name = format!("actor-{i}");
    let mut actor = config.actor.clone();
    actor.id = Some(name.clone());
    actor.seed = config.actor.seed.wrapping_add(u64::from(i) * 1000);
    let path = run_dir.join(format!("{name}.toml"));
    std::fs::write(&path, toml::to_string(&actor).context("actor config")?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    let exe = std::env::current_exe().context("cannot find the segdoom binary")?;
    let mut child = Command::new(exe)
        .arg("actor")
        .arg("--config")
        .arg(&path)
        .args(["--connect", endpoint, "--no-multicast-scouting", "--stop-on-stdin-eof"])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .context("cannot start an actor process")?;
    let stderr = child.stderr.take().context("actor stderr")?;
    let (bar, prefix) = (bar.clone(), name.clone());
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            bar.println(format!("{prefix} | {line}"));
        }
    });
    Ok(ActorChild { name, child })
}

fn stop(actors: Vec<ActorChild>) {
    let mut actors = actors;
    for a in &mut actors {
        // Closing stdin asks the actor to stop: it finishes its step and
        // closes its engines.
        drop(a.child.stdin.take());
    }
    let deadline = Instant::now() + Duration::from_secs(30);
    for mut a in actors {
        loop {
            match a.child.try_wait() {
                Ok(Some(status)) => {
                    if !status.success() {
                        tracing::warn!(actor = a.name, %status, "actor exited with an error");
                    }
                    break;
                }
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
                _ => {
                    tracing::warn!(actor = a.name, "actor did not stop within 30 s: killing it");
                    let _ = a.child.kill();
                    let _ = a.child.wait();
                    break;
                }
            }
        }
    }
}

/// Plays `baseline_episodes` random-policy episodes into
/// `run_dir/baseline-random.csv`, unless an earlier start already did.
fn random_baseline(
    config: &TrainConfig,
    run_dir: &Path,
    session: &zenoh::Session,
    shutdown: &Shutdown,
) -> anyhow::Result<()> {
    let path = run_dir.join("baseline-random.csv");
    let rows = std::fs::read_to_string(&path).map_or(0, |t| t.lines().count().saturating_sub(1));
    if rows >= config.baseline_episodes as usize {
        return Ok(());
    }
    let _ = std::fs::remove_file(&path);
    tracing::info!(episodes = config.baseline_episodes, "playing the random-policy baseline first");
    let mut actor = config.actor.clone();
    actor.policy = segdoom_actor::acting::PolicyKind::Random;
    actor.seed = actor.seed.wrapping_add(1_000_000);
    let job = crate::eval_cmd::EvalJob {
        actor,
        checkpoint: None,
        episodes: u64::from(config.baseline_episodes),
        out: Some(&path),
        progress: true,
        record: None,
    };
    let eps = crate::eval_cmd::evaluate(&job, session, shutdown)?;
    let frags = eps.iter().map(|e| f64::from(e.frags)).sum::<f64>() / eps.len().max(1) as f64;
    tracing::info!(episodes = eps.len(), frags_per_episode = format!("{frags:.2}"), csv = %path.display(), "random policy");
    Ok(())
}

/// Runs training to `total_steps` or Ctrl-C, leaving a checkpoint either way.
pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    let (config, _) = load(&args)?;
    let run = RunId::new(config.run.clone())?;
    let run_dir = args.run_dir.clone().unwrap_or_else(|| segdoom_learner::service::default_run_dir(&run));
    let has_checkpoint = segdoom_learner::checkpoint::dir(&run_dir).join("state.json").is_file();
    match (args.resume, has_checkpoint) {
        (false, true) => bail!(
            "{} already holds a checkpoint: pass --resume to continue it, or choose another --run-dir",
            run_dir.display()
        ),
        (true, false) => bail!("--resume: {} has no checkpoint to continue", run_dir.display()),
        _ => {}
    }
    std::fs::create_dir_all(&run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
    let resolved = toml::to_string(&config).context("resolved config")?;
    std::fs::write(run_dir.join("config.toml"), &resolved).context("cannot write the resolved config")?;
    let spec = config.actor.env.spec().context("the environment")?;
    tracing::info!(run = %run, dir = %run_dir.display(), actors = config.actors, envs = config.actor.envs, "training");

    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let _guard = runtime.enter();
    let endpoint = loopback_endpoint()?;
    let session = runtime.block_on(BusArgs::loopback(vec![endpoint.clone()], vec![]).open())?;
    let (trigger, shutdown) = Shutdown::new();
    runtime.block_on(async { trigger_on_signals(trigger) });

    let total = config.learner.ppo.total_steps;
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps ({per_sec}) {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let doom = matches!(config.actor.env, segdoom_actor::env::EnvConfig::Doom(_));
    if doom && config.baseline_episodes > 0 {
        random_baseline(&config, &run_dir, &session, &shutdown)?;
    }
    let mut actors = Vec::new();
    for i in 0..config.actors {
        actors.push(spawn_actor(i, &config, &run_dir, &endpoint, &bar)?);
    }
    let learner_shutdown = shutdown.clone();
    let result = std::thread::scope(|s| {
        s.spawn(|| {
            let job = segdoom_learner::service::Job {
                config: &config.learner,
                config_toml: &resolved,
                spec: &spec,
                run: &run,
                run_dir: &run_dir,
                resume: args.resume,
            };
            let mut plotting: Option<Child> = None;
            let every = u64::from(config.learner.checkpoint_every.max(1));
            segdoom_learner::service::run(job, &session, &learner_shutdown, &mut |p| {
                bar.set_position(p.steps);
                let reward = p.ep_rew_mean.map_or("-".into(), |r| format!("{r:.2}"));
                bar.set_message(format!("v{} ep_rew_mean {reward}", p.version));
                // Redraw frags.png now and then, never two at once.
                let idle = plotting.as_mut().is_none_or(|c| !matches!(c.try_wait(), Ok(None)));
                if doom && idle && p.updates.is_multiple_of(every) {
                    plotting = crate::plot::spawn_frags(&run_dir)
                        .inspect_err(|e| tracing::warn!(error = %e, "cannot draw frags.png"))
                        .ok();
                }
            })
        })
        .join()
    });
    bar.finish_and_clear();
    stop(actors);
    let progress = result.map_err(|_| anyhow::anyhow!("the learner thread panicked"))??;
    let _ = runtime.block_on(async { session.close().await });
    if doom {
        match crate::plot::frags(&run_dir) {
            Ok(path) => tracing::info!(plot = %path.display(), "frags per episode against the random policy"),
            Err(e) => tracing::warn!(error = %e, "cannot draw frags.png"),
        }
    }
    tracing::info!(
        steps = progress.steps,
        updates = progress.updates,
        ep_rew_mean = progress.ep_rew_mean.map_or("-".into(), |r| format!("{r:.2}")),
        metrics = %run_dir.join("metrics.csv").display(),
        checkpoint = %segdoom_learner::checkpoint::dir(&run_dir).display(),
        "training stopped"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every preset parses and validates (from the repository root, where
    /// the thesis presets' map paths resolve), with the thesis values.
    #[test]
    fn presets_are_valid() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        std::env::set_current_dir(&root).unwrap();
        for (name, text) in PRESETS {
            let c: TrainConfig = parse_toml(Path::new(name), text).unwrap_or_else(|e| panic!("{name}: {e}"));
            if let Some(repr) = name.strip_prefix("thesis-") {
                let p = &c.learner.ppo;
                assert_eq!((p.n_steps, c.actor.envs, p.n_epochs, p.total_steps), (4096, 4, 3, 4_000_000), "{name}");
                assert_eq!(p.batch_size, if repr == "ss4" { 64 } else { 32 }, "{name}");
                assert_eq!(p.learning_rate, if repr == "rgb" { 9e-4 } else { 1e-3 }, "{name}");
                let segdoom_actor::env::EnvConfig::Doom(d) = &c.actor.env else { panic!("{name}: doom") };
                assert!(d.reward.thesis_compat && d.game.bots == 8 && d.game.episode_timeout == 5250);
            }
        }
    }
}
