//! The game flags `codec record` and `bench actor` share.

use std::path::PathBuf;

use segdoom_actor::game::GameConfig;

/// Which deathmatch to play.
#[derive(Debug, Clone, clap::Args)]
pub struct GameArgs {
    /// WAD to play: a thesis map by name (map1, map1-alt-wall,
    /// map1-alt-all, map2, map3: in SEGDOOM_MAPS, else ../shared/maps/segdoom
    /// beside the checkout) or a path to a WAD file.
    #[arg(long, value_name = "NAME|PATH", value_parser = segdoom_common::maps::wad_file_arg)]
    pub wad: Option<PathBuf>,
    /// Map inside the WAD (MAP01 on every thesis map).
    #[arg(long, default_value = "MAP01", value_name = "LUMP")]
    pub map: String,
    /// ZCajun bots file [default: bots.cfg beside the WAD, if there is one].
    #[arg(long)]
    pub bots_cfg: Option<PathBuf>,
    /// Bots in the deathmatch.
    #[arg(long, default_value_t = 8)]
    pub bots: u32,
    /// Screen width and height, as in a run config's `[actor.env.game]`
    /// (e.g. 160x120, to match a policy trained at that size) [default:
    /// the thesis' 256x144].
    #[arg(long, value_name = "WxH", value_parser = parse_resolution)]
    pub resolution: Option<(u32, u32)>,
}

fn parse_resolution(s: &str) -> Result<(u32, u32), String> {
    let bad = || format!("{s:?}: use WIDTHxHEIGHT, e.g. 256x144");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let (w, h) = (w.trim().parse().map_err(|_| bad())?, h.trim().parse().map_err(|_| bad())?);
    if w == 0 || h == 0 {
        return Err(bad());
    }
    Ok((w, h))
}

impl GameArgs {
    /// The game, playing `fallback_wad` when no --wad was given (`None`:
    /// vizdoom's bundled multi_deathmatch.wad).
    pub fn config(&self, fallback_wad: Option<PathBuf>) -> GameConfig {
        let wad = self.wad.clone().or(fallback_wad);
        let bots_cfg = self.bots_cfg.clone().or_else(|| {
            let beside = wad.as_ref()?.parent()?.join("bots.cfg");
            beside.is_file().then_some(beside)
        });
        let defaults = GameConfig::default();
        let (width, height) = self.resolution.unwrap_or((defaults.width, defaults.height));
        GameConfig { wad, map: self.map.clone(), bots_cfg, bots: self.bots, width, height, ..defaults }
    }
}
