//! Which `segdoom.v1` message each key expression carries (the key map of
//! `segdoom-common::keys`), so the recorder can name a schema per channel.

use segdoom_common::keys;

/// The fully qualified message type published on `key`
/// (`segdoom/<run>/<kind>/...`), or `None` for keys that carry no message a
/// log keeps (liveliness tokens, queries).
pub fn message_type(key: &str) -> Option<&'static str> {
    let k = keys::parse(key)?;
    match (k.topic, k.rest) {
        ("rollout", Some(_)) => Some("segdoom.v1.RolloutChunk"),
        ("weights", None) => Some("segdoom.v1.PolicyWeights"),
        ("episode", Some(_)) => Some("segdoom.v1.EpisodeSummary"),
        ("capture", Some(_)) => Some("segdoom.v1.CaptureFrame"),
        ("stats", Some(_)) => Some("segdoom.v1.ComponentStats"),
        _ => None,
    }
}

/// The run id of a segdoom key.
pub fn run_of(key: &str) -> Option<&str> {
    keys::parse(key).map(|k| k.run)
}

/// Topics of the Foxglove image channels beside a capture channel.
pub fn image_topics(capture_key: &str) -> (String, String) {
    (format!("{capture_key}/rgb"), format!("{capture_key}/ss"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_published_kind_has_its_type() {
        assert_eq!(message_type("segdoom/r/rollout/actor-0"), Some("segdoom.v1.RolloutChunk"));
        assert_eq!(message_type("segdoom/r/weights"), Some("segdoom.v1.PolicyWeights"));
        assert_eq!(message_type("segdoom/r/episode/a"), Some("segdoom.v1.EpisodeSummary"));
        assert_eq!(message_type("segdoom/r/capture/a"), Some("segdoom.v1.CaptureFrame"));
        assert_eq!(message_type("segdoom/r/stats/a"), Some("segdoom.v1.ComponentStats"));
        assert_eq!(message_type("segdoom/r/weights/latest"), None);
        assert_eq!(message_type("segdoom/r/alive/actor/a"), None);
        assert_eq!(message_type("other/r/rollout/a"), None);
        assert_eq!(run_of("segdoom/r1/episode/a"), Some("r1"));
    }
}
