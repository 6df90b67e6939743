//! The thesis' behaviour statistics, per episode, from capture frames: frags,
//! deaths, length, steps/s, shotgun vs pistol share (SELECTED_WEAPON 3 vs 2,
//! DESIGN.md section 5) and damage dealt.

use std::collections::BTreeMap;

use segdoom_proto::v1::CaptureFrame;
use serde::Serialize;

/// One episode's statistics.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeStats {
    /// The actor that played it.
    pub actor: String,
    /// Its environment in that actor.
    pub env: u32,
    /// The episode index in that environment.
    pub episode: u64,
    /// Frags gained.
    pub frags: f64,
    /// Deaths.
    pub deaths: f64,
    /// Damage dealt (HP).
    pub damage: f64,
    /// Sum of rewards.
    pub total_reward: f64,
    /// Agent steps.
    pub length: u32,
    /// Agent steps per second of wall time, from the frames' timestamps.
    pub steps_per_second: f64,
    /// Share of steps with the shotgun selected.
    pub shotgun_share: f64,
    /// Share of steps with the pistol selected.
    pub pistol_share: f64,
    /// Whether the log holds the episode's first and last frame.
    pub complete: bool,
}

/// Means over episodes.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Overall {
    /// Complete episodes counted.
    pub episodes: usize,
    /// Mean frags per episode.
    pub frags: f64,
    /// Mean deaths per episode.
    pub deaths: f64,
    /// Mean damage per episode.
    pub damage: f64,
    /// Mean episode length in steps.
    pub length: f64,
    /// Mean steps per second.
    pub steps_per_second: f64,
    /// Shotgun share over all steps.
    pub shotgun_share: f64,
    /// Pistol share over all steps.
    pub pistol_share: f64,
}

#[derive(Default)]
struct Acc {
    first: Option<CaptureFrame>,
    last: Option<CaptureFrame>,
    reward: f64,
    steps: u32,
    shotgun: u32,
    pistol: u32,
    started: bool,
    ended: bool,
}

/// The statistics of every episode captured in `logs`.
pub fn of_logs(logs: &[crate::read::LogFile]) -> crate::Result<Vec<EpisodeStats>> {
    let mut frames = Vec::new();
    for l in logs {
        for m in l.of_type("segdoom.v1.CaptureFrame") {
            frames.push(m.decode::<CaptureFrame>()?);
        }
    }
    Ok(episodes(frames))
}

/// Episodes in order of (actor, env, episode).
pub fn episodes(frames: impl IntoIterator<Item = CaptureFrame>) -> Vec<EpisodeStats> {
    let mut acc: BTreeMap<(String, u32, u64), Acc> = BTreeMap::new();
    for f in frames {
        let a = acc.entry((f.actor_id.clone(), f.env_index, f.episode)).or_default();
        a.reward += f64::from(f.reward);
        a.steps += 1;
        let weapon = f.game_variables.as_ref().map_or(0.0, |v| v.selected_weapon);
        if weapon == 3.0 {
            a.shotgun += 1;
        } else if weapon == 2.0 {
            a.pistol += 1;
        }
        a.started |= f.episode_start;
        a.ended |= f.episode_end;
        if a.first.is_none() {
            a.first = Some(f.clone());
        }
        a.last = Some(f);
    }
    acc.into_iter()
        .filter_map(|((actor, env, episode), a)| {
            let (first, last) = (a.first?, a.last?);
            let start = first.observation_variables.clone().unwrap_or_default();
            let end = last.game_variables.clone().unwrap_or_default();
            let seconds = last.timestamp_ns.saturating_sub(first.timestamp_ns) as f64 / 1e9;
            let n = f64::from(a.steps.max(1));
            Some(EpisodeStats {
                actor,
                env,
                episode,
                frags: f64::from(end.frags - start.frags),
                deaths: f64::from(end.deaths - start.deaths),
                damage: f64::from(end.damage_count - start.damage_count),
                total_reward: a.reward,
                length: a.steps,
                // Timestamps mark each step's end: n steps span n - 1 gaps.
                steps_per_second: if seconds > 0.0 { f64::from(a.steps.saturating_sub(1)) / seconds } else { 0.0 },
                shotgun_share: f64::from(a.shotgun) / n,
                pistol_share: f64::from(a.pistol) / n,
                complete: a.started && a.ended,
            })
        })
        .collect()
}

/// Means over the complete episodes.
pub fn overall(episodes: &[EpisodeStats]) -> Overall {
    let done: Vec<&EpisodeStats> = episodes.iter().filter(|e| e.complete).collect();
    if done.is_empty() {
        return Overall::default();
    }
    let n = done.len() as f64;
    let mean = |f: fn(&EpisodeStats) -> f64| done.iter().map(|e| f(e)).sum::<f64>() / n;
    let steps: f64 = done.iter().map(|e| f64::from(e.length)).sum();
    Overall {
        episodes: done.len(),
        frags: mean(|e| e.frags),
        deaths: mean(|e| e.deaths),
        damage: mean(|e| e.damage),
        length: mean(|e| f64::from(e.length)),
        steps_per_second: mean(|e| e.steps_per_second),
        shotgun_share: done.iter().map(|e| e.shotgun_share * f64::from(e.length)).sum::<f64>() / steps,
        pistol_share: done.iter().map(|e| e.pistol_share * f64::from(e.length)).sum::<f64>() / steps,
    }
}

#[cfg(test)]
mod tests {
    use segdoom_proto::v1::GameVariables;

    use super::*;

    fn frame(episode: u64, start: bool, end: bool, frags: f32, weapon: f32) -> CaptureFrame {
        CaptureFrame {
            actor_id: "a".into(),
            episode,
            episode_start: start,
            episode_end: end,
            reward: 0.5,
            game_variables: Some(GameVariables { frags, selected_weapon: weapon, ..GameVariables::default() }),
            observation_variables: Some(GameVariables { frags: frags - 1.0, ..GameVariables::default() }),
            ..CaptureFrame::default()
        }
    }

    #[test]
    fn episodes_count_from_the_first_frames_baseline() {
        let frames = vec![
            frame(0, true, false, 3.0, 2.0),
            frame(0, false, false, 4.0, 3.0),
            frame(0, false, true, 6.0, 3.0),
            frame(1, true, false, 1.0, 2.0),
        ];
        let e = episodes(frames);
        assert_eq!(e.len(), 2);
        assert_eq!((e[0].frags, e[0].length, e[0].total_reward, e[0].complete), (4.0, 3, 1.5, true));
        assert!((e[0].shotgun_share - 2.0 / 3.0).abs() < 1e-12 && (e[0].pistol_share - 1.0 / 3.0).abs() < 1e-12);
        assert!(!e[1].complete, "no last frame");
        let o = overall(&e);
        assert_eq!((o.episodes, o.frags), (1, 4.0));
    }
}
