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
}

/// The environments of one actor.
pub struct VecEnv {
    workers: Vec<Worker>,
    replies: Receiver<(usize, Reply)>,
    spec: NetworkSpec,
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
    config: EnvConfig,
    seed: u64,
    max_restarts: u32,
    commands: Receiver<Command>,
    replies: Sender<(usize, Reply)>,
) {
    let started = Env::start(&config, seed).and_then(|mut env| env.reset().map(|obs| (env, obs)));
    let mut env = match started {
        Ok((env, obs)) => {
            let _ = replies.send((index, Reply::Started(Ok((env.spec(), obs)))));
            Some(env)
        }
        Err(e) => {
            let _ = replies.send((index, Reply::Started(Err(e))));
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
        if replies.send((index, Reply::Done(done))).is_err() || failed {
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
            let (commands, command_rx) = channel();
            let (config, reply_tx) = (config.clone(), reply_tx.clone());
            let env_seed = seed.wrapping_add(i as u64);
            let thread = std::thread::Builder::new()
                .name(format!("env-{i}"))
                .spawn(move || run_worker(i, config, env_seed, max_restarts, command_rx, reply_tx))
                .map_err(|e| Error::Config(format!("cannot start an environment thread: {e}")))?;
            workers.push(Worker { commands, thread: Some(thread) });
        }
        drop(reply_tx);
        let mut first: Vec<Option<EnvObs>> = vec![None; n];
        let mut spec: Option<NetworkSpec> = None;
        for _ in 0..n {
            let Ok((i, Reply::Started(started))) = replies.recv() else {
                return Err(Error::Config("an environment stopped while starting".into()));
            };
            let (s, obs) = started.map_err(|e| Error::Config(format!("environment {i}: {e}")))?;
            if spec.as_ref().is_some_and(|p| *p != s) {
                return Err(Error::Config(format!("environment {i} needs a different network ({s:?})")));
            }
            spec = Some(s);
            first[i] = Some(obs);
        }
        let spec = spec.ok_or_else(|| Error::Config("an actor needs at least one environment".into()))?;
        let first = first.into_iter().map(Option::unwrap_or_default).collect();
        Ok((Self { workers, replies, spec }, first))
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

    /// The next finished step of any environment, waiting at most `timeout`
    /// (`None` when nothing finished in time).
    pub fn next(&self, timeout: std::time::Duration) -> Result<Option<(usize, Outcome)>> {
        match self.replies.recv_timeout(timeout) {
            Ok((i, Reply::Done(outcome))) => Ok(Some((i, outcome?))),
            Ok((i, Reply::Started(_))) => Err(Error::Config(format!("environment {i} started twice"))),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => Ok(None),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                Err(Error::Config("every environment has stopped".into()))
            }
        }
    }
}

impl Drop for VecEnv {
    fn drop(&mut self) {
        // Closing the command channels ends every worker, which closes its
        // engine; wait for them so no engine process outlives the actor.
        let threads: Vec<_> = self.workers.iter_mut().filter_map(|w| w.thread.take()).collect();
        self.workers.clear();
        for t in threads {
            let _ = t.join();
        }
    }
}
