//! Roles resolved from the run config: the only place that derives what one
//! role needs from the whole run and its flags (an actor's id, seed and
//! `rollout_steps`; the learner's network spec and run directory; the
//! segmentation service's batching and limits; the recorder's keys, files
//! and metadata), and one [`run`] for every role, the same function whether
//! the role runs in a container, a terminal, a child process of `segdoom
//! train`, or a test ([`crate::process`] runs it as a process of its own).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use segdoom_actor::config::ActorConfig;
use segdoom_actor::service::ActorReport;
use segdoom_common::bus::BusArgs;
use segdoom_common::keys::{self, ComponentId, ComponentKind, RunId};
use segdoom_common::presence::Presence;
use segdoom_common::shutdown::Shutdown;
use segdoom_common::tls;
use segdoom_eplog::recorder::{RecordReport, Recorder};
use segdoom_eplog::write::{Images, LogWriter, WriterOptions};
use segdoom_inference::InferenceMode;
use segdoom_inference::serve::ServeConfig;
use segdoom_learner::service::{Job, LearnerConfig, Mode, Progress};
use segdoom_policy::NetworkSpec;
use segdoom_segmenter::model::{Backbone, Segmenter};
use segdoom_segmenter::serve::{DEFAULT_QUEUE_MIB, DEFAULT_REQUEST_TIMEOUT, Limits, MAX_REQUEST_BYTES, ServeReport};

use crate::args::RunArgs;
use crate::config::{Maps, RunConfig, Source};
use crate::{Error, Result};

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
    pub central: Option<segdoom_inference::serve::ServeConfig>,
}

/// Resolves the learner: its network comes from the actors' environment.
pub fn learner(run: &RunConfig, config_toml: String, run_dir: PathBuf, resume: bool) -> Result<LearnerRole> {
    let (run_id, spec) = (RunId::new(run.run.clone())?, run.actor.spec()?);
    let central = (run.actor.inference == InferenceMode::Central)
        .then(|| ServeConfig::new(run_id.clone(), spec.clone(), &run.learner.device));
    Ok(LearnerRole { config: run.learner.clone(), run: run_id, spec, config_toml, run_dir, resume, central })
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
            .spawn_scoped(s, || segdoom_inference::serve::serve(session, central, &serving))
            .map_err(|e| Error::Run(format!("cannot start the central inference thread: {e}")))?;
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

/// The segmentation service's flags (`segdoom segmenter serve`), each over
/// the run config's `[segmenter]`.
#[derive(Debug, Clone)]
pub struct SegmenterFlags {
    /// The model file or training run directory [default: the config's].
    pub model: Option<PathBuf>,
    /// The backbone of a torchvision export.
    pub backbone: Option<Backbone>,
    /// Where the model computes.
    pub device: tch::Device,
    /// Compute in bfloat16 (or the config's `bf16`).
    pub bf16: bool,
    /// The service's id in stats.
    pub id: String,
    /// Frames per forward pass at most [default: the config's, or 32].
    pub max_batch: Option<usize>,
    /// Milliseconds a batch waits for more requests [default: the config's, or 5].
    pub max_wait_ms: Option<f64>,
    /// MiB of requests waiting at most [default: the config's, or 256].
    pub queue_mib: Option<u32>,
    /// Milliseconds a request may wait [default: the config's, or 4000].
    pub request_timeout_ms: Option<u64>,
    /// Seconds between stats.
    pub stats_interval_s: f64,
    /// Stop after this many requests.
    pub max_requests: Option<u64>,
}

/// What the segmentation service runs: its model, loaded, and its settings.
#[derive(Debug)]
pub struct SegmenterRole {
    /// The model, on its device.
    pub model: Segmenter,
    /// Batching and reporting.
    pub config: segdoom_segmenter::serve::ServeConfig,
    /// Queue and deadline.
    pub limits: Limits,
}

/// Resolves the segmentation service: `flags` over the run's
/// `[segmenter]`, defaults where neither says; loads the model.
pub fn segmenter(run: &RunConfig, flags: &SegmenterFlags) -> Result<SegmenterRole> {
    let section = &run.segmenter;
    let max_wait_ms = flags.max_wait_ms.or(section.max_wait_ms).unwrap_or(5.0);
    if !(0.0..=10_000.0).contains(&max_wait_ms) {
        return Err(Error::Run(format!("--max-wait-ms {max_wait_ms}: use 0 to 10000")));
    }
    let Some(given) = flags.model.as_deref().or(section.model.as_deref()) else {
        return Err(Error::Run(
            "say which model: --model FILE|DIR (or `model` in the run config's [segmenter])".into(),
        ));
    };
    let model = segdoom_segmenter::jobs::load(given, flags.backbone, flags.device, flags.bf16 || section.bf16)?;
    let config = segdoom_segmenter::serve::ServeConfig {
        run: RunId::new(run.run.clone())?,
        id: ComponentId::new(flags.id.clone())?,
        max_batch: flags.max_batch.or(section.max_batch).unwrap_or(32).max(1),
        max_wait: Duration::from_secs_f64(max_wait_ms / 1e3),
        stats_interval_s: flags.stats_interval_s,
        max_requests: flags.max_requests,
    };
    let limits = Limits {
        queue_bytes: (flags.queue_mib.or(section.queue_mib).unwrap_or(DEFAULT_QUEUE_MIB) as usize) << 20,
        request_timeout: flags
            .request_timeout_ms
            .or(section.request_timeout_ms)
            .map_or(DEFAULT_REQUEST_TIMEOUT, Duration::from_millis),
    };
    if limits.request_timeout <= config.max_wait {
        tracing::warn!(
            request_timeout_ms = limits.request_timeout.as_millis() as u64,
            max_wait_ms,
            "requests time out before a batch stops waiting for more: most will be answered \"deadline passed\""
        );
    }
    Ok(SegmenterRole { model, config, limits })
}

/// The recorder's flags (`segdoom recorder`), over the run config's `[recorder]`.
#[derive(Debug, Clone)]
pub struct RecorderFlags {
    /// Directory the MCAP files go to [default: the config's `out`].
    pub out: Option<PathBuf>,
    /// Viewer image channels beside each capture channel.
    pub images: Images,
    /// Viewer images for every n-th step only [default: the config's, or 1].
    pub image_every: Option<u32>,
    /// Start a new file after this many megabytes of messages.
    pub rotate_mb: u64,
    /// Start a new file after this many finished episodes.
    pub rotate_episodes: Option<u64>,
    /// Close and flush the open chunk at least this often (seconds).
    pub flush_s: f64,
    /// Stop after this many messages.
    pub messages: Option<u64>,
    /// This recorder's id (its liveliness and stats, when it records one run).
    pub id: String,
    /// Record the rollout chunks too (or the config's `rollouts`).
    pub rollouts: bool,
    /// MiB of messages waiting for the disk at most [default: the config's, or 256].
    pub queue_mib: Option<u32>,
}

/// What the recorder runs: its first file's writer, ready, and what it
/// subscribes to.
pub struct RecorderRole {
    /// The writer (its directory made, nothing written yet).
    pub writer: LogWriter,
    /// The key expressions recorded.
    pub key_exprs: Vec<String>,
    /// Bytes of messages waiting for the disk at most.
    pub queue_bytes: usize,
    /// How often the open chunk is flushed.
    pub flush: Duration,
    /// Stop after this many messages.
    pub max_messages: Option<u64>,
    /// The run and id it is a role of (its liveliness and stats), when it
    /// records one run.
    pub presence: Option<(RunId, ComponentId)>,
}

impl std::fmt::Debug for RecorderRole {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecorderRole")
            .field("key_exprs", &self.key_exprs)
            .field("queue_bytes", &self.queue_bytes)
            .field("flush", &self.flush)
            .field("max_messages", &self.max_messages)
            .field("presence", &self.presence)
            .finish_non_exhaustive()
    }
}

/// Resolves the recorder of `run` (every run: `every_run`, when no config,
/// preset or run was named): `flags` over the run's `[recorder]`; its
/// files' metadata holds the run, `config_text` (the config file as
/// given) and the map's WAD. Creates the writer.
pub fn recorder(
    run: &RunConfig,
    every_run: bool,
    config_text: Option<String>,
    flags: &RecorderFlags,
) -> Result<RecorderRole> {
    let section = run.recorder.clone();
    let recorded = (!every_run).then(|| run.run.clone());
    let Some(out) = flags.out.clone().or(section.out) else {
        return Err(Error::Run("say where the files go: --out DIR (or `out` in the run config's [recorder])".into()));
    };
    let run_id = recorded.clone().map(RunId::new).transpose()?;
    let key_exprs = segdoom_eplog::recorder::key_exprs(run_id.as_ref(), flags.rollouts || section.rollouts);
    let queue_mib = flags.queue_mib.or(section.queue_mib).unwrap_or(segdoom_eplog::recorder::DEFAULT_QUEUE_MIB);
    let queue_bytes = (queue_mib as usize) << 20;
    let mut metadata = BTreeMap::new();
    metadata.insert("run".into(), recorded.clone().unwrap_or_else(|| "*".into()));
    if let Some(text) = config_text {
        metadata.insert("config".into(), text);
    }
    // The map as a file here (`replay heatmap` reads it), not as the config names it.
    if let segdoom_actor::env::EnvConfig::Doom(d) = &run.actor.env
        && let Some(wad) = &d.game.wad
        && !every_run
        && wad.is_file()
    {
        metadata.insert("map".into(), wad.display().to_string());
    }
    if !(flags.flush_s.is_finite() && flags.flush_s > 0.0) {
        return Err(Error::Run("--flush-s must be a positive number of seconds".into()));
    }
    let options = WriterOptions {
        rotate_bytes: Some(flags.rotate_mb.max(1) << 20),
        rotate_episodes: flags.rotate_episodes,
        images: flags.images,
        image_every: flags.image_every.or(section.image_every).unwrap_or(1),
        metadata,
        ..WriterOptions::default()
    };
    let prefix = recorded.unwrap_or_else(|| "segdoom".into());
    let writer = LogWriter::create(&out, &prefix, options)?;
    // A recorder of one run is one of its roles.
    let presence = match run_id {
        Some(r) => Some((r, ComponentId::new(flags.id.clone())?)),
        None => None,
    };
    Ok(RecorderRole {
        writer,
        key_exprs,
        queue_bytes,
        flush: Duration::from_secs_f64(flags.flush_s),
        max_messages: flags.messages,
        presence,
    })
}

/// Any role but the router (which opens its own session: [`crate::router`]).
#[derive(Debug)]
pub enum Role {
    /// An actor, until `max_steps` per environment or shutdown.
    Actor {
        /// Its settings, resolved ([`actor`]).
        config: Box<ActorConfig>,
        /// Stop after this many steps per environment.
        max_steps: Option<u64>,
    },
    /// The learner.
    Learner(Box<LearnerRole>),
    /// The segmentation service.
    Segmenter(Box<SegmenterRole>),
    /// The recorder.
    Recorder(Box<RecorderRole>),
}

impl Role {
    /// The kind of component it is on the bus.
    pub fn kind(&self) -> ComponentKind {
        match self {
            Self::Actor { .. } => ComponentKind::Actor,
            Self::Learner(_) => ComponentKind::Learner,
            Self::Segmenter(_) => ComponentKind::Segmenter,
            Self::Recorder(_) => ComponentKind::Recorder,
        }
    }
}

/// What a role did, as [`run`] returns it.
#[derive(Debug)]
pub enum Report {
    /// The actor's steps, bytes and restarts.
    Actor(ActorReport),
    /// The learner's last progress.
    Learner(Progress),
    /// The segmentation service's requests, batches and latency.
    Segmenter(ServeReport),
    /// What the recorder wrote and dropped.
    Recorder(RecordReport),
}

/// How often a learner run by [`run`] logs its progress.
const PROGRESS_EVERY: Duration = Duration::from_secs(30);

/// Runs `role` on `session` until it is done or `shutdown` (blocking): the
/// one way every role starts, whoever starts it.
pub fn run(role: Role, session: &zenoh::Session, shutdown: &Shutdown) -> Result<Report> {
    match role {
        Role::Actor { config, max_steps } => {
            Ok(Report::Actor(segdoom_actor::service::run(&config, session, max_steps, shutdown)?))
        }
        Role::Learner(role) => {
            // `docker compose logs -f learner` has no terminal: plain lines
            // with what a bar would show, and samples/s between them.
            let mut lines = crate::progress::Lines::new(PROGRESS_EVERY);
            let total = role.config.ppo.total_steps;
            let p = run_learner(&role, session, shutdown, &mut |p| {
                lines.sample(&crate::progress::Sample {
                    steps: p.steps,
                    total,
                    updates: p.updates,
                    version: p.version,
                    ep_rew_mean: p.ep_rew_mean,
                    frags: None,
                });
            })?;
            Ok(Report::Learner(p))
        }
        Role::Segmenter(role) => Ok(Report::Segmenter(segdoom_segmenter::serve::serve_with(
            session,
            &role.model,
            &role.config,
            &role.limits,
            shutdown,
        )?)),
        Role::Recorder(role) => {
            let RecorderRole { writer, key_exprs, queue_bytes, flush, max_messages, presence } = *role;
            // Its id claimed first, live (with stats) once it is subscribed.
            let claim = match &presence {
                Some((run, id)) => Some(Presence::claim(session, run, ComponentKind::Recorder, id)?),
                None => None,
            };
            let sub = Recorder::subscribe_all(session, &key_exprs, queue_bytes)?;
            let presence = claim.map(segdoom_common::presence::Claim::go_live).transpose()?;
            Ok(Report::Recorder(sub.record(writer, shutdown, flush, max_messages, presence.as_ref())?))
        }
    }
}

/// A role resolved from its command line: what it runs and how it reaches
/// the bus.
#[derive(Debug)]
pub struct Resolved {
    /// The role.
    pub role: Role,
    /// Its bus: the flags over the run config's `[bus]`, as this role.
    pub bus: BusArgs,
}

/// `segdoom actor`'s flags.
#[derive(Debug, Clone, Default)]
pub struct ActorFlags {
    /// The actor's id [default: the config's, else SEGDOOM_ACTOR_ID or the
    /// host name and a short random suffix].
    pub id: Option<String>,
    /// Environments [default: the config's].
    pub envs: Option<u32>,
    /// The run's seed [default: the config's].
    pub seed: Option<u64>,
    /// Stop after this many steps per environment.
    pub steps: Option<u64>,
}

/// Resolves an actor from its command line.
pub fn resolve_actor(args: &RunArgs, flags: &ActorFlags) -> Result<Resolved> {
    // Without a config: every default (4 deathmatches on vizdoom's bundled map).
    let loaded = args.load(Source::Defaults, Maps::Needed, |c| {
        if let Some(n) = flags.envs {
            c.actor.envs = n;
        }
        if let Some(s) = flags.seed {
            c.actor.seed = s;
        }
    })?;
    let id = match flags.id.clone().or_else(|| loaded.config.actor.id.clone()) {
        Some(id) => ComponentId::new(id)?,
        None => keys::default_actor_id()?,
    };
    let config = Box::new(actor(&loaded.config, &id));
    let bus = args.bus(&loaded.config).as_role(tls::Role::Actor);
    Ok(Resolved { role: Role::Actor { config, max_steps: flags.steps }, bus })
}

/// `segdoom learner`'s flags.
#[derive(Debug, Clone, Default)]
pub struct LearnerFlags {
    /// The run directory [default: runs/<run>].
    pub run_dir: Option<PathBuf>,
    /// Continue from the run directory's checkpoint.
    pub resume: bool,
    /// Stop after this many environment steps [default: the config's].
    pub total_steps: Option<u64>,
}

/// Resolves the learner from its command line; checks `--resume` against
/// the run directory and writes the run config into it.
pub fn resolve_learner(args: &RunArgs, flags: &LearnerFlags) -> Result<Resolved> {
    let loaded = args.load(args.resume_source(flags.run_dir.as_deref(), flags.resume), Maps::NotNeeded, |c| {
        if let Some(n) = flags.total_steps {
            c.learner.ppo.total_steps = n;
        }
    })?;
    let run = RunId::new(loaded.config.run.clone())?;
    let run_dir = flags.run_dir.clone().unwrap_or_else(|| segdoom_learner::service::default_run_dir(&run));
    let toml = crate::launch::prepare_run_dir(&loaded, &run_dir, flags.resume)?;
    let role = learner(&loaded.config, toml, run_dir, flags.resume)?;
    let mut bus = args.bus(&loaded.config).as_role(tls::Role::Learner);
    // zenoh drops what is far beyond the learner's limit before it fills
    // memory; up to twice the limit arrives, to be refused and counted.
    bus.max_message_bytes = Some((loaded.config.learner.max_message_mib as usize) << 21);
    Ok(Resolved { role: Role::Learner(Box::new(role)), bus })
}

/// Resolves the segmentation service from its command line (the run
/// config's `run` and `[segmenter]`; without one, every default).
pub fn resolve_segmenter(args: &RunArgs, flags: &SegmenterFlags) -> Result<Resolved> {
    let loaded = args.load(Source::Defaults, Maps::NotNeeded, |_| {})?;
    let role = segmenter(&loaded.config, flags)?;
    let mut bus = args.bus(&loaded.config).as_role(tls::Role::Segmenter);
    // zenoh drops what is larger than any request worth decoding before it
    // fills memory (its default takes up to 1 GiB).
    bus.max_message_bytes = Some(MAX_REQUEST_BYTES);
    Ok(Resolved { role: Role::Segmenter(Box::new(role)), bus })
}

/// Resolves the recorder from its command line: without --run, --config or
/// --preset it records every run.
pub fn resolve_recorder(args: &RunArgs, flags: &RecorderFlags) -> Result<Resolved> {
    let every_run = args.config.is_none() && args.preset.is_none() && args.run.is_none();
    let loaded = args.load(Source::Defaults, Maps::NotNeeded, |_| {})?;
    let config_text = match &args.config {
        Some(path) => Some(
            std::fs::read_to_string(path)
                .map_err(|source| Error::Io { what: format!("cannot read {}", path.display()), source })?,
        ),
        None => None,
    };
    let role = recorder(&loaded.config, every_run, config_text, flags)?;
    let bus = args.bus(&loaded.config).as_role(tls::Role::Recorder);
    Ok(Resolved { role: Role::Recorder(Box::new(role)), bus })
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
