//! One environment of an actor, a ViZDoom deathmatch or a Gymnasium task,
//! behind one interface: observations ready for the policy and the wire,
//! rewards, episode ends and episode statistics.

use std::collections::BTreeMap;
use std::time::Instant;

use segdoom_codec::{ImageCodec, MaskShape, encode_image};
use segdoom_policy::{NetworkSpec, Representation};
use segdoom_proto::v1::GameVariables;
use serde::{Deserialize, Serialize};

use crate::game::{DoomGame, GameConfig};
use crate::gym::{GymConfig, GymEnv, GymObs, ObsKind};
use crate::obs::{FrameStack, assemble, capture_frames, channels, wire_frames};
use crate::reward::{RewardConfig, RewardShaper, Vars};
use crate::segment::{SegmentClient, SsSource};
use crate::{Error, Result, mask};
use segdoom_common::classes::{Confusion, status_bar_row};

/// Which environment an actor steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
// A config value, made once per environment: its size does not matter.
#[allow(clippy::large_enum_variant)]
pub enum EnvConfig {
    /// A ViZDoom deathmatch (the thesis game).
    Doom(DoomEnvConfig),
    /// `gymnasium.make(id)`.
    Gym(GymConfig),
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self::Doom(DoomEnvConfig::default())
    }
}

/// A deathmatch: the game, the reward and what the agent sees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DoomEnvConfig {
    /// What the policy sees: `rgb`, `ss`, `rgb_ss` or `ss_stack`.
    pub representation: Representation,
    /// k for `ss_stack` (thesis: 4).
    pub stack: u32,
    /// The game (thesis defaults).
    pub game: GameConfig,
    /// The reward (thesis defaults).
    pub reward: RewardConfig,
    /// Where SS masks come from: `ground_truth` (the labels buffer) or
    /// `model` (the segmentation service, `segdoom segmenter serve`; the
    /// episode summaries then carry the online mIoU against the ground truth).
    pub ss_source: SsSource,
    /// With `ss_source = "model"`: seconds to wait for a mask before asking
    /// again. After three tries the step fails, and like any failed step
    /// that restarts the engine and drops the episode (`max_restarts`).
    pub segment_timeout_s: f64,
    /// The service's client (set by the actor service, not from configs).
    #[serde(skip)]
    pub segmenter: Option<SegmentClient>,
    /// Also encode every observation's RGB frame and ground-truth mask for
    /// episode logs (set from the actor's `capture`, not from env configs).
    #[serde(skip)]
    pub capture: bool,
}

impl Default for DoomEnvConfig {
    fn default() -> Self {
        Self {
            representation: Representation::Ss,
            stack: 4,
            game: GameConfig::default(),
            reward: RewardConfig::default(),
            ss_source: SsSource::GroundTruth,
            segment_timeout_s: 5.0,
            segmenter: None,
            capture: false,
        }
    }
}

impl EnvConfig {
    /// The network this environment needs (a Gymnasium environment is made
    /// once to read its spaces).
    pub fn spec(&self) -> Result<NetworkSpec> {
        match self {
            Self::Doom(d) => Ok(doom_spec(d)),
            Self::Gym(g) => Ok(GymRunner::start(g, 0)?.spec()),
        }
    }

    /// Checks what can be checked before an environment starts.
    pub fn validate(&self) -> Result<()> {
        match self {
            Self::Doom(d) => {
                if d.representation == Representation::Vector {
                    return Err(Error::Config(
                        "a deathmatch has image observations: rgb, ss, rgb_ss or ss_stack".into(),
                    ));
                }
                if d.ss_source == SsSource::Model && d.representation == Representation::Rgb {
                    return Err(Error::Config(
                        "ss_source = \"model\" with representation = \"rgb\": RGB agents use no masks; choose ss, \
                         rgb_ss or ss_stack"
                            .into(),
                    ));
                }
                if !(d.segment_timeout_s > 0.0 && d.segment_timeout_s <= 600.0) {
                    return Err(Error::Config(format!(
                        "segment_timeout_s = {}: use a positive number of seconds up to 600",
                        d.segment_timeout_s
                    )));
                }
                if d.representation == Representation::SsStack && !(1..=16).contains(&d.stack) {
                    return Err(Error::Config(format!("stack = {}: use 1 to 16 masks (thesis: 4)", d.stack)));
                }
                d.game.validate()
            }
            Self::Gym(g) if g.id.is_empty() => Err(Error::Config("gym id is empty (e.g. CartPole-v1)".into())),
            Self::Gym(_) => Ok(()),
        }
    }
}

/// An observation, for the policy and for the wire (defined beside the
/// policy's forward pass, which reads its inputs).
pub use segdoom_inference::EnvObs;

/// What an episode did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeStats {
    /// Frags scored (FRAGCOUNT at the end minus at the start).
    pub frags: f64,
    /// Deaths.
    pub deaths: f64,
    /// Damage dealt (DAMAGECOUNT difference).
    pub damage: f64,
    /// Sum of the step rewards.
    pub total_reward: f64,
    /// Agent steps.
    pub length: u32,
    /// Wall-clock seconds from the first step to the end.
    pub seconds: f64,
    /// Steps spent with each SELECTED_WEAPON.
    pub weapon_steps: BTreeMap<u32, u32>,
    /// With served masks: their mIoU against the ground truth over the
    /// episode (rows above the status bar).
    pub online_miou: Option<f64>,
}

/// One step's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvStep {
    /// The step's reward.
    pub reward: f64,
    /// The episode reached a terminal state.
    pub terminated: bool,
    /// The episode was cut short: bootstrap from the value of `final_obs`
    /// (or, when that is `None`, of the observation acted on).
    pub truncated: bool,
    /// Game variables after the step (deathmatches).
    pub vars: Option<GameVariables>,
    /// The final observation of a truncated episode, when the environment has one.
    pub final_obs: Option<EnvObs>,
    /// Set when the step ended an episode.
    pub ended: Option<EpisodeStats>,
    /// The observation to act on next: after an episode end, the first of the next one.
    pub next: EnvObs,
}

/// Game variables for the wire.
pub fn wire_vars(v: &Vars, dead: bool) -> GameVariables {
    GameVariables {
        frags: v.frags as f32,
        deaths: v.deaths as f32,
        health: v.health as f32,
        armor: v.armor as f32,
        damage_count: v.damage_count as f32,
        selected_weapon: v.selected_weapon as f32,
        selected_weapon_ammo: v.selected_weapon_ammo as f32,
        position_x: v.x as f32,
        position_y: v.y as f32,
        angle: v.angle as f32,
        ammo: v.ammo.iter().map(|&a| a as f32).collect(),
        dead,
    }
}

/// A running environment.
pub enum Env {
    /// A deathmatch.
    Doom(Box<DoomEnv>),
    /// A Gymnasium task.
    Gym(Box<GymRunner>),
}

impl Env {
    /// Starts the environment of `config`; `seed` seeds its randomness.
    pub fn start(config: &EnvConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        Ok(match config {
            EnvConfig::Doom(d) => Self::Doom(Box::new(DoomEnv::start(d.clone(), seed)?)),
            EnvConfig::Gym(g) => Self::Gym(Box::new(GymRunner::start(g, seed)?)),
        })
    }

    /// The network this environment's observations and actions need.
    pub fn spec(&self) -> NetworkSpec {
        match self {
            Self::Doom(d) => d.spec(),
            Self::Gym(g) => g.spec(),
        }
    }

    /// The first observation of a new episode.
    pub fn reset(&mut self) -> Result<EnvObs> {
        match self {
            Self::Doom(d) => d.reset(),
            Self::Gym(g) => g.reset(),
        }
    }

    /// Plays `action`.
    pub fn step(&mut self, action: usize) -> Result<EnvStep> {
        match self {
            Self::Doom(d) => d.step(action),
            Self::Gym(g) => g.step(action),
        }
    }
}

fn doom_spec(d: &DoomEnvConfig) -> NetworkSpec {
    NetworkSpec::thesis(d.representation, d.stack).with_frame(d.game.height, d.game.width)
}

/// Statistics of the running episode.
#[derive(Debug, Clone)]
struct Tracker {
    start: Vars,
    started: Instant,
    stats: EpisodeStats,
}

impl Tracker {
    fn new(start: Vars) -> Self {
        Self { start, started: Instant::now(), stats: EpisodeStats::default() }
    }

    fn step(&mut self, reward: f64, vars: Option<&Vars>) {
        self.stats.total_reward += reward;
        self.stats.length += 1;
        if let Some(v) = vars {
            *self.stats.weapon_steps.entry(v.selected_weapon.max(0.0) as u32).or_default() += 1;
        }
    }

    fn finish(&mut self, end: Option<&Vars>) -> EpisodeStats {
        let mut s = std::mem::take(&mut self.stats);
        if let Some(end) = end {
            s.frags = end.frags - self.start.frags;
            s.deaths = end.deaths - self.start.deaths;
            s.damage = end.damage_count - self.start.damage_count;
        }
        s.seconds = self.started.elapsed().as_secs_f64();
        s
    }
}

/// A deathmatch with its reward, frame stack and episode statistics.
pub struct DoomEnv {
    game: DoomGame,
    config: DoomEnvConfig,
    shaper: RewardShaper,
    stack: FrameStack,
    mask: Vec<u8>,
    tracker: Tracker,
    /// The last observation, reused if ViZDoom shows no state mid-episode.
    last: EnvObs,
    /// The episode has had no steps yet (a reset need not start another).
    fresh: bool,
    /// With served masks: their confusion against the ground truth this episode.
    confusion: Option<Confusion>,
}

impl DoomEnv {
    /// Starts the engine.
    pub fn start(mut config: DoomEnvConfig, seed: u64) -> Result<Self> {
        // Each env gets its own engine seed unless the config fixes one.
        config.game.seed = config.game.seed.or(Some(seed as u32));
        let game = DoomGame::start(config.game.clone())?;
        let start = game.vars()?;
        let pixels = (config.game.width * config.game.height) as usize;
        let k = if config.representation == Representation::SsStack { config.stack as usize } else { 1 };
        Ok(Self {
            shaper: RewardShaper::new(config.reward.clone(), &start),
            tracker: Tracker::new(start),
            game,
            stack: FrameStack::new(k),
            mask: vec![0; pixels],
            last: EnvObs::default(),
            fresh: true,
            confusion: (config.ss_source == SsSource::Model).then(Confusion::default),
            config,
        })
    }

    /// The network for this game.
    pub fn spec(&self) -> NetworkSpec {
        doom_spec(&self.config)
    }

    /// The engine.
    pub fn game(&self) -> &DoomGame {
        &self.game
    }

    /// Observes the current state: builds the mask (or asks the service for
    /// one), pushes it (or restarts the stack), assembles the policy input and
    /// encodes the wire frames. `None` between episodes.
    fn observe(&mut self, reset_stack: bool) -> Result<Option<(EnvObs, Vars)>> {
        let Self { game, config, stack, mask, confusion, .. } = self;
        let (h, w) = (config.game.height, config.game.width);
        let served = config.segmenter.clone().filter(|_| config.ss_source == SsSource::Model);
        let Some(client) = served else {
            // Ground truth: everything on ViZDoom's buffers in place.
            let out = game.with_state(|s| {
                mask::build_mask(s.labels_buffer, w as usize, s.labels, mask);
                build_obs(config, stack, reset_stack, s.rgb, mask, mask, s.vars)
            })?;
            return out.transpose();
        };
        // The frame is copied out so no interpreter lock is held while the
        // service works: the actor's other environments step meanwhile.
        let state = game.with_state(|s| {
            mask::build_mask(s.labels_buffer, w as usize, s.labels, mask);
            (s.rgb.to_vec(), s.vars)
        })?;
        let Some((rgb, vars)) = state else { return Ok(None) };
        let predicted = client.segment(&rgb, h, w)?;
        if let Some(c) = confusion {
            let rows = status_bar_row(h as usize) * w as usize;
            c.add(&predicted[..rows], &mask[..rows]);
        }
        build_obs(config, stack, reset_stack, &rgb, &predicted, mask, vars).map(Some)
    }

    /// Observes, or falls back to the last observation and the slow
    /// variables when ViZDoom shows no state mid-episode.
    fn observe_or_last(&mut self, reset_stack: bool) -> Result<(EnvObs, Vars)> {
        match self.observe(reset_stack)? {
            Some((obs, vars)) => {
                self.last = obs.clone();
                Ok((obs, vars))
            }
            None => {
                tracing::debug!("ViZDoom showed no state mid-episode; repeating the last observation");
                Ok((self.last.clone(), self.game.vars()?))
            }
        }
    }

    /// The first observation of a new episode (the current one if it has not
    /// been played yet).
    pub fn reset(&mut self) -> Result<EnvObs> {
        if !self.fresh || self.game.is_episode_finished()? {
            self.game.new_episode()?;
        }
        self.fresh = true;
        if let Some(c) = &mut self.confusion {
            *c = Confusion::default();
        }
        let (obs, vars) = self.observe_or_last(true)?;
        self.shaper.new_episode(&vars);
        self.tracker = Tracker::new(vars);
        Ok(obs)
    }

    /// Plays `action` for `frame_skip` tics; respawns the agent when it died
    /// and starts the next episode when this one timed out.
    pub fn step(&mut self, action: usize) -> Result<EnvStep> {
        self.fresh = false;
        self.game.step(action)?;
        if self.game.is_episode_finished()? {
            // No state after the end: the variables come one by one.
            let vars = self.game.vars()?;
            let reward = self.shaper.step(&vars).total();
            self.tracker.step(reward, Some(&vars));
            let mut stats = self.tracker.finish(Some(&vars));
            stats.online_miou = self.confusion.as_ref().map(Confusion::miou).filter(|m| !m.is_nan());
            let (terminated, truncated) = self.shaper.config().end_flags(true);
            let next = self.reset()?;
            return Ok(EnvStep {
                reward,
                terminated,
                truncated,
                vars: Some(wire_vars(&vars, false)),
                final_obs: None,
                ended: Some(stats),
                next,
            });
        }
        if self.game.is_player_dead()? {
            // The reward sees the death; the respawn is a new baseline.
            let vars = self.game.vars()?;
            self.game.respawn_if_dead()?;
            let (next, after) = self.observe_or_last(false)?;
            let reward = self.shaper.step(&vars).total();
            self.shaper.respawned(&after);
            return Ok(self.live_step(reward, &vars, true, next));
        }
        let (next, vars) = self.observe_or_last(false)?;
        let reward = self.shaper.step(&vars).total();
        Ok(self.live_step(reward, &vars, false, next))
    }

    fn live_step(&mut self, reward: f64, vars: &Vars, dead: bool, next: EnvObs) -> EnvStep {
        self.tracker.step(reward, Some(vars));
        EnvStep {
            reward,
            terminated: false,
            truncated: false,
            vars: Some(wire_vars(vars, dead)),
            final_obs: None,
            ended: None,
            next,
        }
    }
}

/// The observation of one frame: `policy_mask` feeds the stack, the input
/// and the wire; captures keep the ground truth `truth_mask` (what
/// segmentation datasets need).
fn build_obs(
    config: &DoomEnvConfig,
    stack: &mut FrameStack,
    reset_stack: bool,
    rgb: &[u8],
    policy_mask: &[u8],
    truth_mask: &[u8],
    vars: Vars,
) -> Result<(EnvObs, Vars)> {
    let repr = config.representation;
    if reset_stack {
        stack.reset(policy_mask);
    } else {
        stack.push(policy_mask);
    }
    let mut input = vec![0u8; channels(repr, stack.depth()) * policy_mask.len()];
    assemble(repr, rgb, stack, &mut input)?;
    let (shape, classes) = (MaskShape::new(config.game.height, config.game.width), mask::CLASS_NAMES.len() as u32);
    let frames = wire_frames(repr, rgb, policy_mask, shape, classes)?;
    let (capture, capture_vars) = if config.capture {
        (capture_frames(rgb, truth_mask, shape, classes)?, Some(wire_vars(&vars, false)))
    } else {
        (Vec::new(), None)
    };
    Ok((EnvObs { input, vector: Vec::new(), frames, capture, capture_vars }, vars))
}

/// A Gymnasium environment with episode statistics.
pub struct GymRunner {
    env: GymEnv,
    seed: Option<u64>,
    tracker: Tracker,
}

impl GymRunner {
    /// Makes the environment.
    pub fn start(config: &GymConfig, seed: u64) -> Result<Self> {
        Ok(Self { env: GymEnv::from_config(config)?, seed: Some(seed), tracker: Tracker::new(Vars::default()) })
    }

    /// The network: SB3's MlpPolicy for vectors, the thesis CNN on RGB for images.
    pub fn spec(&self) -> NetworkSpec {
        let n = self.env.num_actions() as u32;
        match self.env.obs_kind() {
            ObsKind::Vector(d) => NetworkSpec::mlp(d as u32, n),
            ObsKind::Image { height, width } => {
                NetworkSpec { num_actions: n, ..NetworkSpec::thesis(Representation::Rgb, 1).with_frame(height, width) }
            }
        }
    }

    fn obs(&self, obs: GymObs) -> Result<EnvObs> {
        Ok(match obs {
            GymObs::Vector(vector) => EnvObs { vector, ..EnvObs::default() },
            GymObs::Image(rgb) => {
                let ObsKind::Image { height, width } = self.env.obs_kind() else {
                    return Err(Error::Config("an image from a vector environment".into()));
                };
                let mut input = vec![0u8; rgb.len()];
                assemble(Representation::Rgb, &rgb, &FrameStack::new(1), &mut input)?;
                let frames = vec![encode_image(ImageCodec::Lz4Planar, &rgb, height, width, 3)?];
                EnvObs { input, frames, ..EnvObs::default() }
            }
        })
    }

    /// Starts an episode (seeded the first time, as Gymnasium recommends).
    pub fn reset(&mut self) -> Result<EnvObs> {
        let first = self.env.reset(self.seed.take())?;
        self.tracker = Tracker::new(Vars::default());
        self.obs(first)
    }

    /// Plays `action`; at an episode end the next episode starts.
    pub fn step(&mut self, action: usize) -> Result<EnvStep> {
        let s = self.env.step(action)?;
        self.tracker.step(s.reward, None);
        if !(s.terminated || s.truncated) {
            return Ok(EnvStep {
                reward: s.reward,
                terminated: false,
                truncated: false,
                vars: None,
                final_obs: None,
                ended: None,
                next: self.obs(s.obs)?,
            });
        }
        let stats = self.tracker.finish(None);
        let final_obs = if s.truncated { Some(self.obs(s.obs)?) } else { None };
        Ok(EnvStep {
            reward: s.reward,
            terminated: s.terminated,
            truncated: s.truncated && !s.terminated,
            vars: None,
            final_obs,
            ended: Some(stats),
            next: self.reset()?,
        })
    }
}
