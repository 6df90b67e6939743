//! The key-expression map (DESIGN.md section 3). Every key segdoom puts,
//! subscribes, queries or declares is built by a function here.
//!
//! | key | payload |
//! |---|---|
//! | `segdoom/<run>/rollout/<id>` | `RolloutChunk` |
//! | `segdoom/<run>/weights` | `PolicyWeights` (latest wins) |
//! | `segdoom/<run>/weights/latest` | queryable, `PolicyWeights` |
//! | `segdoom/<run>/segment` | queryable, `SegmentRequest` -> `SegmentReply` |
//! | `segdoom/<run>/act` | queryable, `ActRequest` -> `ActReply` (central inference) |
//! | `segdoom/<run>/episode/<id>` | `EpisodeSummary` |
//! | `segdoom/<run>/capture/<id>` | `CaptureFrame` |
//! | `segdoom/<run>/stats/<id>` | `ComponentStats` |
//! | `segdoom/<run>/alive/<kind>/<id>` | liveliness token |

use std::fmt;

use zenoh::key_expr::KeyExpr;

use crate::{Error, Result};

/// The first chunk of every segdoom key.
pub const ROOT: &str = "segdoom";

fn validate(what: &'static str, value: &str) -> Result<()> {
    let ok = !value.is_empty()
        && value.len() <= 64
        && value.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok { Ok(()) } else { Err(Error::InvalidId { what, value: value.to_string() }) }
}

macro_rules! id_type {
    ($name:ident, $what:literal) => {
        #[doc = concat!("A validated ", $what, ": safe inside a key expression.")]
        #[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub struct $name(String);

        impl $name {
            #[doc = concat!("Validates a ", $what, ".")]
            pub fn new(value: impl Into<String>) -> Result<Self> {
                let value = value.into();
                validate($what, &value)?;
                Ok(Self(value))
            }

            /// The id as text.
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }

        impl std::str::FromStr for $name {
            type Err = Error;
            fn from_str(s: &str) -> Result<Self> {
                Self::new(s)
            }
        }
    };
}

id_type!(RunId, "run id");
id_type!(ComponentId, "component id");

/// An id made from any text: characters outside `[A-Za-z0-9_-]` become
/// `-`, cut to `max` characters (at least 1: an empty text gives `x`).
pub fn sanitize_id(text: &str, max: usize) -> String {
    let s: String = text
        .trim()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '-' })
        .take(max.clamp(1, 64))
        .collect();
    if s.is_empty() { "x".into() } else { s }
}

/// The default id of an actor started without `--id`: `SEGDOOM_ACTOR_ID`,
/// else this host's name made a valid id plus a short random suffix (under
/// `docker compose --scale` every replica is pid 1 on a host of its own
/// name, so the pid alone would collide).
pub fn default_actor_id() -> Result<ComponentId> {
    if let Some(id) = std::env::var("SEGDOOM_ACTOR_ID").ok().filter(|v| !v.is_empty()) {
        return ComponentId::new(id);
    }
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "actor".into());
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    let mut x = (nanos as u64) ^ (u64::from(std::process::id()) << 32) ^ 0x9E37_79B9_7F4A_7C15;
    // One SplitMix64 step mixes the clock and pid into the suffix.
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ComponentId::new(format!("{}-{:06x}", sanitize_id(&host, 57), (x ^ (x >> 31)) & 0xff_ffff))
}

/// What kind of component a liveliness token announces.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, clap::ValueEnum)]
pub enum ComponentKind {
    /// The PPO learner.
    Learner,
    /// An actor process.
    Actor,
    /// A segmentation service.
    Segmenter,
    /// An episode recorder.
    Recorder,
}

impl ComponentKind {
    /// The key chunk for this kind.
    pub const fn as_str(self) -> &'static str {
        match self {
            Self::Actor => "actor",
            Self::Learner => "learner",
            Self::Segmenter => "segmenter",
            Self::Recorder => "recorder",
        }
    }

    /// Every kind, in the order `segdoom status` lists them.
    pub const ALL: [Self; 4] = [Self::Learner, Self::Actor, Self::Segmenter, Self::Recorder];

    /// The kind whose key chunk is `s`.
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.as_str() == s)
    }
}

impl fmt::Display for ComponentKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A segdoom key taken apart: `segdoom/<run>/<topic>[/<rest>]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyParts<'a> {
    /// The run id.
    pub run: &'a str,
    /// `rollout`, `weights`, `segment`, `episode`, `capture`, `stats`, `alive`.
    pub topic: &'a str,
    /// What follows the topic: the component id (`rollout/<id>`), `latest`
    /// (`weights/latest`), `<kind>/<id>` (`alive`), or nothing.
    pub rest: Option<&'a str>,
}

impl KeyParts<'_> {
    /// The component a per-component key names (`rollout`, `episode`,
    /// `capture`, `stats` and `alive` keys).
    pub fn component(&self) -> Option<&str> {
        match self.topic {
            "rollout" | "episode" | "capture" | "stats" => self.rest.filter(|r| !r.contains('/')),
            "alive" => self.rest.and_then(|r| r.split_once('/')).map(|(_, id)| id),
            _ => None,
        }
    }

    /// The kind an `alive/<kind>/<id>` key announces.
    pub fn alive_kind(&self) -> Option<ComponentKind> {
        (self.topic == "alive").then_some(())?;
        ComponentKind::parse(self.rest?.split_once('/')?.0)
    }
}

/// Takes a key this module built apart; `None` for keys outside the map.
pub fn parse(key: &str) -> Option<KeyParts<'_>> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
    let (run, rest) = rest.split_once('/')?;
    let (topic, rest) = match rest.split_once('/') {
        Some((t, r)) => (t, Some(r)),
        None => (rest, None),
    };
    (!run.is_empty() && !topic.is_empty()).then_some(KeyParts { run, topic, rest })
}

fn key(s: String) -> Result<KeyExpr<'static>> {
    // Ids are validated, so this only fails if the map itself is wrong.
    KeyExpr::try_from(s).map_err(|e| Error::BusConfig(e.to_string()))
}

/// `segdoom/<run>/**`: everything of a run (the recorder's subscription).
pub fn run_all(run: &RunId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/**"))
}

/// `segdoom/<run>/rollout/<id>`.
pub fn rollout(run: &RunId, actor: &ComponentId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/rollout/{actor}"))
}

/// `segdoom/<run>/rollout/*`: every actor's rollouts.
pub fn rollout_all(run: &RunId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/rollout/*"))
}

/// `segdoom/<run>/weights`.
pub fn weights(run: &RunId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/weights"))
}

/// `segdoom/<run>/weights/latest`.
pub fn weights_latest(run: &RunId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/weights/latest"))
}

/// `segdoom/<run>/segment`.
pub fn segment(run: &RunId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/segment"))
}

/// `segdoom/<run>/act`: central inference (the learner's process answers).
pub fn act(run: &RunId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/act"))
}

/// `segdoom/<run>/episode/<id>`.
pub fn episode(run: &RunId, component: &ComponentId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/episode/{component}"))
}

/// `segdoom/<run>/episode/*`: every component's episode summaries.
pub fn episode_all(run: &RunId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/episode/*"))
}

/// `segdoom/<run>/capture/<id>`.
pub fn capture(run: &RunId, component: &ComponentId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/capture/{component}"))
}

/// `segdoom/<run>/stats/<id>`.
pub fn stats(run: &RunId, component: &ComponentId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/stats/{component}"))
}

/// `segdoom/<run>/alive/<kind>/<id>`.
pub fn alive(run: &RunId, kind: ComponentKind, component: &ComponentId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/alive/{}/{component}", kind.as_str()))
}

/// `segdoom/<run>/stats/*`: every component's stats (and their queryables).
pub fn stats_all(run: &RunId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/stats/*"))
}

/// `segdoom/<run>/alive/**`: every live component of a run.
pub fn alive_run(run: &RunId) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/alive/**"))
}

/// `segdoom/<run>/alive/<kind>/*`.
pub fn alive_all(run: &RunId, kind: ComponentKind) -> Result<KeyExpr<'static>> {
    key(format!("{ROOT}/{run}/alive/{}/*", kind.as_str()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_reject_key_expression_syntax() {
        for bad in ["", "a/b", "*", "**", "a$b", "run?", "x#y", "with space", &"x".repeat(65)] {
            assert!(RunId::new(bad).is_err(), "{bad:?}");
        }
        assert_eq!(RunId::new("thesis-map1_ss").expect("valid").as_str(), "thesis-map1_ss");
    }

    #[test]
    fn ids_from_any_text() {
        assert_eq!(sanitize_id("node.example.com\n", 64), "node-example-com");
        assert_eq!(sanitize_id("", 64), "x");
        assert_eq!(sanitize_id(&"h".repeat(100), 57).len(), 57);
        let id = default_actor_id().unwrap();
        assert!(ComponentId::new(id.as_str()).is_ok() && id.as_str().len() <= 64, "{id}");
        assert_ne!(default_actor_id().unwrap(), id, "two actors on one host differ");
    }

    #[test]
    fn map_matches_design() {
        let run = RunId::new("r1").expect("valid");
        let a = ComponentId::new("actor-0").expect("valid");
        assert_eq!(rollout(&run, &a).expect("key").as_str(), "segdoom/r1/rollout/actor-0");
        assert!(rollout_all(&run).expect("key").intersects(&rollout(&run, &a).expect("key")));
        assert_eq!(weights_latest(&run).expect("key").as_str(), "segdoom/r1/weights/latest");
        assert_eq!(alive(&run, ComponentKind::Actor, &a).expect("key").as_str(), "segdoom/r1/alive/actor/actor-0");
        let all = run_all(&run).expect("key");
        for k in [weights(&run), segment(&run), episode(&run, &a), capture(&run, &a), stats(&run, &a)] {
            assert!(all.includes(&k.expect("key")));
        }
        for k in [rollout(&run, &a), stats(&run, &a), alive(&run, ComponentKind::Learner, &a)] {
            let k = k.expect("key");
            let p = parse(k.as_str()).expect("ours");
            assert_eq!((p.run, p.component()), ("r1", Some("actor-0")), "{k}");
        }
        let p = parse("segdoom/r1/alive/segmenter/seg-1").expect("alive");
        assert_eq!(p.alive_kind(), Some(ComponentKind::Segmenter));
        assert_eq!(parse("segdoom/r1/weights/latest").expect("weights").rest, Some("latest"));
        assert_eq!(parse("segdoom/r1/alive/nope/x").expect("alive").alive_kind(), None);
        for outside in ["other/r1/weights", "segdoom", "segdoom/r1", "segdoom//x"] {
            assert_eq!(parse(outside), None, "{outside}");
        }
        // The weights subscription must not also receive `weights/latest` replies.
        assert!(!weights(&run).expect("key").intersects(&weights_latest(&run).expect("key")));
    }
}
