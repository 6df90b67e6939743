//! The local launcher behind `segdoom train`: the same roles a cluster
//! runs, as child processes `segdoom learner|actor --config run.toml ...` of
//! this one, on loopback, behind one progress bar.
//!
//! The launcher's own session is the router of the run (every child is a
//! zenoh client of it, as in a cluster); it plays the random-policy baseline
//! in-process and follows the learner's `ComponentStats` for the bar. Each
//! child stops when its standard input closes (how the launcher stops them,
//! and why they stop if it dies); Ctrl-C reaches every child too, and the
//! learner leaves a checkpoint either way.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use segdoom_actor::env::EnvConfig;
use segdoom_common::bus::{BusArgs, Mode, free_loopback_endpoint};
use segdoom_common::keys::{self, RunId};
use segdoom_common::shutdown::{Shutdown, trigger_on_signals};
use segdoom_learner::service::{LEARNER_ID, default_run_dir};
use segdoom_proto::v1::ComponentStats;
use zenoh::Wait;

use crate::args::{RunArgs, WadArgs};
use crate::config::{Loaded, Maps};
use crate::eval::{EvalJob, evaluate};
use crate::{Error, Result};

/// What `segdoom train` was asked for.
#[derive(Debug, Clone)]
pub struct TrainJob {
    /// The run config (with the command line's overrides).
    pub loaded: Loaded,
    /// Where checkpoints, metrics and logs go [default: `runs/<run>`].
    pub run_dir: Option<PathBuf>,
    /// Continue from the run directory's checkpoint.
    pub resume: bool,
    /// The launcher's own bus flags: where its router listens (default: a
    /// free loopback port) and any router it connects to.
    pub bus: BusArgs,
    /// The segdoom binary the roles run as (`segdoom learner|actor ...`):
    /// the running one for `segdoom train`, the built one in tests.
    pub exe: PathBuf,
}

/// The learner's last stats, as the launcher saw them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrainReport {
    /// Environment steps trained on.
    pub steps: u64,
    /// Updates done.
    pub updates: u64,
    /// The policy version last published.
    pub version: u64,
    /// Mean return of the last 100 episodes.
    pub ep_rew_mean: Option<f64>,
    /// The run directory.
    pub run_dir: PathBuf,
}

/// A child role: its stdin is its stop signal.
struct Role {
    name: String,
    child: Child,
}

impl Role {
    fn spawn(exe: &Path, name: &str, args: &[String], bar: &ProgressBar) -> Result<Self> {
        let format = segdoom_common::telemetry::format();
        let mut child = Command::new(exe)
            .args(args)
            .arg("--stop-on-stdin-eof")
            // The children log as the launcher does (their stderr is a pipe,
            // so text comes without colour codes).
            .env("SEGDOOM_LOG_FORMAT", format.as_str())
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|source| Error::Io { what: format!("cannot start the {name} process"), source })?;
        if let Some(stderr) = child.stderr.take() {
            let (bar, prefix) = (bar.clone(), name.to_string());
            std::thread::spawn(move || {
                for line in std::io::BufReader::new(stderr).lines().map_while(std::result::Result::ok) {
                    // A hidden bar (stderr is no terminal) prints nothing:
                    // the roles' lines must still reach the log.
                    if bar.is_hidden() {
                        // A JSON line stays one JSON object for collectors.
                        #[allow(clippy::print_stderr)]
                        if format == segdoom_common::telemetry::LogFormat::Json {
                            eprintln!("{line}");
                        } else {
                            eprintln!("{prefix} | {line}");
                        }
                    } else {
                        bar.println(format!("{prefix} | {line}"));
                    }
                }
            });
        }
        Ok(Self { name: name.to_string(), child })
    }

    /// Asks the role to stop: it finishes its step (the learner writes its
    /// checkpoint) and exits.
    fn ask_to_stop(&mut self) {
        drop(self.child.stdin.take());
    }

    /// Waits up to `limit` for the exit, then kills; true on a clean exit.
    fn wait(mut self, limit: Duration) -> bool {
        let deadline = Instant::now() + limit;
        loop {
            match self.child.try_wait() {
                Ok(Some(status)) => {
                    if !status.success() {
                        tracing::warn!(role = self.name, %status, "exited with an error");
                    }
                    return status.success();
                }
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
                _ => {
                    tracing::warn!(role = self.name, seconds = limit.as_secs(), "did not stop in time: killing it");
                    let _ = self.child.kill();
                    let _ = self.child.wait();
                    return false;
                }
            }
        }
    }
}

/// An actor process of the launcher, restarted with backoff when it dies:
/// 1, 2, 4 s after deaths within [`QUICK_DEATH`] of a start, and given up on
/// after [`MAX_QUICK_DEATHS`] of those in a row (an actor that cannot start
/// will not start next time either); one that ran longer is restarted after
/// 1 s, however often.
struct ActorSlot {
    exe: PathBuf,
    name: String,
    args: Vec<String>,
    role: Option<Role>,
    started: Instant,
    /// Deaths in a row soon after starting.
    quick_deaths: u32,
    /// When to start it again.
    restart_at: Option<Instant>,
    given_up: bool,
}

/// A death this soon after a start counts toward giving up.
const QUICK_DEATH: Duration = Duration::from_secs(20);
/// Quick deaths in a row before the launcher gives up on an actor.
const MAX_QUICK_DEATHS: u32 = 3;

impl ActorSlot {
    fn start(exe: &Path, name: String, args: Vec<String>, bar: &ProgressBar) -> Result<Self> {
        let role = Role::spawn(exe, &name, &args, bar)?;
        Ok(Self {
            exe: exe.to_path_buf(),
            name,
            args,
            role: Some(role),
            started: Instant::now(),
            quick_deaths: 0,
            restart_at: None,
            given_up: false,
        })
    }

    /// Notices a death and schedules the restart, or restarts when due.
    fn tend(&mut self, bar: &ProgressBar) {
        if let Some(role) = &mut self.role
            && let Ok(Some(status)) = role.child.try_wait()
        {
            self.role = None;
            self.quick_deaths = if self.started.elapsed() < QUICK_DEATH { self.quick_deaths + 1 } else { 1 };
            if self.quick_deaths > MAX_QUICK_DEATHS {
                tracing::error!(
                    actor = self.name,
                    %status,
                    "died {} times in a row within {} s of starting: not restarting it",
                    self.quick_deaths,
                    QUICK_DEATH.as_secs()
                );
                self.given_up = true;
                return;
            }
            let backoff = Duration::from_secs(1 << (self.quick_deaths - 1).min(5));
            tracing::warn!(actor = self.name, %status, "exited: restarting it in {} s", backoff.as_secs());
            self.restart_at = Some(Instant::now() + backoff);
        }
        if self.restart_at.is_some_and(|t| Instant::now() >= t) {
            self.restart_at = None;
            match Role::spawn(&self.exe, &self.name, &self.args, bar) {
                Ok(role) => {
                    self.role = Some(role);
                    self.started = Instant::now();
                }
                Err(e) => {
                    tracing::error!(actor = self.name, error = %e, "cannot restart it");
                    self.given_up = true;
                }
            }
        }
    }
}

/// The endpoint children connect to: the router's first listener, with an
/// unspecified address (`0.0.0.0`, `[::]`) made loopback.
fn child_endpoint(listen: &str) -> String {
    listen.replacen("/0.0.0.0:", "/127.0.0.1:", 1).replacen("/[::]:", "/[::1]:", 1)
}

/// Plays `baseline_episodes` random-policy episodes into
/// `run_dir/baseline-random.csv`, unless an earlier start already did.
fn random_baseline(job: &Loaded, run_dir: &Path, session: &zenoh::Session, shutdown: &Shutdown) -> Result<()> {
    let config = &job.config;
    let path = run_dir.join("baseline-random.csv");
    let rows = std::fs::read_to_string(&path).map_or(0, |t| t.lines().count().saturating_sub(1));
    if rows >= config.train.baseline_episodes as usize {
        return Ok(());
    }
    let _ = std::fs::remove_file(&path);
    tracing::info!(episodes = config.train.baseline_episodes, "playing the random-policy baseline first");
    let mut actor = config.actor.clone();
    actor.policy = segdoom_inference::PolicyKind::Random;
    actor.seed = actor.seed.wrapping_add(1_000_000);
    let eval = EvalJob {
        actor,
        checkpoint: None,
        episodes: u64::from(config.train.baseline_episodes),
        out: Some(&path),
        progress: true,
        record: None,
    };
    let eps = evaluate(&eval, session, shutdown)?;
    let frags = eps.iter().map(|e| f64::from(e.frags)).sum::<f64>() / eps.len().max(1) as f64;
    tracing::info!(episodes = eps.len(), frags_per_episode = format!("{frags:.2}"), csv = %path.display(), "random policy");
    Ok(())
}

/// `(steps, updates, version)` of the run directory's checkpoint.
fn checkpoint_state(run_dir: &Path) -> Option<(u64, u64, u64)> {
    let text = std::fs::read(segdoom_learner::checkpoint::dir(run_dir).join("state.json")).ok()?;
    let v: serde_json::Value = serde_json::from_slice(&text).ok()?;
    Some((v["steps"].as_u64()?, v["updates"].as_u64()?, v["version"].as_u64()?))
}

fn report_of(stats: &ComponentStats, run_dir: &Path) -> TrainReport {
    let v = |k: &str| stats.values.get(k).copied();
    TrainReport {
        steps: v("steps").unwrap_or(0.0) as u64,
        updates: v("updates").unwrap_or(0.0) as u64,
        version: v("policy_version").unwrap_or(0.0) as u64,
        ep_rew_mean: v("ep_rew_mean"),
        run_dir: run_dir.to_path_buf(),
    }
}

/// Checks `--resume` against what `run_dir` holds, creates it, and writes
/// the portable run config into it as `config.toml`; returns that text.
pub fn prepare_run_dir(loaded: &Loaded, run_dir: &Path, resume: bool) -> Result<String> {
    // Any complete one: a crash between save's two renames leaves none in
    // checkpoint/, but a complete one beside it that load takes.
    let has_checkpoint = segdoom_learner::checkpoint::latest(run_dir).is_ok();
    match (resume, has_checkpoint) {
        (false, true) => {
            return Err(Error::Run(format!(
                "{} already holds a checkpoint: pass --resume to continue it, or choose another --run-dir",
                run_dir.display()
            )));
        }
        (true, false) => {
            return Err(Error::Run(format!("--resume: {} has no checkpoint to continue", run_dir.display())));
        }
        _ => {}
    }
    std::fs::create_dir_all(run_dir)
        .map_err(|source| Error::Io { what: format!("cannot create {}", run_dir.display()), source })?;
    let toml = loaded.portable_toml()?;
    let path = run_dir.join("config.toml");
    // Whole or not at all: the roles `train` starts read this file while the
    // learner writes it again (a truncated file parses as every default).
    segdoom_torchkit::fs::write_atomic(&path, toml.as_bytes())
        .map_err(|source| Error::Io { what: format!("cannot write {}", path.display()), source })?;
    Ok(toml)
}

/// Runs training to `total_steps` or Ctrl-C, leaving a checkpoint either way.
pub fn train(job: TrainJob) -> Result<TrainReport> {
    let config = &job.loaded.config;
    let run = RunId::new(config.run.clone())?;
    let run_dir = job.run_dir.clone().unwrap_or_else(|| default_run_dir(&run));
    // The network must be buildable, and a minibatch fit in the rollout,
    // before anything starts.
    config.actor.spec()?;
    config.check_rollout()?;
    prepare_run_dir(&job.loaded, &run_dir, job.resume)?;
    let run_config = run_dir.join("config.toml");
    tracing::info!(run = %run, dir = %run_dir.display(), actors = config.train.actors, envs = config.actor.envs, "training");

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|source| Error::Io { what: "cannot start the async runtime".into(), source })?;
    let _guard = runtime.enter();
    // The launcher is the run's router: every role connects to it as a
    // client, as roles do to a cluster's router.
    // With --tls it is a TLS router, and the roles show their certificates.
    // Absolute: the roles may not share this working directory.
    let tls = job.bus.tls.as_deref().map(|d| std::path::absolute(d).unwrap_or_else(|_| d.to_path_buf()));
    let loopback = || -> Result<String> {
        let ep = free_loopback_endpoint()?;
        Ok(if tls.is_some() { ep.replacen("tcp/", "tls/", 1) } else { ep })
    };
    let listen = if job.bus.listen.is_empty() { vec![loopback()?] } else { job.bus.listen.clone() };
    let router = BusArgs {
        mode: Some(job.bus.mode.unwrap_or(Mode::Router)),
        listen: listen.clone(),
        no_multicast_scouting: true,
        ..job.bus.clone()
    };
    let session = runtime.block_on(router.open())?;
    let child_bus = BusArgs {
        mode: Some(Mode::Client),
        connect: vec![child_endpoint(&listen[0])],
        no_multicast_scouting: true,
        tls,
        ..BusArgs::default()
    };
    let (trigger, shutdown) = Shutdown::new();
    runtime.block_on(async { trigger_on_signals(trigger) });

    let total = config.learner.ppo.total_steps;
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps ({per_sec}) {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let doom = matches!(config.actor.env, EnvConfig::Doom(_));
    if doom && config.train.baseline_episodes > 0 {
        random_baseline(&job.loaded, &run_dir, &session, &shutdown)?;
        if shutdown.is_triggered() {
            return Ok(TrainReport { run_dir, ..TrainReport::default() });
        }
    }
    // The learner's stats drive the bar.
    let latest: Arc<Mutex<Option<ComponentStats>>> = Arc::default();
    let learner_key = keys::stats(&run, &keys::ComponentId::new(LEARNER_ID)?)?;
    let slot = latest.clone();
    let _stats = session
        .declare_subscriber(learner_key)
        .callback(move |s| {
            if let Ok(st) = segdoom_proto::decode::<ComponentStats>(&s.payload().to_bytes()) {
                *slot.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(st);
            }
        })
        .wait()
        .map_err(|e| Error::Run(format!("cannot follow the learner's stats: {e}")))?;

    let mut common: Vec<String> = vec!["--config".into(), run_config.display().to_string()];
    if let Some(m) = &job.loaded.maps_dir {
        common.extend(["--maps-dir".into(), m.display().to_string()]);
    }
    common.extend(child_bus.to_flags());
    let mut learner_args: Vec<String> = vec!["learner".into()];
    learner_args.extend(common.iter().cloned());
    learner_args.extend(["--run-dir".into(), run_dir.display().to_string()]);
    if job.resume {
        learner_args.push("--resume".into());
    }
    let mut learner = Role::spawn(&job.exe, "learner", &learner_args, &bar)?;
    let mut actors = Vec::new();
    for i in 0..config.train.actors {
        let name = format!("actor-{i}");
        let mut args: Vec<String> = vec!["actor".into()];
        args.extend(common.iter().cloned());
        args.extend(["--id".into(), name.clone()]);
        match ActorSlot::start(&job.exe, name, args, &bar) {
            Ok(a) => actors.push(a),
            Err(e) => {
                learner.ask_to_stop();
                learner.wait(Duration::from_secs(60));
                return Err(e);
            }
        }
    }

    let every = u64::from(config.learner.checkpoint_every.max(1));
    let mut plotting: Option<Child> = None;
    let mut last_updates = 0;
    let mut report = TrainReport { run_dir: run_dir.clone(), ..TrainReport::default() };
    let mut stopping = false;
    let mut actors_died = false;
    // Without a terminal the bar shows nothing: plain lines instead.
    let mut lines = (bar.is_hidden()).then(|| crate::progress::Lines::new(crate::progress::EVERY));
    let learner_ok = loop {
        if let Some(st) = latest.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take() {
            report = report_of(&st, &run_dir);
            if let Some(lines) = &mut lines {
                lines.sample(&crate::progress::Sample {
                    steps: report.steps,
                    total,
                    updates: report.updates,
                    version: report.version,
                    ep_rew_mean: report.ep_rew_mean,
                    frags: st.values.get("ep_frags_mean").copied(),
                });
            }
            bar.set_position(report.steps);
            let reward = report.ep_rew_mean.map_or("-".into(), |r| format!("{r:.2}"));
            bar.set_message(format!("v{} ep_rew_mean {reward}", report.version));
            // Redraw frags.png now and then, never two at once.
            let idle = plotting.as_mut().is_none_or(|c| !matches!(c.try_wait(), Ok(None)));
            if doom && idle && report.updates != last_updates && report.updates.is_multiple_of(every) {
                plotting = crate::plot::spawn_frags(&run_dir)
                    .inspect_err(|e| tracing::warn!(error = %e, "cannot draw frags.png"))
                    .ok();
            }
            last_updates = report.updates;
        }
        if shutdown.is_triggered() && !stopping {
            stopping = true;
            learner.ask_to_stop();
        }
        if !stopping {
            for a in &mut actors {
                a.tend(&bar);
            }
        }
        // With every actor given up on, the learner would wait for rollouts
        // forever: stop with a checkpoint and say so.
        if !stopping && actors.iter().all(|a| a.given_up) {
            tracing::error!("every actor process exited (their messages are above): stopping the learner");
            stopping = true;
            actors_died = true;
            learner.ask_to_stop();
        }
        match learner.child.try_wait() {
            Ok(Some(status)) => break status.success(),
            Ok(None) => std::thread::sleep(Duration::from_millis(100)),
            Err(e) => return Err(Error::Io { what: "the learner process".into(), source: e }),
        }
    };
    bar.finish_and_clear();
    let mut running: Vec<Role> = actors.into_iter().filter_map(|a| a.role).collect();
    for a in &mut running {
        a.ask_to_stop();
    }
    for a in running {
        a.wait(Duration::from_secs(30));
    }
    if let Some(st) = latest.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take() {
        report = report_of(&st, &run_dir);
    }
    // The checkpoint is the learner's last word; its final stats may not
    // have crossed the bus before it closed.
    if let Some(state) = checkpoint_state(&run_dir) {
        (report.steps, report.updates, report.version) = state;
    }
    let _ = runtime.block_on(async { session.close().await });
    if !learner_ok {
        return Err(Error::Run("the learner failed (its messages are above)".into()));
    }
    if actors_died {
        return Err(Error::Run(format!(
            "every actor exited, so training stopped at {} steps (checkpoint written; --resume continues)",
            report.steps
        )));
    }
    if doom {
        match crate::plot::frags(&run_dir) {
            Ok(path) => tracing::info!(plot = %path.display(), "frags per episode against the random policy"),
            Err(e) => tracing::warn!(error = %e, "cannot draw frags.png"),
        }
    }
    Ok(report)
}

/// `segdoom train`'s flags, over the run config.
#[derive(Debug, Clone, Default)]
pub struct TrainFlags {
    /// Where checkpoints, metrics and logs go [default: `runs/<run>`].
    pub run_dir: Option<PathBuf>,
    /// Continue from the run directory's checkpoint.
    pub resume: bool,
    /// Stop after this many environment steps [default: the config's].
    pub total_steps: Option<u64>,
    /// Actor processes [default: the config's `train.actors`].
    pub actors: Option<u32>,
}

/// `segdoom train`: loads the run config (`flags` and `wad` over it; a
/// resumed run's own config by default), trains with `exe` as the roles'
/// binary, and logs where the results are.
pub fn main(run: &RunArgs, flags: &TrainFlags, wad: &WadArgs, exe: PathBuf) -> Result<TrainReport> {
    let mut wad_set = Ok(());
    let loaded = run.load(run.resume_source(flags.run_dir.as_deref(), flags.resume), Maps::Needed, |c| {
        if let Some(n) = flags.actors {
            c.train.actors = n;
        }
        if let Some(n) = flags.total_steps {
            c.learner.ppo.total_steps = n;
        }
        wad_set = wad.apply(c);
    })?;
    wad_set?;
    // The launcher's router takes the command line's bus flags only: the
    // run config's [bus] is how roles reach a cluster's router.
    let job = TrainJob { loaded, run_dir: flags.run_dir.clone(), resume: flags.resume, bus: run.bus.clone(), exe };
    let r = train(job)?;
    tracing::info!(
        steps = r.steps,
        updates = r.updates,
        ep_rew_mean = r.ep_rew_mean.map_or("-".into(), |x| format!("{x:.2}")),
        metrics = %r.run_dir.join("metrics.csv").display(),
        checkpoint = %segdoom_learner::checkpoint::dir(&r.run_dir).display(),
        "training stopped"
    );
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn children_reach_an_unspecified_listener_on_loopback() {
        assert_eq!(child_endpoint("tcp/0.0.0.0:7447"), "tcp/127.0.0.1:7447");
        assert_eq!(child_endpoint("tcp/[::]:7447"), "tcp/[::1]:7447");
        assert_eq!(child_endpoint("tcp/10.1.0.1:7447"), "tcp/10.1.0.1:7447");
    }
}
