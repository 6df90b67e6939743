//! `k` environments stepping in parallel, one thread each.
//!
//! The actor hands an action to any environment that waits for one and
//! collects outcomes as they come, so no environment waits for the slowest
//! (a lock-step barrier cost 30 % of the steps/s with two deathmatches,
//! measured here: engines' step times vary a lot). ViZDoom releases the GIL
//! inside `make_action` and runs its engine in its own process, so the
//! engines of one actor work at the same time.
//!
//! An environment whose step fails (an engine that died, a Gymnasium error)
//! is started again in its thread; the actor hears [`Outcome::Restarted`]
//! with the new episode's first observation and drops the broken episode.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;

use segdoom_policy::NetworkSpec;

use crate::env::{Env, EnvConfig, EnvObs, EnvStep};
use crate::{Error, Result};

enum Command {
    Step(usize),
}

/// What one environment did with its action.
#[derive(Debug)]
pub enum Outcome {
    /// The step happened.
    Stepped(Box<EnvStep>),
    /// The step failed and the environment was restarted; the episode it was
    /// in is lost. `obs` starts the new one.
    Restarted {
        /// Why the old one failed.
        error: String,
        /// The new episode's first observation.
        obs: EnvObs,
    },
}

enum Reply {
    Started(Result<(NetworkSpec, EnvObs)>),
    Done(Result<Outcome>),
}

struct Worker {
    commands: Sender<Command>,
    thread: Option<JoinHandle<()>>,
    /// Set when the thread has finished (so Drop never joins a stuck one).
    exited: Arc<AtomicBool>,
    /// Replacements of this env so far; replies of older ones are ignored.
    generation: u64,
    /// Why it was replaced, until the replacement's first observation arrives.
    replaced: Option<String>,
}

type Replies = (usize, u64, Reply);

/// The environments of one actor.
pub struct VecEnv {
    workers: Vec<Worker>,
    replies: Receiver<Replies>,
    reply_tx: Sender<Replies>,
    config: EnvConfig,
    seed: u64,
    max_restarts: u32,
    spec: NetworkSpec,
}

fn spawn_worker(
    index: usize,
    generation: u64,
    config: &EnvConfig,
    seed: u64,
    max_restarts: u32,
    reply_tx: &Sender<Replies>,
) -> Result<Worker> {
    let (commands, command_rx) = channel();
    let (config, reply_tx) = (config.clone(), reply_tx.clone());
    let exited = Arc::new(AtomicBool::new(false));
    let done = exited.clone();
    // A replacement plays another seed than the env it replaces.
    let seed = seed.wrapping_add(generation.wrapping_mul(7919));
    let thread = std::thread::Builder::new()
        .name(format!("env-{index}"))
        .spawn(move || {
            run_worker(index, generation, config, seed, max_restarts, command_rx, reply_tx);
            done.store(true, Ordering::SeqCst);
        })
        .map_err(|e| Error::Config(format!("cannot start an environment thread: {e}")))?;
    Ok(Worker { commands, thread: Some(thread), exited, generation, replaced: None })
}

/// Starts a replacement environment, trying up to `max_restarts` times.
fn restart(config: &EnvConfig, seed: u64, attempt: &mut u64, max_restarts: u32, error: &str) -> Result<(Env, EnvObs)> {
    let mut last = String::new();
    for _ in 0..max_restarts.max(1) {
        *attempt += 1;
        // A fresh seed per restart, so a seed that crashes is not replayed.
        let started = Env::start(config, seed.wrapping_add(*attempt * 1_000_003))
            .and_then(|mut env| env.reset().map(|obs| (env, obs)));
        match started {
            Ok(ok) => return Ok(ok),
            Err(e) => last = e.to_string(),
        }
    }
    Err(Error::Config(format!("the environment failed ({error}) and {max_restarts} restarts failed too: {last}")))
}

fn run_worker(
    index: usize,
    generation: u64,
    config: EnvConfig,
    seed: u64,
    max_restarts: u32,
    commands: Receiver<Command>,
    replies: Sender<Replies>,
) {
    let started = Env::start(&config, seed).and_then(|mut env| env.reset().map(|obs| (env, obs)));
    let mut env = match started {
        Ok((env, obs)) => {
            let _ = replies.send((index, generation, Reply::Started(Ok((env.spec(), obs)))));
            Some(env)
        }
        Err(e) => {
            let _ = replies.send((index, generation, Reply::Started(Err(e))));
            return;
        }
    };
    let mut attempt = 0;
    while let Ok(Command::Step(action)) = commands.recv() {
        let Some(current) = env.as_mut() else { break };
        let done = match current.step(action) {
            Ok(step) => Ok(Outcome::Stepped(Box::new(step))),
            Err(e) => {
                let error = e.to_string();
                // Close the broken engine before starting its replacement.
                env = None;
                restart(&config, seed, &mut attempt, max_restarts, &error).map(|(new, obs)| {
                    env = Some(new);
                    Outcome::Restarted { error, obs }
                })
            }
        };
        let failed = done.is_err();
        if replies.send((index, generation, Reply::Done(done))).is_err() || failed {
            break;
        }
    }
    // Dropping the environment closes its engine.
}

impl VecEnv {
    /// Starts `n` environments of `config`, env `i` seeded with `seed + i`,
    /// and returns them with each one's first observation.
    pub fn start(config: &EnvConfig, n: usize, seed: u64, max_restarts: u32) -> Result<(Self, Vec<EnvObs>)> {
        config.validate()?;
        let (reply_tx, replies) = channel();
        let mut workers = Vec::with_capacity(n);
        for i in 0..n {
            workers.push(spawn_worker(i, 0, config, seed.wrapping_add(i as u64), max_restarts, &reply_tx)?);
        }
        let mut first: Vec<Option<EnvObs>> = vec![None; n];
        let mut spec: Option<NetworkSpec> = None;
        let mut collect = || -> Result<NetworkSpec> {
            for _ in 0..n {
                let Ok((i, _, Reply::Started(started))) = replies.recv() else {
                    return Err(Error::Config("an environment stopped while starting".into()));
                };
                let (s, obs) = started.map_err(|e| Error::Config(format!("environment {i}: {e}")))?;
                if spec.as_ref().is_some_and(|p| *p != s) {
                    return Err(Error::Config(format!("environment {i} needs a different network ({s:?})")));
                }
                spec = Some(s);
                first[i] = Some(obs);
            }
            spec.take().ok_or_else(|| Error::Config("an actor needs at least one environment".into()))
        };
        let spec = match collect() {
            Ok(spec) => spec,
            Err(e) => {
                // The others may be starting engines still: let them finish
                // and close, or a process that exits now orphans them (seen
                // here: an engine outlived its actor and held the actor's
                // stdout open).
                join_workers(workers);
                return Err(e);
            }
        };
        let first = first.into_iter().map(Option::unwrap_or_default).collect();
        let config = config.clone();
        Ok((Self { workers, replies, reply_tx, config, seed, max_restarts, spec }, first))
    }

    /// The network the environments need.
    pub fn spec(&self) -> &NetworkSpec {
        &self.spec
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.workers.len()
    }

    /// True without environments (never, once started).
    pub fn is_empty(&self) -> bool {
        self.workers.is_empty()
    }

    /// Starts environment `i` on `action`; its outcome comes from [`VecEnv::next`].
    pub fn dispatch(&self, i: usize, action: usize) -> Result<()> {
        let w = self.workers.get(i).ok_or_else(|| Error::Config(format!("no environment {i}")))?;
        w.commands.send(Command::Step(action)).map_err(|_| Error::Config(format!("environment {i} has stopped")))
    }

    /// Gives up on environment `i`, whose step does not return (an engine
    /// killed while holding ViZDoom's message-queue lock leaves its client
    /// waiting forever, seen here), and starts a replacement in a new thread.
    /// The stuck thread is left behind (it holds no GIL: it waits inside
    /// `make_action`); its outcome, if it ever comes, is ignored. The
    /// replacement's first observation arrives as [`Outcome::Restarted`].
    pub fn replace(&mut self, i: usize, why: String) -> Result<()> {
        let Some(old) = self.workers.get(i) else { return Err(Error::Config(format!("no environment {i}"))) };
        let generation = old.generation + 1;
        let base = self.seed.wrapping_add(i as u64);
        let mut new = spawn_worker(i, generation, &self.config, base, self.max_restarts, &self.reply_tx)?;
        new.replaced = Some(why);
        // Dropping the old handle detaches the stuck thread.
        self.workers[i] = new;
        Ok(())
    }

    /// The next finished step of any environment, waiting at most `timeout`
    /// (`None` when nothing finished in time).
    pub fn next(&mut self, timeout: std::time::Duration) -> Result<Option<(usize, Outcome)>> {
        match self.replies.recv_timeout(timeout) {
            Ok((i, g, _)) if self.workers.get(i).is_none_or(|w| w.generation != g) => Ok(None),
            Ok((i, _, Reply::Done(outcome))) => Ok(Some((i, outcome?))),
            Ok((i, _, Reply::Started(started))) => {
                let why = self.workers[i].replaced.take().unwrap_or_else(|| "restarted".into());
                let (_, obs) = started
                    .map_err(|e| Error::Config(format!("environment {i} failed ({why}) and could not restart: {e}")))?;
                Ok(Some((i, Outcome::Restarted { error: why, obs })))
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => Ok(None),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                Err(Error::Config("every environment has stopped".into()))
            }
        }
    }
}

impl Drop for VecEnv {
    fn drop(&mut self) {
        join_workers(std::mem::take(&mut self.workers));
    }
}

/// Closing the command channels ends every worker, which closes its engine;
/// waits for them so no engine process outlives the actor, but never for one
/// stuck inside ViZDoom (30 s at most).
fn join_workers(workers: Vec<Worker>) {
    let workers: Vec<(Option<JoinHandle<()>>, Arc<AtomicBool>)> =
        workers.into_iter().map(|mut w| (w.thread.take(), w.exited.clone())).collect();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    for (thread, exited) in workers {
        while !exited.load(Ordering::SeqCst) && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        if exited.load(Ordering::SeqCst)
            && let Some(t) = thread
        {
            let _ = t.join();
        }
    }
}
