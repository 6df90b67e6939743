"""Fixtures of the wheel's tests: the segdoom binary, the thesis maps, and a
real recording made by it (Rust-encoded frames, and the Rust decodes of them
that the recorder writes beside them for viewers)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _segdoom_bin() -> Path | None:
    candidates = [os.environ.get("SEGDOOM_BIN")]
    if os.environ.get("SEGDOOM_BIN_DIR"):
        candidates.append(os.path.join(os.environ["SEGDOOM_BIN_DIR"], "segdoom"))
    if os.environ.get("CARGO_TARGET_DIR"):
        candidates.append(os.path.join(os.environ["CARGO_TARGET_DIR"], "release", "segdoom"))
    candidates += [str(ROOT / "target" / "release" / "segdoom"), shutil.which("segdoom")]
    for c in candidates:
        if c and os.access(c, os.X_OK):
            return Path(c)
    return None


def _maps() -> Path | None:
    for c in (os.environ.get("SEGDOOM_MAPS"), str(ROOT.parent / "shared" / "maps" / "segdoom")):
        if c and (Path(c) / "bots_deathmatch_map1.wad").exists():
            return Path(c)
    return None


@pytest.fixture(scope="session")
def segdoom_bin() -> Path:
    b = _segdoom_bin()
    if b is None:
        pytest.skip("no segdoom binary (run scripts/setup, or set SEGDOOM_BIN)")
    return b


@pytest.fixture(scope="session")
def recording(tmp_path_factory: pytest.TempPathFactory, segdoom_bin: Path) -> Path:
    """Two short random-policy Map 1 episodes recorded by `segdoom eval
    --record` (SS representation, 2 envs, 140 tics = 35 steps each, as
    segdoom/tests/eplog.rs records them)."""
    maps = _maps()
    if maps is None:
        pytest.skip("no thesis maps (../shared/maps/segdoom or SEGDOOM_MAPS)")
    d = tmp_path_factory.mktemp("rec")
    config = d / "eval.toml"
    config.write_text(
        'run = "pywheel"\n[actor]\nenvs = 2\n[actor.env]\nkind = "doom"\nrepresentation = "ss"\n'
        f'[actor.env.game]\nwad = "{maps / "bots_deathmatch_map1.wad"}"\nbots_cfg = "{maps / "bots.cfg"}"\n'
        "episode_timeout = 140\n"
    )
    logs = d / "logs"
    out = subprocess.run(
        [str(segdoom_bin), "eval", "--config", str(config), "--random", "--episodes", "2", "--record", str(logs)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=d,  # ViZDoom leaves _vizdoom.ini in its working directory
        # An empty environment, as the binary is documented to run (and as
        # segdoom/tests run it).
        env={},
    )
    assert out.returncode == 0, out.stdout + out.stderr
    files = sorted(logs.glob("*.mcap"))
    assert files, f"no .mcap in {logs}: {out.stdout}{out.stderr}"
    return files[0]


def blocks_mask(rng: np.random.Generator, h: int, w: int, classes: int = 13) -> np.ndarray:
    """A mask of a few rectangles of class ids, as SS frames look (large
    regions, a status bar of class 0 at the bottom)."""
    m = np.zeros((h, w), np.uint8)
    m[: h // 2] = 0
    m[h // 2 :] = 1
    for _ in range(int(rng.integers(2, 8))):
        y, x = int(rng.integers(0, h)), int(rng.integers(0, w))
        m[y : y + int(rng.integers(1, h // 3 + 2)), x : x + int(rng.integers(1, w // 3 + 2))] = rng.integers(0, classes)
    m[h - h // 6 :] = 0
    return m
