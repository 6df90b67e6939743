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
        GameConfig { wad, map: self.map.clone(), bots_cfg, bots: self.bots, ..GameConfig::default() }
    }
}
