//! Generalised advantage estimation exactly as Stable-Baselines3's
//! `RolloutBuffer.compute_returns_and_advantage` (Schulman et al. 2016,
//! "High-Dimensional Continuous Control Using GAE", eq. 16), per stream of
//! one environment, so it never runs across two actors' or two envs' data.

/// One environment's consecutive steps.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Stream {
    /// Rewards, with truncations' bootstrap already added (see [`bootstrapped_reward`]).
    pub rewards: Vec<f32>,
    /// The behaviour policy's value of each step's observation.
    pub values: Vec<f32>,
    /// The episode ended after this step (terminated, truncated or cut off).
    pub dones: Vec<bool>,
    /// The value of the observation after the last step.
    pub last_value: f32,
}

/// SB3's treatment of a truncated episode (`collect_rollouts`): the reward
/// gains `gamma * V(final observation)` and the step then counts as done.
pub fn bootstrapped_reward(reward: f32, truncated: bool, bootstrap_value: f32, gamma: f32) -> f32 {
    if truncated { reward + gamma * bootstrap_value } else { reward }
}

/// `(advantages, returns)` of a stream; returns = advantages + values.
pub fn gae(stream: &Stream, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
    let n = stream.rewards.len();
    let mut adv = vec![0f32; n];
    let mut last = 0f32;
    for t in (0..n).rev() {
        let next_non_terminal = if stream.dones[t] { 0.0 } else { 1.0 };
        let next_value = if t + 1 < n { stream.values[t + 1] } else { stream.last_value };
        let delta = stream.rewards[t] + gamma * next_value * next_non_terminal - stream.values[t];
        last = delta + gamma * lambda * next_non_terminal * last;
        adv[t] = last;
    }
    let returns = adv.iter().zip(&stream.values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// SB3's `explained_variance`: 1 - Var[y - y_pred] / Var[y] (NaN when Var[y] = 0).
pub fn explained_variance(pred: &[f32], target: &[f32]) -> f64 {
    let var = |v: &mut dyn Iterator<Item = f64>| {
        let xs: Vec<f64> = v.collect();
        let n = xs.len().max(1) as f64;
        let mean = xs.iter().sum::<f64>() / n;
        xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n
    };
    let vy = var(&mut target.iter().map(|&y| f64::from(y)));
    if vy == 0.0 {
        return f64::NAN;
    }
    1.0 - var(&mut target.iter().zip(pred).map(|(&y, &p)| f64::from(y) - f64::from(p))) / vy
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    #[test]
    fn hand_computed_advantages() {
        // gamma 0.5, lambda 0.5; an episode ends after step 1.
        let s = Stream {
            rewards: vec![1.0, 2.0, 3.0],
            values: vec![0.5, 1.0, 2.0],
            dones: vec![false, true, false],
            last_value: 4.0,
        };
        let (adv, ret) = gae(&s, 0.5, 0.5);
        // t=2: delta = 3 + 0.5*4 - 2 = 3; A = 3.
        // t=1: done: delta = 2 - 1 = 1; A = 1 (nothing flows back across the end).
        // t=0: delta = 1 + 0.5*1.0 - 0.5 = 1; A = 1 + 0.25*1 = 1.25.
        assert!(close(&adv, &[1.25, 1.0, 3.0]), "{adv:?}");
        assert!(close(&ret, &[1.75, 2.0, 5.0]), "{ret:?}");
        // lambda = 1 gives discounted returns minus values on a finished episode.
        let s = Stream { rewards: vec![1.0, 1.0], values: vec![0.0, 0.0], dones: vec![false, true], last_value: 9.0 };
        let (_, ret) = gae(&s, 0.9, 1.0);
        assert!(close(&ret, &[1.9, 1.0]), "{ret:?}");
    }

    #[test]
    fn truncation_bootstraps_and_explained_variance() {
        assert_eq!(bootstrapped_reward(1.0, true, 2.0, 0.5), 2.0);
        assert_eq!(bootstrapped_reward(1.0, false, 2.0, 0.5), 1.0);
        assert_eq!(explained_variance(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]), 1.0);
        assert!((explained_variance(&[0.0, 0.0], &[1.0, 3.0]) - 0.0).abs() < 1e-12);
        assert!(explained_variance(&[1.0], &[1.0]).is_nan());
    }
}
