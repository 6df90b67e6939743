//! The bus flags every service shares, and opening a zenoh session from them.

use std::path::PathBuf;

use crate::{Error, Result};

/// zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Talk directly to other peers (the single-machine default).
    Peer,
    /// Connect to a router (multi-host clusters).
    Client,
    /// Route for others.
    Router,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Self::Peer => "peer",
            Self::Client => "client",
            Self::Router => "router",
        }
    }
}

/// Bus flags, flattened into every service's arguments.
///
/// Secure by default: without flags a role is a peer that listens on
/// loopback only, scouts nothing by multicast and connects to the router at
/// [`DEFAULT_ROUTER`] on this host (`segdoom router`, or `segdoom train`'s
/// own). A cluster exposes its router alone (`segdoom router --listen
/// tcp/0.0.0.0:7447`), and the other roles `--connect` to it.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct BusArgs {
    /// zenoh mode [default: peer; client with --tls; or what --zenoh-config says].
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// Endpoints to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)
    /// [default: the router on this host, tcp/127.0.0.1:7447 (tls/ with --tls)].
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. tcp/0.0.0.0:7447 (repeatable) [default:
    /// loopback only: a free port for a peer, none for a client].
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// A zenoh JSON5 configuration file; the flags above override it.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Look for peers by UDP multicast on the local network (off by default).
    #[arg(long, conflicts_with = "no_multicast_scouting")]
    pub multicast_scouting: bool,
    /// Do not look for peers by multicast (the default; kept for old scripts).
    #[arg(long)]
    pub no_multicast_scouting: bool,
    /// Mutual TLS with the files `segdoom certs` wrote into DIR (`ca.pem` and
    /// this role's `<role>.pem`/`<role>.key`): every role is then a client
    /// of a router, which enforces access control (see the README).
    #[arg(long, value_name = "DIR")]
    pub tls: Option<PathBuf>,
    /// The largest message this session takes (zenoh drops larger ones as
    /// they arrive; its default is 1 GiB). Set by a role from its config,
    /// not a flag.
    #[arg(skip)]
    pub max_message_bytes: Option<usize>,
    /// Whose certificate this session shows with --tls ([`crate::tls::Role`]);
    /// set by the role, not a flag. Tools that only watch show `observer`.
    #[arg(skip)]
    pub role: Option<crate::tls::Role>,
}

/// The router's address on its own host, which roles connect to by default.
pub const DEFAULT_ROUTER: &str = "127.0.0.1:7447";

/// The `[bus]` section of a run config: how every role of the run reaches
/// the bus unless its flags say otherwise.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BusConfig {
    /// zenoh mode: `peer`, `client` (through a router: clusters) or `router`.
    pub mode: Option<Mode>,
    /// Endpoints to connect to, e.g. `["tcp/10.0.0.5:7447"]` (the router).
    pub connect: Vec<String>,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// A zenoh JSON5 configuration file (relative to the run config).
    pub zenoh_config: Option<PathBuf>,
    /// Look for peers by multicast (default: off). Any bus flag on the
    /// command line replaces this whole section.
    pub multicast_scouting: Option<bool>,
    /// Mutual TLS with the certificates in this directory (relative to the
    /// run config), as `--tls`.
    pub tls: Option<PathBuf>,
}

/// Every string in a zenoh endpoint list (a list, or one list per mode).
fn endpoints_in(v: &serde_json::Value) -> Vec<&str> {
    match v {
        serde_json::Value::String(s) => vec![s.as_str()],
        serde_json::Value::Array(a) => a.iter().flat_map(endpoints_in).collect(),
        serde_json::Value::Object(o) => o.values().flat_map(endpoints_in).collect(),
        _ => Vec::new(),
    }
}

/// A free TCP endpoint on loopback for a session of our own to listen on.
pub fn free_loopback_endpoint() -> Result<String> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map_err(|e| Error::BusConfig(format!("no free loopback port: {e}")))?
        .port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

impl BusArgs {
    /// True when no bus flag was given.
    pub fn is_empty(&self) -> bool {
        self.mode.is_none()
            && self.connect.is_empty()
            && self.listen.is_empty()
            && self.zenoh_config.is_none()
            && !self.no_multicast_scouting
            && !self.multicast_scouting
            && self.tls.is_none()
    }

    /// These flags, or a run config's `[bus]` when none is given: flags
    /// replace the section whole, so a process told where the bus is (as
    /// `segdoom train` tells its roles) never also listens where the
    /// section says.
    pub fn over(&self, section: &BusConfig) -> Self {
        if !self.is_empty() {
            return self.clone();
        }
        Self {
            mode: section.mode,
            connect: section.connect.clone(),
            listen: section.listen.clone(),
            zenoh_config: section.zenoh_config.clone(),
            multicast_scouting: section.multicast_scouting == Some(true),
            no_multicast_scouting: section.multicast_scouting == Some(false),
            tls: section.tls.clone(),
            max_message_bytes: self.max_message_bytes,
            role: self.role,
        }
    }

    /// The flags that give a child process this bus (what `segdoom train`
    /// passes to the roles it starts).
    pub fn to_flags(&self) -> Vec<String> {
        let mut out = Vec::new();
        if let Some(m) = self.mode {
            out.extend(["--mode".to_string(), m.as_str().to_string()]);
        }
        for c in &self.connect {
            out.extend(["--connect".to_string(), c.clone()]);
        }
        for l in &self.listen {
            out.extend(["--listen".to_string(), l.clone()]);
        }
        if let Some(z) = &self.zenoh_config {
            out.extend(["--zenoh-config".to_string(), z.display().to_string()]);
        }
        if self.multicast_scouting {
            out.push("--multicast-scouting".to_string());
        }
        if self.no_multicast_scouting {
            out.push("--no-multicast-scouting".to_string());
        }
        if let Some(dir) = &self.tls {
            out.extend(["--tls".to_string(), dir.display().to_string()]);
        }
        out
    }

    /// These flags, shown by `role` with --tls.
    pub fn as_role(&self, role: crate::tls::Role) -> Self {
        Self { role: Some(role), ..self.clone() }
    }

    /// The mode a session of these flags runs in, where the flags decide it
    /// (None: a --zenoh-config file's own).
    pub fn effective_mode(&self) -> Option<Mode> {
        match (self.mode, &self.tls, &self.zenoh_config) {
            (Some(m), _, _) => Some(m),
            // Access control runs in the router, so with TLS every other
            // role goes through one.
            (None, Some(_), _) => Some(Mode::Client),
            (None, None, Some(_)) => None,
            (None, None, None) => Some(Mode::Peer),
        }
    }

    /// Args for a peer on loopback that only talks to the given endpoints:
    /// what tests and `segdoom train` use.
    pub fn loopback(listen: Vec<String>, connect: Vec<String>) -> Self {
        Self {
            mode: Some(Mode::Peer),
            connect,
            listen,
            zenoh_config: None,
            multicast_scouting: false,
            no_multicast_scouting: true,
            tls: None,
            max_message_bytes: None,
            role: None,
        }
    }

    /// The zenoh configuration these flags describe. Where neither the flags
    /// nor a --zenoh-config file say otherwise, it is the secure default of
    /// [`BusArgs`]: loopback listeners, no multicast, the local router.
    pub fn zenoh_config(&self) -> Result<zenoh::Config> {
        let file = self.zenoh_config.is_some();
        let mut config = match &self.zenoh_config {
            Some(path) => {
                zenoh::Config::from_file(path).map_err(|e| Error::BusConfig(format!("{}: {e}", path.display())))?
            }
            None => zenoh::Config::default(),
        };
        let mut set = |key: &str, value: String| {
            config.insert_json5(key, &value).map_err(|e| Error::BusConfig(format!("{key} = {value}: {e}")))
        };
        let mode = self.effective_mode();
        if let Some(mode) = mode {
            set("mode", format!("\"{}\"", mode.as_str()))?;
        }
        let scheme = if self.tls.is_some() { "tls" } else { "tcp" };
        // A peer or client told neither where to listen nor where to connect
        // goes through the local router; one told only where to listen (as
        // tests are) is one that others connect to.
        let told = !self.connect.is_empty() || !self.listen.is_empty() || file;
        let connect = match (told, mode) {
            (true, _) => self.connect.clone(),
            (false, Some(Mode::Peer | Mode::Client)) => vec![format!("{scheme}/{DEFAULT_ROUTER}")],
            (false, _) => Vec::new(),
        };
        let listen = match (self.listen.is_empty(), file, mode) {
            (false, _, _) => self.listen.clone(),
            (true, false, Some(Mode::Peer)) => vec![format!("{scheme}/127.0.0.1:0")],
            (true, false, Some(Mode::Router)) => vec![format!("{scheme}/{DEFAULT_ROUTER}")],
            _ => Vec::new(),
        };
        if self.tls.is_some()
            && let Some(bad) = connect.iter().chain(&listen).find(|e| !e.starts_with("tls/"))
        {
            return Err(Error::BusConfig(format!(
                "with --tls every endpoint is tls/HOST:PORT, not {bad}: plain TCP would bypass the certificates"
            )));
        }
        if self.tls.is_some() && mode == Some(Mode::Peer) {
            return Err(Error::BusConfig(
                "--tls with --mode peer: peers would talk past the router's access control; use client (the \
                 default with --tls) or router"
                    .into(),
            ));
        }
        let list = |v: &[String]| serde_json::to_string(v).unwrap_or_default();
        // What a --zenoh-config file leaves at zenoh's own defaults (every
        // interface, multicast on) gets ours, as without a file.
        // (A file's missing keys read as a parsed empty file's, which is not
        // quite `Config::default()`.)
        let zenoh_default = zenoh::Config::from_json5("{}").unwrap_or_default();
        let unset =
            |config: &zenoh::Config, key: &str| file && config.get_json(key).ok() == zenoh_default.get_json(key).ok();
        let file_mode = match config.get_json("mode").unwrap_or_default().trim_matches('"') {
            "router" => Mode::Router,
            "client" => Mode::Client,
            _ => Mode::Peer,
        };
        let listen = if listen.is_empty() && unset(&config, "listen/endpoints") {
            match mode.or(Some(file_mode)) {
                Some(Mode::Peer) => vec![format!("{scheme}/127.0.0.1:0")],
                Some(Mode::Router) => vec![format!("{scheme}/{DEFAULT_ROUTER}")],
                _ => Vec::new(),
            }
        } else {
            listen
        };
        let multicast_unset = unset(&config, "scouting/multicast/enabled");
        let mut set = |key: &str, value: String| {
            config.insert_json5(key, &value).map_err(|e| Error::BusConfig(format!("{key} = {value}: {e}")))
        };
        if !connect.is_empty() || !file {
            set("connect/endpoints", list(&connect))?;
        }
        if !listen.is_empty() || !file {
            set("listen/endpoints", list(&listen))?;
        }
        if self.multicast_scouting {
            set("scouting/multicast/enabled", "true".into())?;
        } else if self.no_multicast_scouting || !file || multicast_unset {
            set("scouting/multicast/enabled", "false".into())?;
        }
        if let Some(n) = self.max_message_bytes {
            set("transport/link/rx/max_message_size", n.to_string())?;
        }
        if let Some(dir) = &self.tls {
            let role = if mode == Some(Mode::Router) {
                crate::tls::Role::Router
            } else {
                self.role.unwrap_or(crate::tls::Role::Observer)
            };
            for (key, value) in crate::tls::zenoh_settings(dir, role)? {
                set(key, value)?;
            }
            if mode == Some(Mode::Router) {
                set("access_control", crate::tls::access_control().to_string())?;
            }
            // A --zenoh-config file's endpoints too: one plain listener
            // would let anyone in without a certificate.
            for key in ["listen/endpoints", "connect/endpoints"] {
                let json: serde_json::Value =
                    config.get_json(key).ok().and_then(|j| serde_json::from_str(&j).ok()).unwrap_or_default();
                if let Some(bad) = endpoints_in(&json).into_iter().find(|e| !e.starts_with("tls/")) {
                    return Err(Error::BusConfig(format!(
                        "with --tls every endpoint is tls/HOST:PORT, not {bad} ({key}): plain TCP would bypass the \
                         certificates"
                    )));
                }
            }
        }
        Ok(config)
    }

    /// Opens a session.
    pub async fn open(&self) -> Result<zenoh::Session> {
        let config = self.zenoh_config()?;
        zenoh::open(config).await.map_err(|e| Error::Open(e.to_string()))
    }

    /// Opens a session, trying again every second for up to `patience` while
    /// it fails: a role started before its router waits for it instead of
    /// exiting (a client's first connection failing is fatal to zenoh).
    pub async fn open_patiently(&self, patience: std::time::Duration) -> Result<zenoh::Session> {
        let deadline = tokio::time::Instant::now() + patience;
        let mut said = false;
        loop {
            match self.open().await {
                Ok(s) => return Ok(s),
                Err(e @ Error::BusConfig(_)) => return Err(e),
                Err(e) if tokio::time::Instant::now() >= deadline => return Err(e),
                Err(e) => {
                    if !said {
                        tracing::warn!(connect = ?self.connect, "cannot reach the bus yet, trying again for {} s: {e}", patience.as_secs());
                        said = true;
                    }
                    tokio::time::sleep(std::time::Duration::from_secs(1)).await;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_endpoint_is_a_config_error() {
        let args = BusArgs { connect: vec!["not an endpoint".into()], ..BusArgs::default() };
        let err = args.zenoh_config().expect_err("bad endpoint");
        assert!(err.to_string().contains("connect/endpoints"), "{err}");
    }

    #[test]
    fn flags_win_over_the_run_config() {
        let section = BusConfig {
            mode: Some(Mode::Client),
            connect: vec!["tcp/10.0.0.5:7447".into()],
            multicast_scouting: Some(false),
            ..BusConfig::default()
        };
        // No flags: the section.
        let from_section = BusArgs::default().over(&section);
        assert_eq!(from_section.mode, Some(Mode::Client));
        assert!(from_section.no_multicast_scouting);
        assert_eq!(
            from_section.to_flags(),
            ["--mode", "client", "--connect", "tcp/10.0.0.5:7447", "--no-multicast-scouting"].map(String::from)
        );
        // Any flag: the flags alone.
        let flags = BusArgs { connect: vec!["tcp/127.0.0.1:1".into()], ..BusArgs::default() };
        let merged = flags.over(&section);
        assert_eq!((merged.mode, merged.no_multicast_scouting), (None, false));
        assert_eq!(merged.to_flags(), ["--connect", "tcp/127.0.0.1:1"].map(String::from));
    }

    fn get(config: &zenoh::Config, key: &str) -> String {
        config.get_json(key).unwrap().replace(' ', "")
    }

    #[test]
    fn the_defaults_are_loopback_only_without_multicast() {
        let peer = BusArgs::default().zenoh_config().unwrap();
        assert_eq!(get(&peer, "mode"), "\"peer\"");
        assert_eq!(get(&peer, "listen/endpoints"), "[\"tcp/127.0.0.1:0\"]");
        assert_eq!(get(&peer, "connect/endpoints"), "[\"tcp/127.0.0.1:7447\"]");
        assert_eq!(get(&peer, "scouting/multicast/enabled"), "false");
        // A client listens nowhere; a router on loopback; asked, multicast.
        let client = BusArgs { mode: Some(Mode::Client), ..BusArgs::default() }.zenoh_config().unwrap();
        assert_eq!(get(&client, "listen/endpoints"), "[]");
        let router = BusArgs { mode: Some(Mode::Router), ..BusArgs::default() }.zenoh_config().unwrap();
        assert_eq!(get(&router, "listen/endpoints"), "[\"tcp/127.0.0.1:7447\"]");
        assert_eq!(get(&router, "connect/endpoints"), "[]");
        let scouting = BusArgs { multicast_scouting: true, ..BusArgs::default() }.zenoh_config().unwrap();
        assert_eq!(get(&scouting, "scouting/multicast/enabled"), "true");
        // Told where to listen only: others connect to it.
        let listening = BusArgs::loopback(vec!["tcp/127.0.0.1:9".into()], vec![]).zenoh_config().unwrap();
        assert_eq!(get(&listening, "connect/endpoints"), "[]");
    }

    #[test]
    fn tls_makes_a_client_of_the_router_and_refuses_plain_tcp() {
        let dir = tempfile::tempdir().unwrap();
        for f in ["ca.pem", "actor.pem", "actor.key", "router.pem", "router.key"] {
            std::fs::write(dir.path().join(f), "x").unwrap();
        }
        let tls = BusArgs { tls: Some(dir.path().into()), role: Some(crate::tls::Role::Actor), ..BusArgs::default() };
        let c = tls.zenoh_config().unwrap();
        assert_eq!(get(&c, "mode"), "\"client\"");
        assert_eq!(get(&c, "connect/endpoints"), "[\"tls/127.0.0.1:7447\"]");
        assert!(get(&c, "transport/link/tls/connect_certificate").ends_with("actor.pem\""));
        assert_eq!(get(&c, "transport/link/tls/enable_mtls"), "true");
        let router = BusArgs { mode: Some(Mode::Router), ..tls.clone() }.zenoh_config().unwrap();
        assert!(get(&router, "transport/link/tls/listen_certificate").ends_with("router.pem\""));
        assert_eq!(get(&router, "access_control/enabled"), "true");
        let plain = BusArgs { connect: vec!["tcp/10.0.0.5:7447".into()], ..tls };
        let err = plain.zenoh_config().expect_err("tcp with --tls");
        assert!(err.to_string().contains("tls/HOST:PORT"), "{err}");
    }

    #[test]
    fn a_config_file_keeps_the_secure_defaults_it_does_not_change() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("z.json5");
        std::fs::write(&file, "{ mode: \"peer\" }").unwrap();
        let args = BusArgs { zenoh_config: Some(file.clone()), ..BusArgs::default() };
        let c = args.zenoh_config().unwrap();
        assert_eq!(get(&c, "listen/endpoints"), "[\"tcp/127.0.0.1:0\"]");
        assert_eq!(get(&c, "scouting/multicast/enabled"), "false");
        // With --tls, a plain listener in the file is refused, and so is peer mode.
        std::fs::write(&file, "{ listen: { endpoints: [\"tcp/0.0.0.0:7447\"] } }").unwrap();
        for f in ["ca.pem", "router.pem", "router.key"] {
            std::fs::write(dir.path().join(f), "x").unwrap();
        }
        let tls = BusArgs { mode: Some(Mode::Router), tls: Some(dir.path().into()), ..args };
        let err = tls.zenoh_config().expect_err("a tcp listener with --tls");
        assert!(err.to_string().contains("tcp/0.0.0.0:7447"), "{err}");
        let peer = BusArgs { mode: Some(Mode::Peer), zenoh_config: None, ..tls };
        assert!(peer.zenoh_config().expect_err("peer with --tls").to_string().contains("--mode peer"));
    }

    #[test]
    fn missing_config_file_names_it() {
        let args = BusArgs { zenoh_config: Some("/nonexistent/zenoh.json5".into()), ..BusArgs::default() };
        let err = args.zenoh_config().expect_err("missing file");
        assert!(err.to_string().contains("/nonexistent/zenoh.json5"), "{err}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn two_loopback_peers_exchange_a_sample() {
        let port = {
            let l = std::net::TcpListener::bind("127.0.0.1:0").expect("free port");
            l.local_addr().expect("addr").port()
        };
        let ep = format!("tcp/127.0.0.1:{port}");
        let a = BusArgs::loopback(vec![ep.clone()], vec![]).open().await.expect("open a");
        let b = BusArgs::loopback(vec![], vec![ep]).open().await.expect("open b");
        let sub = a.declare_subscriber("segdoom/test/ping").await.expect("subscriber");
        let got = tokio::time::timeout(std::time::Duration::from_secs(20), async {
            loop {
                b.put("segdoom/test/ping", "hello").await.expect("put");
                if let Ok(Ok(sample)) =
                    tokio::time::timeout(std::time::Duration::from_millis(200), sub.recv_async()).await
                {
                    return sample.payload().to_bytes().to_vec();
                }
            }
        })
        .await
        .expect("a sample within 20 s");
        assert_eq!(got, b"hello");
    }
}
