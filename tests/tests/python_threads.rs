//! Embedded Python used from short-lived threads, then ViZDoom from others:
//! the pattern of test threads and env threads. Before pyhost kept one thread
//! state per thread, this crashed (SIGSEGV) in vizdoom's first numpy
//! conversion, because pybind11 had cached a thread state pyo3 had freed.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use pyo3::prelude::*;
use segdoom_actor::game::{DoomGame, GameConfig};

#[test]
fn vizdoom_survives_python_on_threads_that_exit() {
    for round in 0..3 {
        std::thread::spawn(|| {
            segdoom_pyhost::with_python(|py| {
                py.import("numpy")?.call_method1("zeros", (3,))?;
                Ok(())
            })
            .expect("numpy on a short-lived thread")
        })
        .join()
        .expect("numpy thread");
        std::thread::spawn(move || {
            let mut game = DoomGame::start(GameConfig { bots: 0, seed: Some(round), ..GameConfig::default() })
                .expect("start the bundled deathmatch");
            for _ in 0..5 {
                let obs = game.observe().expect("observe").expect("a state");
                assert_eq!(obs.rgb.len(), 144 * 256 * 3);
                game.step(9).expect("step");
            }
        })
        .join()
        .expect("game thread");
    }
}
