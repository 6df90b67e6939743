//! `segdoom import sb3 MODEL.zip --out RUN`: a Stable-Baselines3 PPO agent
//! with the thesis network as a segdoom run directory that `segdoom eval
//! --checkpoint RUN` plays (segdoom_cluster::import; the zip is read by
//! segdoom_learner::import, whose docs say how and why it is safe).

use std::path::PathBuf;

use segdoom_cluster::import::Sb3Job;
use segdoom_policy::Representation;

/// `segdoom import` jobs.
#[derive(Debug, clap::Subcommand)]
pub enum ImportCommand {
    /// Convert a Stable-Baselines3 PPO `.zip` with the thesis network (the
    /// thesis' published agents) into a run directory with a checkpoint and
    /// a config.toml, which `segdoom eval --checkpoint RUN` plays. Reads the
    /// weights with torch.load(weights_only=True): no pickled code runs.
    Sb3(Sb3Args),
}

/// The representations an SB3 agent of the thesis can have.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ReprArg {
    /// RGB frames (3 channels).
    Rgb,
    /// The SS mask (1 channel).
    Ss,
    /// RGB and the mask (4 channels).
    RgbSs,
    /// The last k masks (k channels; thesis: SS(4), 128-wide heads).
    SsStack,
}

/// `segdoom import sb3` arguments.
#[derive(Debug, clap::Args)]
pub struct Sb3Args {
    /// The SB3 model: the `.zip` that `PPO.save()` writes.
    #[arg(value_name = "MODEL.zip")]
    model: PathBuf,
    /// The run directory to create: `checkpoint/` and `config.toml`.
    #[arg(long, value_name = "RUN")]
    out: PathBuf,
    /// The input representation [default: from the first convolution's
    /// channels: 1 ss, 3 rgb, 4 rgb-ss with 64-wide heads or ss-stack (SS(4))
    /// with 128-wide ones, as the thesis built them].
    #[arg(long, value_enum)]
    representation: Option<ReprArg>,
    /// The run config written into RUN [default: the thesis preset of the
    /// representation: thesis-ss, thesis-rgb, thesis-rgb-ss or thesis-ss4,
    /// Map 1]; its environment must build the imported network.
    #[arg(long, conflicts_with = "config")]
    preset: Option<String>,
    /// A run config file instead of --preset.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// The thesis maps, for `maps:NAME` paths (as `segdoom eval`'s flag).
    #[arg(long, value_name = "DIR")]
    maps_dir: Option<PathBuf>,
    /// Replace a checkpoint already in RUN (all of checkpoint/, checkpoint.prev/
    /// and checkpoint.new/) and its config.toml.
    #[arg(long)]
    force: bool,
}

impl From<ReprArg> for Representation {
    fn from(r: ReprArg) -> Self {
        match r {
            ReprArg::Rgb => Self::Rgb,
            ReprArg::Ss => Self::Ss,
            ReprArg::RgbSs => Self::RgbSs,
            ReprArg::SsStack => Self::SsStack,
        }
    }
}

/// Runs `segdoom import ...`.
pub fn import(command: ImportCommand) -> anyhow::Result<()> {
    match command {
        ImportCommand::Sb3(a) => {
            let job = Sb3Job {
                model: a.model,
                out: a.out,
                representation: a.representation.map(Representation::from),
                preset: a.preset,
                config: a.config,
                maps_dir: a.maps_dir,
                force: a.force,
            };
            print!("{}", segdoom_cluster::import::sb3(&job)?);
        }
    }
    Ok(())
}
