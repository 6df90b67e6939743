//! The bus flags every service shares, and opening a zenoh session from them.

use std::path::PathBuf;

use crate::{Error, Result};

/// zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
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
}

impl BusArgs {
    /// Args for a peer on loopback that only talks to the given endpoints:
    /// what tests and `segdoom train` use.
    pub fn loopback(listen: Vec<String>, connect: Vec<String>) -> Self {
        Self { mode: Some(Mode::Peer), connect, listen, zenoh_config: None, no_multicast_scouting: true }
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
        Ok(config)
    }

    /// Opens a session.
    pub async fn open(&self) -> Result<zenoh::Session> {
        let config = self.zenoh_config()?;
        zenoh::open(config).await.map_err(|e| Error::Open(e.to_string()))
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
