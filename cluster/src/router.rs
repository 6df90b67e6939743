//! `segdoom router`: a zenoh router in the segdoom binary, so one image
//! serves every role. It serves every run; `zenohd` works as well.

use segdoom_common::bus::{BusArgs, DEFAULT_ROUTER, Mode};
use segdoom_common::shutdown::Shutdown;

use crate::Result;

/// The router's bus: router mode, listening on [`DEFAULT_ROUTER`]
/// (loopback only; `tls/` with --tls) unless told, no multicast scouting
/// unless asked (roles name the router with `--connect`). A cluster passes
/// the address other hosts reach, e.g. `--listen tcp/0.0.0.0:7447`.
pub fn router_bus(bus: &BusArgs) -> BusArgs {
    let mut b = bus.clone();
    b.mode = Some(b.mode.unwrap_or(Mode::Router));
    if b.listen.is_empty() && b.zenoh_config.is_none() {
        let scheme = if b.tls.is_some() { "tls" } else { "tcp" };
        b.listen = vec![format!("{scheme}/{DEFAULT_ROUTER}")];
    }
    b.no_multicast_scouting = !b.multicast_scouting;
    b
}

/// Routes until `shutdown`.
pub async fn run(bus: &BusArgs, mut shutdown: Shutdown) -> Result<()> {
    let bus = router_bus(bus);
    let session = bus.open().await?;
    tracing::info!(listen = ?bus.listen, zid = %session.zid(), "router up");
    shutdown.wait().await;
    let _ = session.close().await;
    tracing::info!("router stopped");
    Ok(())
}

/// `segdoom router`: routes until Ctrl-C/SIGTERM (or, with
/// `stop_on_stdin_eof`, the end of standard input).
pub fn main(bus: &BusArgs, stop_on_stdin_eof: bool) -> Result<()> {
    crate::process::runtime()?.block_on(async {
        let (trigger, shutdown) = Shutdown::new();
        segdoom_common::shutdown::stop_signals(trigger, stop_on_stdin_eof);
        run(bus, shutdown).await
    })
}
