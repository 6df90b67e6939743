//! How a role shows itself on the bus: a liveliness token under
//! `segdoom/<run>/alive/<kind>/<id>` (refused while another process holds
//! the same one), and its `ComponentStats`, both published on
//! `segdoom/<run>/stats/<id>` and served there to queries, so `segdoom
//! status` reads every role's latest stats at once instead of waiting for
//! the next period.

use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::key_expr::KeyExpr;

use crate::keys::{self, ComponentId, ComponentKind, RunId};
use crate::{Error, Result};

/// How long a start waits for a token of the same id to go away: a process
/// killed without closing its session keeps its token until zenoh's lease
/// (10 s by default) runs out, and its restart should not be refused for that.
pub const DUPLICATE_WAIT: Duration = Duration::from_secs(15);

fn bus(e: impl std::fmt::Display) -> Error {
    Error::Bus(e.to_string())
}

/// A value published on one key and served to queries on another (or the
/// same): the newest weights on `weights` and `weights/latest`, a role's
/// stats on `stats/<id>`. Whoever joins late asks instead of waiting.
pub struct Latest {
    publisher: zenoh::pubsub::Publisher<'static>,
    slot: Arc<Mutex<Vec<u8>>>,
    _queryable: zenoh::query::Queryable<()>,
}

impl Latest {
    /// Declares the publisher on `put_key` and the queryable on `query_key`;
    /// nothing is served until the first [`Latest::put`].
    pub fn declare(session: &zenoh::Session, put_key: KeyExpr<'static>, query_key: KeyExpr<'static>) -> Result<Self> {
        let slot: Arc<Mutex<Vec<u8>>> = Arc::default();
        let serve = slot.clone();
        // Replies name the served key, not the query's (`stats/*`), so a
        // reader knows whose value it got.
        let own = query_key.clone();
        let queryable = session
            .declare_queryable(query_key)
            .callback(move |q| {
                let bytes = serve.lock().unwrap_or_else(PoisonError::into_inner).clone();
                if !bytes.is_empty() {
                    let _ = q.reply(own.clone(), bytes).wait();
                }
            })
            .wait()
            .map_err(bus)?;
        let publisher = session.declare_publisher(put_key).wait().map_err(bus)?;
        Ok(Self { publisher, slot, _queryable: queryable })
    }

    /// Publishes `bytes` and serves them from now on.
    pub fn put(&self, bytes: Vec<u8>) -> Result<()> {
        self.slot.lock().unwrap_or_else(PoisonError::into_inner).clone_from(&bytes);
        self.publisher.put(bytes).wait().map_err(bus)
    }
}

/// A live role: its liveliness token and its stats. Dropping it leaves.
pub struct Presence {
    _token: zenoh::liveliness::LivelinessToken,
    stats: Latest,
    id: ComponentId,
}

/// A role's id, checked free on its run but not yet announced: a role
/// claims its id first, sets up what it serves, then goes live, so whoever
/// sees it live (`segdoom status --wait`) finds it serving.
pub struct Claim {
    session: zenoh::Session,
    key: KeyExpr<'static>,
    run: RunId,
    id: ComponentId,
}

impl Claim {
    /// Announces the role: its stats queryable, then its liveliness token.
    pub fn go_live(self) -> Result<Presence> {
        // The stats queryable first: whoever sees the token can query it.
        let stats_key = keys::stats(&self.run, &self.id)?;
        let stats = Latest::declare(&self.session, stats_key.clone(), stats_key)?;
        let token = self.session.liveliness().declare_token(self.key).wait().map_err(bus)?;
        Ok(Presence { _token: token, stats, id: self.id })
    }
}

impl Presence {
    /// Announces `kind`/`id` on `run` at once: [`Presence::claim`] then
    /// [`Claim::go_live`].
    pub fn declare(session: &zenoh::Session, run: &RunId, kind: ComponentKind, id: &ComponentId) -> Result<Self> {
        Self::claim(session, run, kind, id)?.go_live()
    }

    /// Checks that no other live process holds `kind`/`id` on `run`: refused,
    /// with an error naming the id, while one still does after
    /// [`DUPLICATE_WAIT`]. (Two processes starting at the same moment can
    /// both pass: the check is not a lock.)
    pub fn claim(session: &zenoh::Session, run: &RunId, kind: ComponentKind, id: &ComponentId) -> Result<Claim> {
        let key = keys::alive(run, kind, id)?;
        let deadline = Instant::now() + DUPLICATE_WAIT;
        let mut warned = false;
        while holders(session, &key)? > 0 {
            if Instant::now() >= deadline {
                return Err(Error::Duplicate { kind: kind.as_str(), id: id.to_string(), run: run.to_string() });
            }
            if !warned {
                tracing::warn!(%kind, %id, %run, "another process holds this id; waiting for it to leave");
                warned = true;
            }
            std::thread::sleep(Duration::from_millis(500));
        }
        Ok(Claim { session: session.clone(), key, run: run.clone(), id: id.clone() })
    }

    /// The id it announces.
    pub fn id(&self) -> &ComponentId {
        &self.id
    }

    /// Publishes an encoded `ComponentStats` (and serves it to `status`).
    pub fn publish_stats(&self, bytes: Vec<u8>) -> Result<()> {
        self.stats.put(bytes)
    }
}

/// How many live tokens match `key`.
fn holders(session: &zenoh::Session, key: &KeyExpr<'static>) -> Result<usize> {
    let replies = session.liveliness().get(key.clone()).timeout(Duration::from_secs(2)).wait().map_err(bus)?;
    let mut n = 0;
    while let Ok(reply) = replies.recv() {
        n += usize::from(reply.result().is_ok());
    }
    Ok(n)
}

/// The live roles of `run` as `(kind, id)`, sorted.
pub fn live_roles(session: &zenoh::Session, run: &RunId, timeout: Duration) -> Result<Vec<(ComponentKind, String)>> {
    let replies = session.liveliness().get(keys::alive_run(run)?).timeout(timeout).wait().map_err(bus)?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        let Some(parts) = keys::parse(sample.key_expr().as_str()) else { continue };
        if let (Some(kind), Some(id)) = (parts.alive_kind(), parts.component()) {
            out.push((kind, id.to_string()));
        }
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// Every role's latest stats on `run`: `(component id, encoded ComponentStats)`.
pub fn latest_stats(session: &zenoh::Session, run: &RunId, timeout: Duration) -> Result<Vec<(String, Vec<u8>)>> {
    let replies = session.get(keys::stats_all(run)?).timeout(timeout).wait().map_err(bus)?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        if let Some(id) = keys::parse(sample.key_expr().as_str()).and_then(|p| p.component().map(String::from)) {
            out.push((id, sample.payload().to_bytes().into_owned()));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::BusArgs;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_second_holder_of_an_id_is_refused_and_stats_are_served() {
        let ep = crate::bus::free_loopback_endpoint().unwrap();
        let a = BusArgs::loopback(vec![ep.clone()], vec![]).open().await.unwrap();
        let b = BusArgs::loopback(vec![], vec![ep]).open().await.unwrap();
        let run = RunId::new("presence").unwrap();
        let id = ComponentId::new("learner").unwrap();
        let (a2, run2, id2) = (a.clone(), run.clone(), id.clone());
        let first = tokio::task::spawn_blocking(move || {
            Presence::declare(&a2, &run2, ComponentKind::Learner, &id2).inspect(|p| {
                p.publish_stats(b"stats".to_vec()).unwrap();
            })
        })
        .await
        .unwrap()
        .unwrap();
        let (b2, run2) = (b.clone(), run.clone());
        let seen = tokio::task::spawn_blocking(move || {
            let deadline = Instant::now() + Duration::from_secs(20);
            loop {
                let roles = live_roles(&b2, &run2, Duration::from_secs(1)).unwrap();
                if !roles.is_empty() || Instant::now() > deadline {
                    return (roles, latest_stats(&b2, &run2, Duration::from_secs(1)).unwrap());
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        })
        .await
        .unwrap();
        assert_eq!(seen.0, vec![(ComponentKind::Learner, "learner".to_string())]);
        assert_eq!(seen.1, vec![("learner".to_string(), b"stats".to_vec())]);
        // The same id again is refused (after the wait for the first to leave)...
        let started = Instant::now();
        let (b2, run2, id2) = (b.clone(), run.clone(), id.clone());
        let err = tokio::task::spawn_blocking(move || Presence::declare(&b2, &run2, ComponentKind::Learner, &id2))
            .await
            .unwrap()
            .err()
            .expect("a duplicate");
        assert!(err.to_string().contains("learner") && started.elapsed() >= DUPLICATE_WAIT, "{err}");
        // ...and taken once the first holder leaves.
        drop(first);
        let again = tokio::task::spawn_blocking(move || Presence::declare(&b, &run, ComponentKind::Learner, &id))
            .await
            .unwrap();
        assert!(again.is_ok());
    }
}
