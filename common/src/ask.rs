//! Asking a queryable service until it answers: the loop the segmentation
//! and central inference clients share (attempts, timeouts, and answers
//! that say "ask again").

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::key_expr::KeyExpr;

use crate::{Error, Result};

/// What a client makes of one reply to its request.
pub enum Verdict<T> {
    /// The answer (or a refusal that asking again would not change).
    Done(T),
    /// The service is busy or not ready yet (a full queue, weights on their
    /// way): ask again after the backoff, without using an attempt up, as
    /// long as the attempts' time lasts. Says why.
    Again(String),
    /// Not an answer to this request (another's, undecodable): wait for
    /// another reply.
    Skip,
}

/// A client's handle on one queryable service.
#[derive(Clone)]
pub struct Service {
    /// The session the requests go out on.
    pub session: zenoh::Session,
    /// The queryable's key.
    pub key: KeyExpr<'static>,
    /// Who asks (in every request).
    pub actor_id: String,
    /// How long one attempt waits.
    pub timeout: Duration,
    /// Attempts before giving up.
    pub attempts: u32,
    next_id: Arc<AtomicU64>,
}

impl Service {
    /// A handle on `key` for `actor_id`; each request waits up to `timeout`
    /// and is tried `attempts` times (at least once).
    pub fn new(
        session: &zenoh::Session,
        key: KeyExpr<'static>,
        actor_id: &str,
        timeout: Duration,
        attempts: u32,
    ) -> Self {
        Self {
            session: session.clone(),
            key,
            actor_id: actor_id.to_string(),
            timeout,
            attempts: attempts.max(1),
            next_id: Arc::new(AtomicU64::new(0)),
        }
    }

    /// A new request id (clones share the counter).
    pub fn request_id(&self) -> u64 {
        self.next_id.fetch_add(1, Ordering::Relaxed)
    }

    /// Asks with `payload` until `judge` takes a reply as [`Verdict::Done`]:
    /// `Ok(Ok(answer))`, or `Ok(Err(why))` once every attempt went
    /// unanswered or the time ran out ("no answer", or the last
    /// [`Verdict::Again`]'s reason); `backoff` is the pause before asking
    /// again after [`Verdict::Again`]. `silent(attempt)` hears each attempt
    /// that got no answer.
    pub fn ask<T>(
        &self,
        payload: &[u8],
        backoff: Duration,
        mut judge: impl FnMut(&[u8]) -> Verdict<T>,
        mut silent: impl FnMut(u32),
    ) -> Result<std::result::Result<T, String>> {
        let attempts = self.attempts;
        let budget = Instant::now() + self.timeout * attempts;
        let mut last = String::from("no answer");
        let mut attempt = 0;
        while attempt < attempts {
            attempt += 1;
            let replies = self
                .session
                .get(self.key.clone())
                .payload(payload.to_vec())
                .timeout(self.timeout)
                .wait()
                .map_err(|e| Error::Bus(e.to_string()))?;
            let mut again = false;
            while let Ok(reply) = replies.recv() {
                let Ok(sample) = reply.result() else { continue };
                match judge(&sample.payload().to_bytes()) {
                    Verdict::Done(answer) => return Ok(Ok(answer)),
                    Verdict::Again(why) => {
                        last = why;
                        again = true;
                        break;
                    }
                    Verdict::Skip => {}
                }
            }
            if again && Instant::now() < budget {
                attempt -= 1;
                std::thread::sleep(backoff);
                continue;
            }
            silent(attempt);
        }
        Ok(Err(last))
    }
}
