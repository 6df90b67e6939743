//! Training metrics: one CSV row and one TensorBoard event per update, under
//! SB3's names where SB3 has them (`rollout/ep_rew_mean`, `train/approx_kl`,
//! ...), plus frags, buffer bytes, policy lag and dropped samples.

use std::collections::VecDeque;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use segdoom_proto::v1::EpisodeSummary;
use serde::{Deserialize, Serialize};

use segdoom_torchkit::tb::EventWriter;

use crate::buffer::Memory;
use crate::update::UpdateStats;
use crate::{Error, Result};

/// What the learner reports after each update (and returns at the end).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Progress {
    /// Policy version now published.
    pub version: u64,
    /// Environment steps trained on.
    pub steps: u64,
    /// Updates done.
    pub updates: u64,
    /// Mean return of the last 100 episodes.
    pub ep_rew_mean: Option<f64>,
    /// Episodes seen.
    pub episodes: u64,
    /// Samples dropped (stale versions, sequence gaps, malformed chunks).
    pub dropped_samples: u64,
    /// Mean versions between the acting policy and the updated one, last update.
    pub policy_lag: f64,
    /// The last update's buffer memory.
    pub memory: Memory,
    /// The last update's stats.
    pub last_update: UpdateStats,
    /// Recurrent runs: the largest difference between an LSTM state the
    /// learner replayed and the one the wire carried for the same step, last
    /// update (`train/lstm_state_replay_error`; float rounding only).
    pub lstm_replay_error: Option<f64>,
}

/// Episodes' returns for `rollout/ep_rew_mean` (SB3 keeps the last 100).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeWindow {
    returns: VecDeque<f64>,
    lengths: VecDeque<f64>,
    frags: VecDeque<f64>,
    /// Episodes seen in all.
    pub seen: u64,
}

impl EpisodeWindow {
    /// An empty window after `seen` episodes.
    pub fn starting_at(seen: u64) -> Self {
        Self { seen, ..Self::default() }
    }

    /// Adds an episode.
    pub fn push(&mut self, e: &EpisodeSummary) {
        for (q, v) in [
            (&mut self.returns, f64::from(e.total_reward)),
            (&mut self.lengths, f64::from(e.length)),
            (&mut self.frags, f64::from(e.frags)),
        ] {
            q.push_back(v);
            if q.len() > 100 {
                q.pop_front();
            }
        }
        self.seen += 1;
    }

    fn mean(q: &VecDeque<f64>) -> Option<f64> {
        (!q.is_empty()).then(|| q.iter().sum::<f64>() / q.len() as f64)
    }

    /// The means over the window.
    pub fn means(&self) -> EpisodeMeans {
        EpisodeMeans {
            reward: Self::mean(&self.returns),
            length: Self::mean(&self.lengths),
            frags: Self::mean(&self.frags),
        }
    }
}

/// Means over the last 100 episodes.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EpisodeMeans {
    /// Mean return.
    pub reward: Option<f64>,
    /// Mean length.
    pub length: Option<f64>,
    /// Mean frags.
    pub frags: Option<f64>,
}

/// The metric columns, in CSV order.
pub const COLUMNS: [&str; 20] = [
    "time/total_timesteps",
    "time/fps",
    "time/iterations",
    "rollout/ep_rew_mean",
    "rollout/ep_len_mean",
    "rollout/frags_mean",
    "train/approx_kl",
    "train/clip_fraction",
    "train/entropy_loss",
    "train/value_loss",
    "train/policy_gradient_loss",
    "train/loss",
    "train/explained_variance",
    "train/learning_rate",
    "train/clip_range",
    "train/decode_fraction",
    "buffer/bytes",
    "buffer/raw_uint8_bytes",
    "buffer/sb3_float32_bytes",
    "train/dropped_samples",
];

/// The columns of an episode log (`episodes.csv`), one row per finished episode.
pub const EPISODE_COLUMNS: [&str; 12] = [
    "time/total_timesteps",
    "policy_version",
    "actor",
    "env",
    "episode",
    "frags",
    "deaths",
    "damage",
    "return",
    "length",
    "steps_per_second",
    "shotgun_share",
];

/// Share of an episode's steps with the shotgun selected (SELECTED_WEAPON 3,
/// DESIGN.md section 5).
pub fn shotgun_share(e: &EpisodeSummary) -> f32 {
    e.weapons.iter().filter(|w| w.weapon == 3).map(|w| w.share).sum()
}

/// One row per finished episode, as the actors summarised it; what plots of
/// frags over training (and `segdoom eval`'s baselines) are drawn from.
pub struct EpisodeCsv {
    path: std::path::PathBuf,
    out: BufWriter<File>,
}

impl EpisodeCsv {
    /// Opens `path` for appending, writing the header to a new file.
    pub fn append(path: &Path) -> Result<Self> {
        let fresh = !path.exists() || std::fs::metadata(path).is_ok_and(|m| m.len() == 0);
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path).map_err(io(path))?;
        let mut out = BufWriter::new(file);
        if fresh {
            writeln!(out, "{}", EPISODE_COLUMNS.join(",")).map_err(io(path))?;
            out.flush().map_err(io(path))?;
        }
        Ok(Self { path: path.to_path_buf(), out })
    }

    /// Appends one episode, seen when the learner stood at `steps`.
    pub fn record(&mut self, steps: u64, e: &EpisodeSummary) -> Result<()> {
        let shotgun = shotgun_share(e);
        // Actor ids are RunId-like (no commas), but a foreign one must not
        // break the columns.
        let actor = e.actor_id.replace([',', '\n', '\r'], "_");
        writeln!(
            self.out,
            "{steps},{},{actor},{},{},{},{},{},{},{},{},{}",
            e.policy_version,
            e.env_index,
            e.episode,
            e.frags,
            e.deaths,
            e.damage,
            e.total_reward,
            e.length,
            e.steps_per_second,
            shotgun
        )
        .and_then(|()| self.out.flush())
        .map_err(io(&self.path))
    }
}

/// CSV and TensorBoard writers of a run.
pub struct Metrics {
    csv: BufWriter<File>,
    tb: EventWriter,
    /// `run_dir/episodes.csv`.
    pub episodes: EpisodeCsv,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |e| Error::Metrics(format!("{}: {e}", path.display()))
}

impl Metrics {
    /// `run_dir/metrics.csv` (appended on resume) and `run_dir/tb/`.
    pub fn create(run_dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
        let path = run_dir.join("metrics.csv");
        let fresh = !path.exists();
        let file = std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(io(&path))?;
        let mut csv = BufWriter::new(file);
        if fresh {
            writeln!(csv, "{},train/policy_lag", COLUMNS.join(",")).map_err(io(&path))?;
            csv.flush().map_err(io(&path))?;
        }
        let tb_dir = run_dir.join("tb");
        let tb = EventWriter::create(&tb_dir).map_err(io(&tb_dir))?;
        let episodes = EpisodeCsv::append(&run_dir.join("episodes.csv"))?;
        Ok(Self { csv, tb, episodes })
    }

    /// Records one update.
    pub fn record(&mut self, p: &Progress, window: &EpisodeMeans, fps: f64) -> Result<()> {
        let u = &p.last_update;
        let m = &p.memory;
        let opt = |v: Option<f64>| v.unwrap_or(f64::NAN);
        let values: [f64; 20] = [
            p.steps as f64,
            fps,
            p.updates as f64,
            opt(p.ep_rew_mean),
            opt(window.length),
            opt(window.frags),
            u.mean.approx_kl,
            u.mean.clip_fraction,
            u.mean.entropy_loss,
            u.mean.value_loss,
            u.mean.policy_gradient_loss,
            u.mean.loss,
            u.explained_variance,
            u.learning_rate,
            u.clip_range,
            if u.seconds > 0.0 { u.decode_seconds / u.seconds } else { 0.0 },
            m.bytes as f64,
            m.raw_uint8_bytes as f64,
            m.sb3_float32_bytes as f64,
            p.dropped_samples as f64,
        ];
        let row: Vec<String> =
            values.iter().map(|v| if v.is_finite() { format!("{v}") } else { String::new() }).collect();
        writeln!(self.csv, "{},{}", row.join(","), p.policy_lag).map_err(|e| Error::Metrics(e.to_string()))?;
        self.csv.flush().map_err(|e| Error::Metrics(e.to_string()))?;
        let mut scalars: Vec<(&str, f64)> = COLUMNS.iter().copied().zip(values).collect();
        scalars.push(("train/policy_lag", p.policy_lag));
        if let Some(e) = p.lstm_replay_error {
            // TensorBoard only: the CSV's columns stay those of every run.
            scalars.push(("train/lstm_state_replay_error", e));
        }
        self.tb.scalars(p.steps as i64, &scalars).map_err(|e| Error::Metrics(e.to_string()))
    }
}
