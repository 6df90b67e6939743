//! `segdoom codec record`: real frames of a deathmatch for the codec bench
//! (`segdoom bench codec`, in segdoom-bench).

use std::path::PathBuf;

use anyhow::{Context, bail};
use segdoom_actor::game::GameConfig;

/// `segdoom codec record` arguments.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// Output `.npz` (arrays `ss`: N x H x W class ids, `rgb`: N x H x W x 3).
    #[arg(long)]
    out: PathBuf,
    /// Agent steps to record.
    #[arg(long, default_value_t = 2000)]
    frames: usize,
    /// The game [default WAD: vizdoom's bundled multi_deathmatch.wad].
    #[command(flatten)]
    game: segdoom_bench::game_args::GameArgs,
    /// Seed of the recording agent and the engine.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// Records frames of a real deathmatch played by a seeded random agent.
pub fn record(args: RecordArgs) -> anyhow::Result<()> {
    // numpy's savez appends ".npz" to any other name, so the file would not be
    // where the user asked.
    if args.out.extension().is_none_or(|e| e != "npz") {
        bail!("--out {} must end in .npz", args.out.display());
    }
    let config = GameConfig { seed: Some(args.seed as u32), ..args.game.config(None) };
    let pb = segdoom_bench::bar(args.frames as u64, "recording");
    let rec =
        segdoom_actor::record::record_npz(config, args.frames, args.seed, &args.out, |i| pb.set_position(i as u64))
            .context("recording failed")?;
    pb.finish_and_clear();
    tracing::info!(
        frames = rec.frames,
        episodes = rec.episodes,
        steps_per_second = format!("{:.0}", rec.steps_per_second),
        out = %args.out.display(),
        "recorded"
    );
    Ok(())
}
