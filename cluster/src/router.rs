//! `segdoom router`: a zenoh router in the segdoom binary, so one image
//! serves every role. It serves every run; `zenohd` works as well.

use segdoom_common::bus::{BusArgs, Mode};
use segdoom_common::shutdown::Shutdown;

use crate::Result;

/// Where the router listens without `--listen`: loopback only; a cluster
/// passes the address other hosts reach (e.g. `tcp/0.0.0.0:7447`).
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// The router's bus: router mode, [`DEFAULT_LISTEN`] unless told, no
/// multicast scouting (roles name the router with `--connect`).
pub fn router_bus(bus: &BusArgs) -> BusArgs {
    let mut b = bus.clone();
    b.mode = Some(b.mode.unwrap_or(Mode::Router));
    if b.listen.is_empty() && b.zenoh_config.is_none() {
        b.listen = vec![DEFAULT_LISTEN.to_string()];
    }
    b.no_multicast_scouting = true;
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
