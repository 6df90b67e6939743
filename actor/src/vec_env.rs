//! `k` environments stepping in parallel, one thread each.
//!
//! Every step the actor hands one action to each environment and collects
//! all outcomes, so the policy can act on the whole batch at once. ViZDoom
//! releases the GIL inside `make_action` and runs its engine in its own
//! process, so the engines of one actor work at the same time.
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
    replies: Receiver<Reply>,
    thread: Option<JoinHandle<()>>,
}

/// The environments of one actor.
pub struct VecEnv {
    workers: Vec<Worker>,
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

fn run_worker(config: EnvConfig, seed: u64, max_restarts: u32, commands: Receiver<Command>, replies: Sender<Reply>) {
    let started = Env::start(&config, seed).and_then(|mut env| env.reset().map(|obs| (env, obs)));
    let mut env = match started {
        Ok((env, obs)) => {
            let _ = replies.send(Reply::Started(Ok((env.spec(), obs))));
            Some(env)
        }
        Err(e) => {
            let _ = replies.send(Reply::Started(Err(e)));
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
        if replies.send(Reply::Done(done)).is_err() || failed {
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
        let mut workers = Vec::with_capacity(n);
        for i in 0..n {
            let (commands, command_rx) = channel();
            let (reply_tx, replies) = channel();
            let config = config.clone();
            let env_seed = seed.wrapping_add(i as u64);
            let thread = std::thread::Builder::new()
                .name(format!("env-{i}"))
                .spawn(move || run_worker(config, env_seed, max_restarts, command_rx, reply_tx))
                .map_err(|e| Error::Config(format!("cannot start an environment thread: {e}")))?;
            workers.push(Worker { commands, replies, thread: Some(thread) });
        }
        let mut first = Vec::with_capacity(n);
        let mut spec = None;
        for (i, w) in workers.iter().enumerate() {
            let Ok(Reply::Started(started)) = w.replies.recv() else {
                return Err(Error::Config(format!("environment {i} stopped while starting")));
            };
            let (s, obs) = started?;
            if spec.as_ref().is_some_and(|p| *p != s) {
                return Err(Error::Config(format!("environment {i} needs a different network ({s:?})")));
            }
            spec = Some(s);
            first.push(obs);
        }
        let spec = spec.ok_or_else(|| Error::Config("an actor needs at least one environment".into()))?;
        Ok((Self { workers, spec }, first))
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

    /// Plays `actions[i]` in environment `i`, all at once.
    pub fn step(&mut self, actions: &[usize]) -> Result<Vec<Outcome>> {
        if actions.len() != self.workers.len() {
            return Err(Error::Config(format!("{} actions for {} environments", actions.len(), self.workers.len())));
        }
        for (i, (w, &a)) in self.workers.iter().zip(actions).enumerate() {
            w.commands.send(Command::Step(a)).map_err(|_| Error::Config(format!("environment {i} has stopped")))?;
        }
        self.workers
            .iter()
            .enumerate()
            .map(|(i, w)| match w.replies.recv() {
                Ok(Reply::Done(outcome)) => outcome,
                _ => Err(Error::Config(format!("environment {i} stopped mid-step"))),
            })
            .collect()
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
