//! The key-expression map (DESIGN.md section 3). Every key segdoom puts,
//! subscribes, queries or declares is built by a function here.
//!
//! | key | payload |
//! |---|---|
//! | `segdoom/<run>/rollout/<id>` | `RolloutChunk` |
//! | `segdoom/<run>/weights` | `PolicyWeights` (latest wins) |
//! | `segdoom/<run>/weights/latest` | queryable, `PolicyWeights` |
//! | `segdoom/<run>/segment` | queryable, `SegmentRequest` -> `SegmentReply` |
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

/// What kind of component a liveliness token announces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ComponentKind {
    /// An actor process.
    Actor,
    /// The PPO learner.
    Learner,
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
        // The weights subscription must not also receive `weights/latest` replies.
        assert!(!weights(&run).expect("key").intersects(&weights_latest(&run).expect("key")));
    }
}
