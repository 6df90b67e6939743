//! Frames of a real deathmatch into `.npz` (`ss`: N x H x W class ids,
//! `rgb`: N x H x W x 3), the layout the thesis' recordings and numpy users
//! use, for `segdoom codec bench`.

use std::path::Path;

use pyo3::prelude::*;
use pyo3::types::PyBytes;

use segdoom_policy::SplitMix64;

use crate::game::{DoomGame, GameConfig};
use crate::{Result, mask};

/// What a recording holds.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// Frames recorded.
    pub frames: usize,
    /// Episodes started.
    pub episodes: usize,
    /// Agent steps per second while recording (engine + mask building).
    pub steps_per_second: f64,
}

/// Plays `frames` agent steps with a random agent (seeded) and writes them.
/// `progress(i)` is called after each frame.
pub fn record_npz(
    config: GameConfig,
    frames: usize,
    seed: u64,
    out: &Path,
    mut progress: impl FnMut(usize),
) -> Result<Recording> {
    let (h, w) = (config.height as usize, config.width as usize);
    let mut game = DoomGame::start(config)?;
    let mut rng = SplitMix64(seed);
    let mut ss = vec![0u8; frames * h * w];
    let mut rgb = vec![0u8; frames * h * w * 3];
    let mut episodes = 1;
    let started = std::time::Instant::now();
    let mut i = 0;
    while i < frames {
        if game.is_episode_finished()? {
            game.new_episode()?;
            episodes += 1;
        }
        if game.respawn_if_dead()? {
            continue;
        }
        let (ss_out, rgb_out) = (&mut ss[i * h * w..(i + 1) * h * w], &mut rgb[i * h * w * 3..(i + 1) * h * w * 3]);
        let seen = game.with_state(|s| {
            mask::build_mask(s.labels_buffer, w, s.labels, ss_out);
            rgb_out.copy_from_slice(s.rgb);
        })?;
        if seen.is_none() {
            game.step(9)?;
            continue;
        }
        i += 1;
        progress(i);
        // Mostly moving forward, like a playing agent, so frames are varied.
        let action = if rng.next_u64().is_multiple_of(3) {
            (rng.next_u64() % 18) as usize
        } else {
            9 + (rng.next_u64() % 9) as usize
        };
        game.step(action)?;
    }
    let steps_per_second = frames as f64 / started.elapsed().as_secs_f64();
    drop(game);
    segdoom_pyhost::with_python(|py| {
        let np = py.import("numpy")?;
        let u8t = np.getattr("uint8")?;
        let ss =
            np.call_method1("frombuffer", (PyBytes::new(py, &ss), &u8t))?.call_method1("reshape", ((frames, h, w),))?;
        let rgb = np
            .call_method1("frombuffer", (PyBytes::new(py, &rgb), &u8t))?
            .call_method1("reshape", ((frames, h, w, 3),))?;
        let kwargs = pyo3::types::PyDict::new(py);
        kwargs.set_item("ss", ss)?;
        kwargs.set_item("rgb", rgb)?;
        np.call_method("savez", (out.to_string_lossy().as_ref(),), Some(&kwargs))?;
        Ok(())
    })?;
    Ok(Recording { frames, episodes, steps_per_second })
}
