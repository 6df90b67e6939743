//! Mutual TLS and access control on the bus (`--tls DIR`).
//!
//! `segdoom certs` writes a CA and one certificate per role kind into a
//! directory; its common name is the role ([`Role::as_str`]). With `--tls`
//! every session shows its role's certificate and checks the peer's against
//! the CA, so a process without one cannot connect at all. Every role but
//! the router is then a client of the router, because zenoh's access control
//! runs in the router: [`access_control`] denies by default and lets only
//! the learner put on `weights` or answer `weights/latest` and `act`, only actors put
//! on `rollout/*`, and only each kind hold its own liveliness tokens. Ids within a kind still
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

/// The router's access control. Everything is denied but what each role
/// kind does (zenoh matches an allow rule only when its key expression
/// includes the message's, so a wildcard put such as `segdoom/r/**` is
/// refused too, and a certificate of no known role gets nothing):
///
/// - every kind may subscribe, query, watch liveliness, and put and serve
///   its `stats`, `episode` and `capture` messages;
/// - only the learner puts `weights` and serves `weights/latest` and
///   `act` (central inference runs in its process); only
///   actors put `rollout/*`; only segmenters serve `segment`; each kind
///   holds only its own liveliness tokens;
/// - whatever the router lets in may go out to every certified role.
pub fn access_control() -> serde_json::Value {
    let rule = |id: String, flows: &[&str], messages: &[&str], keys: Vec<String>| serde_json::json!({ "id": id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys });
    let kinds: Vec<Role> = Role::ALL.into_iter().filter(|r| *r != Role::Router).collect();
    let mut rules = vec![
        rule("out".into(), &["egress"], &ALL_MESSAGES, vec!["segdoom/**".into()]),
        rule(
            "watch".into(),
            &["ingress"],
            &["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
            vec!["segdoom/**".into()],
        ),
        rule(
            "report".into(),
            &["ingress"],
            &["put", "declare_queryable", "reply"],
            ["stats", "episode", "capture"].iter().map(|k| format!("segdoom/*/{k}/*")).collect(),
        ),
    ];
    let mut policies = vec![serde_json::json!({
        "id": "every-role",
        "rules": ["out", "watch", "report"],
        "subjects": kinds.iter().map(|r| r.as_str()).collect::<Vec<_>>(),
    })];
    for kind in &kinds {
        let k = kind.as_str();
        let mut own = vec![format!("{k}-token")];
        rules.push(rule(
            format!("{k}-token"),
            &["ingress"],
            &["liveliness_token", "reply"],
            vec![format!("segdoom/*/alive/{k}/*")],
        ));
        let extra: Option<(&[&str], Vec<String>)> = match kind {
            Role::Learner => Some((
                &["put", "declare_queryable", "reply"],
                // segdoom/*/act: central inference runs in the learner's process.
                vec!["segdoom/*/weights".into(), "segdoom/*/weights/latest".into(), "segdoom/*/act".into()],
            )),
            Role::Actor => Some((&["put"], vec!["segdoom/*/rollout/*".into()])),
            Role::Segmenter => Some((&["declare_queryable", "reply"], vec!["segdoom/*/segment".into()])),
            _ => None,
        };
        if let Some((messages, keys)) = extra {
            rules.push(rule(format!("{k}-own"), &["ingress"], messages, keys));
            own.push(format!("{k}-own"));
        }
        policies.push(serde_json::json!({ "id": format!("only-{k}"), "rules": own, "subjects": [k] }));
    }
    serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": kinds.iter().map(|r| serde_json::json!({ "id": r.as_str(), "cert_common_names": [r.as_str()] })).collect::<Vec<_>>(),
        "policies": policies,
    })
}

/// Every message kind zenoh's access control filters.
const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
];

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
        // Every policy names only subjects that exist.
        let subjects: Vec<&str> =
            acl["subjects"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
        for p in acl["policies"].as_array().unwrap() {
            for s in p["subjects"].as_array().unwrap() {
                assert!(subjects.contains(&s.as_str().unwrap()));
            }
        }
        // Only the learner's own policy allows putting weights; only actors'
        // rollouts; and nothing is allowed to a certificate of no role.
        let rules = acl["rules"].as_array().unwrap();
        let allows = |subject: &str, key: &str| {
            acl["policies"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|p| p["subjects"].as_array().unwrap().contains(&subject.into()))
                .any(|p| {
                    p["rules"].as_array().unwrap().iter().any(|id| {
                        let rule = rules.iter().find(|x| x["id"] == *id).unwrap();
                        rule["flows"] == serde_json::json!(["ingress"])
                            && rule["messages"].as_array().unwrap().contains(&"put".into())
                            && rule["key_exprs"].as_array().unwrap().contains(&key.into())
                    })
                })
        };
        assert!(allows("learner", "segdoom/*/weights") && !allows("actor", "segdoom/*/weights"));
        assert!(allows("actor", "segdoom/*/rollout/*") && !allows("learner", "segdoom/*/rollout/*"));
        assert!(!allows("router", "segdoom/*/stats/*"));
        assert_eq!(acl["default_permission"], "deny");
    }
}
