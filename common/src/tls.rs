//! Mutual TLS and access control on the bus (`--tls DIR`).
//!
//! `segdoom certs` writes a CA and one certificate per role kind into a
//! directory; its common name is the role ([`Role::as_str`]). With `--tls`
//! every session shows its role's certificate and checks the peer's against
//! the CA, so a process without one cannot connect at all. Every role but
//! the router is then a client of the router, because zenoh's access control
//! runs in the router: [`access_control`] lets only the learner put on
//! `weights` or answer `weights/latest`, only actors put on `rollout/*`, and
//! only each kind hold its own liveliness tokens. Ids within a kind still
//! come from the key, as without TLS (actors' replicas share one
//! certificate).

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// Whose certificate a session shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    /// The router (its certificate names the hosts others reach it at).
    Router,
    /// The learner.
    Learner,
    /// Every actor replica.
    Actor,
    /// Segmentation services.
    Segmenter,
    /// Recorders.
    Recorder,
    /// Tools that watch a run (`status`, `replay`, tests): no key of the
    /// run's protocol is theirs to put.
    Observer,
}

impl Role {
    /// Every role `segdoom certs` makes a certificate for.
    pub const ALL: [Self; 6] =
        [Self::Router, Self::Learner, Self::Actor, Self::Segmenter, Self::Recorder, Self::Observer];

    /// The certificate's common name and file stem.
    pub const fn as_str(self) -> &'static str {
        match self {
            Self::Router => "router",
            Self::Learner => "learner",
            Self::Actor => "actor",
            Self::Segmenter => "segmenter",
            Self::Recorder => "recorder",
            Self::Observer => "observer",
        }
    }
}

/// The CA certificate every role trusts.
pub const CA_FILE: &str = "ca.pem";

/// `DIR/<role>.pem` and `DIR/<role>.key`.
pub fn role_files(dir: &Path, role: Role) -> (PathBuf, PathBuf) {
    (dir.join(format!("{}.pem", role.as_str())), dir.join(format!("{}.key", role.as_str())))
}

/// The zenoh settings (`key`, JSON5 value) for mutual TLS as `role` with the
/// files in `dir`; an error names a missing file and what makes it.
pub fn zenoh_settings(dir: &Path, role: Role) -> Result<Vec<(&'static str, String)>> {
    let (cert, key) = role_files(dir, role);
    let ca = dir.join(CA_FILE);
    for f in [&ca, &cert, &key] {
        if !f.is_file() {
            return Err(Error::BusConfig(format!(
                "--tls {}: no {} (make the files with `segdoom certs --out {} --hosts ...`)",
                dir.display(),
                f.display(),
                dir.display()
            )));
        }
    }
    let path = |p: &Path| {
        serde_json::to_string(&std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())).unwrap_or_default()
    };
    Ok(vec![
        ("transport/link/tls/root_ca_certificate", path(&ca)),
        ("transport/link/tls/listen_certificate", path(&cert)),
        ("transport/link/tls/listen_private_key", path(&key)),
        ("transport/link/tls/connect_certificate", path(&cert)),
        ("transport/link/tls/connect_private_key", path(&key)),
        ("transport/link/tls/enable_mtls", "true".into()),
        ("transport/link/tls/verify_name_on_connect", "true".into()),
    ])
}

/// The router's access control: every message is allowed but these, which
/// only their owner may send (a deny rule for every other role kind).
pub fn access_control() -> serde_json::Value {
    use Role::{Actor, Learner, Observer, Recorder, Segmenter};
    let others = |owner: Role| -> Vec<&'static str> {
        [Learner, Actor, Segmenter, Recorder, Observer].into_iter().filter(|r| *r != owner).map(Role::as_str).collect()
    };
    let rule = |id: &str, messages: &[&str], keys: &[&str]| serde_json::json!({ "id": id, "permission": "deny", "flows": ["ingress"], "messages": messages, "key_exprs": keys });
    serde_json::json!({
        "enabled": true,
        "default_permission": "allow",
        "rules": [
            // Publishing weights, serving them, and replies to a weights query.
            rule("learner-weights", &["put", "delete", "declare_queryable", "reply"], &["segdoom/*/weights", "segdoom/*/weights/**"]),
            rule("learner-token", &["liveliness_token"], &["segdoom/*/alive/learner/**"]),
            rule("actor-rollouts", &["put", "delete"], &["segdoom/*/rollout/**"]),
            rule("actor-token", &["liveliness_token"], &["segdoom/*/alive/actor/**"]),
        ],
        "subjects": Role::ALL.iter().filter(|r| **r != Role::Router).map(|r| serde_json::json!({
            "id": r.as_str(), "cert_common_names": [r.as_str()],
        })).collect::<Vec<_>>(),
        "policies": [
            { "id": "only-the-learner", "rules": ["learner-weights", "learner-token"], "subjects": others(Learner) },
            { "id": "only-actors", "rules": ["actor-rollouts", "actor-token"], "subjects": others(Actor) },
        ],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_files_say_how_to_make_them() {
        let err = zenoh_settings(Path::new("/nonexistent/certs"), Role::Actor).expect_err("no files");
        assert!(err.to_string().contains("segdoom certs --out /nonexistent/certs"), "{err}");
    }

    #[test]
    fn zenoh_takes_the_access_control_section() {
        let mut config = zenoh::Config::default();
        config.insert_json5("access_control", &access_control().to_string()).expect("zenoh parses the ACL");
        let acl = access_control();
        // Every policy names only subjects that exist, never the learner
        // for its own keys.
        let subjects: Vec<&str> =
            acl["subjects"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
        for p in acl["policies"].as_array().unwrap() {
            for s in p["subjects"].as_array().unwrap() {
                assert!(subjects.contains(&s.as_str().unwrap()));
            }
        }
        assert!(!acl["policies"][0]["subjects"].as_array().unwrap().contains(&"learner".into()));
        assert!(!acl["policies"][1]["subjects"].as_array().unwrap().contains(&"actor".into()));
    }
}
