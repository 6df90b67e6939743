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
#[derive(Debug, Clone, Default, clap::Args)]
pub struct BusArgs {
    /// zenoh mode [default: peer, or what --zenoh-config says].
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// Endpoints to connect to, e.g. tcp/10.0.0.5:7447 (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// A zenoh JSON5 configuration file; the flags above override it.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Do not look for peers by multicast (use explicit --connect endpoints).
    #[arg(long)]
    pub no_multicast_scouting: bool,
    /// The largest message this session takes (zenoh drops larger ones as
    /// they arrive; its default is 1 GiB). Set by a role from its config,
    /// not a flag.
    #[arg(skip)]
    pub max_message_bytes: Option<usize>,
}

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
    /// Look for peers by multicast (default: on, zenoh's default). Any bus
    /// flag on the command line replaces this whole section.
    pub multicast_scouting: Option<bool>,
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
            no_multicast_scouting: section.multicast_scouting == Some(false),
            max_message_bytes: self.max_message_bytes,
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
        if self.no_multicast_scouting {
            out.push("--no-multicast-scouting".to_string());
        }
        out
    }

    /// Args for a peer on loopback that only talks to the given endpoints:
    /// what tests and `segdoom train` use.
    pub fn loopback(listen: Vec<String>, connect: Vec<String>) -> Self {
        Self {
            mode: Some(Mode::Peer),
            connect,
            listen,
            zenoh_config: None,
            no_multicast_scouting: true,
            max_message_bytes: None,
        }
    }

    /// The zenoh configuration these flags describe.
    pub fn zenoh_config(&self) -> Result<zenoh::Config> {
        let mut config = match &self.zenoh_config {
            Some(path) => {
                zenoh::Config::from_file(path).map_err(|e| Error::BusConfig(format!("{}: {e}", path.display())))?
            }
            None => zenoh::Config::default(),
        };
        let mut set = |key: &str, value: String| {
            config.insert_json5(key, &value).map_err(|e| Error::BusConfig(format!("{key} = {value}: {e}")))
        };
        if let Some(mode) = self.mode {
            set("mode", format!("\"{}\"", mode.as_str()))?;
        }
        let list = |v: &[String]| serde_json::to_string(v).unwrap_or_default();
        if !self.connect.is_empty() {
            set("connect/endpoints", list(&self.connect))?;
        }
        if !self.listen.is_empty() {
            set("listen/endpoints", list(&self.listen))?;
        }
        if self.no_multicast_scouting {
            set("scouting/multicast/enabled", "false".into())?;
        }
        if let Some(n) = self.max_message_bytes {
            set("transport/link/rx/max_message_size", n.to_string())?;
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
