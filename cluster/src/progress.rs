//! Progress for logs: where no terminal shows a progress bar (a container's
//! `docker logs`, a redirected `segdoom train`), one plain line every so
//! often with what a bar would show, plus samples/s over the interval.

use std::time::{Duration, Instant};

/// How often a line is written.
pub const EVERY: Duration = Duration::from_secs(30);

/// One progress sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Sample {
    /// Environment steps trained on.
    pub steps: u64,
    /// Of `total` (0: unknown).
    pub total: u64,
    /// Updates done.
    pub updates: u64,
    /// The policy version published.
    pub version: u64,
    /// Mean return of the last 100 episodes.
    pub ep_rew_mean: Option<f64>,
    /// Mean frags of the last 100 episodes (ViZDoom runs).
    pub frags: Option<f64>,
}

/// Writes a line at most every `every`, with samples/s since the last one.
#[derive(Debug)]
pub struct Lines {
    every: Duration,
    last: Option<(Instant, u64)>,
}

impl Lines {
    /// Lines every `every` (the first at the first sample).
    pub fn new(every: Duration) -> Self {
        Self { every, last: None }
    }

    /// Logs `s` when the interval has passed; returns whether it did.
    pub fn sample(&mut self, s: &Sample) -> bool {
        let now = Instant::now();
        let Some(line) = self.line(now, s) else { return false };
        tracing::info!(
            steps = s.steps,
            total_steps = s.total,
            updates = s.updates,
            version = s.version,
            samples_per_s = line.samples_per_s.map(|r| format!("{r:.0}")).unwrap_or_else(|| "-".into()),
            ep_rew_mean = s.ep_rew_mean.map_or("-".into(), |r| format!("{r:.2}")),
            frags = s.frags.map_or("-".into(), |f| format!("{f:.2}")),
            "progress"
        );
        true
    }

    /// The line due at `now`, if one is (`samples_per_s` from the last).
    fn line(&mut self, now: Instant, s: &Sample) -> Option<Line> {
        let samples_per_s = match self.last {
            Some((at, _)) if now.duration_since(at) < self.every => return None,
            Some((at, steps)) => {
                let secs = now.duration_since(at).as_secs_f64();
                (secs > 0.0).then(|| s.steps.saturating_sub(steps) as f64 / secs)
            }
            None => None,
        };
        self.last = Some((now, s.steps));
        Some(Line { samples_per_s })
    }
}

struct Line {
    samples_per_s: Option<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_per_interval_with_the_rate_between_them() {
        let mut lines = Lines::new(Duration::from_secs(30));
        let t0 = Instant::now();
        let at = |steps| Sample { steps, ..Sample::default() };
        let first = lines.line(t0, &at(100)).expect("the first sample makes a line");
        assert_eq!(first.samples_per_s, None);
        assert!(lines.line(t0 + Duration::from_secs(10), &at(400)).is_none(), "too soon");
        let next = lines.line(t0 + Duration::from_secs(30), &at(3100)).expect("due");
        assert_eq!(next.samples_per_s, Some(100.0));
    }
}
