"""segdoom episode logs (MCAP) as numpy arrays.

Files written by ``segdoom recorder`` or ``segdoom eval --record`` hold one
protobuf channel per bus key; capture channels carry ``CaptureFrame``
messages (RGB, ground-truth mask, action, reward, game variables per step).
This module streams a file chunk by chunk (memory follows one chunk plus the
episodes still open, never the whole file) and groups capture frames into
episodes, decoding their frames in Rust.

A file cut off by a crash reads as segdoom's Rust reader reads it: every
message of its complete chunks, then :attr:`LogFile.truncated` says why it
ended; episodes it cut off come back with ``complete=False``.

>>> from segdoom.logs import LogFile
>>> for ep in LogFile("runs/eval/episodes.mcap").episodes():  # doctest: +SKIP
...     print(ep.actor_id, ep.episode, ep.ss.shape, ep.rewards.sum())
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import _native
from ._native import CaptureFrame, EncodedFrame, GameVariables

__all__ = ["CAPTURE_TYPE", "CaptureFrame", "Episode", "GameVariables", "LogFile", "Message", "read_episodes"]

#: The message type of capture channels.
CAPTURE_TYPE = "segdoom.v1.CaptureFrame"


class Message(NamedTuple):
    """One message of a log, still encoded."""

    topic: str
    message_type: str
    log_time: int
    data: bytes


@dataclass
class Episode:
    """One episode of one environment, in step order.

    Arrays have the episode's length ``T`` first. ``rgb`` is ``(T, H, W, 3)``
    and ``ss`` ``(T, H, W)`` class ids, or ``None`` when the frames carried
    none (or they were not asked for). ``game_variables`` maps each name of
    :attr:`GameVariables.NAMES` to a ``(T,)`` float32 array (read after the
    action) and ``"ammo"`` to ``(T, 10)``; ``observation_variables`` the same
    when the frame was shown.
    """

    actor_id: str
    run_id: str
    env_index: int
    episode: int
    steps: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    timestamps_ns: np.ndarray
    policy_versions: np.ndarray
    game_variables: dict[str, np.ndarray]
    observation_variables: dict[str, np.ndarray]
    rgb: np.ndarray | None = None
    ss: np.ndarray | None = None
    #: False when the log ended (or the episode restarted) before its last step.
    complete: bool = True
    topic: str = ""
    frames: list[CaptureFrame] = field(default_factory=list, repr=False)

    def __len__(self) -> int:
        return len(self.steps)


def _variables(vs: list[GameVariables | None]) -> dict[str, np.ndarray]:
    names = list(GameVariables.NAMES)
    rows = np.full((len(vs), len(names)), np.nan, np.float32)
    width = max((len(v.ammo) for v in vs if v is not None), default=0)
    ammo = np.full((len(vs), width), np.nan, np.float32)
    for i, v in enumerate(vs):
        if v is not None:
            rows[i] = v.values()
            ammo[i, : len(v.ammo)] = v.ammo
    out = {name: rows[:, j].copy() for j, name in enumerate(names)}
    out["ammo"] = ammo
    return out


def _decode(frames: list[EncodedFrame | None]) -> np.ndarray | None:
    if not frames or any(f is None for f in frames):
        return None
    return _native.decode_frames(frames)


class LogFile:
    """An MCAP episode log, read lazily: each iteration streams the file again.

    Raises ``ValueError`` (naming the file) for a file that is not a segdoom
    log, ``OSError`` when it cannot be read.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = os.fspath(path)
        self.truncated: str | None = None
        # Open once now so a wrong path or a non-MCAP file fails here, not at
        # the first iteration.
        _native.LogReader(self.path)

    def messages(self) -> Iterator[Message]:
        """Every message in file order, up to the last complete chunk."""
        reader = _native.LogReader(self.path)
        for topic, message_type, log_time, data in reader:
            yield Message(topic, message_type, log_time, data)
        self.truncated = reader.truncated
        if reader.truncated is not None:
            warnings.warn(
                f"{self.path} ends early ({reader.truncated}): read up to its last complete chunk "
                f"({reader.count} messages)",
                stacklevel=2,
            )

    def capture_frames(self, topic: str | None = None) -> Iterator[CaptureFrame]:
        """The ``CaptureFrame`` messages (of one capture ``topic``, or all), parsed."""
        for m in self.messages():
            if m.message_type == CAPTURE_TYPE and (topic is None or m.topic == topic):
                yield CaptureFrame.from_bytes(m.data)

    def episodes(self, rgb: bool = True, ss: bool = True, keep_frames: bool = False) -> Iterator[Episode]:
        """Episodes as they end in the file (frames of several actors and
        environments interleave; each is grouped by actor, environment and
        episode number). ``rgb``/``ss`` say which frames to decode."""
        open_: dict[tuple[str, str, int, int], list[tuple[str, CaptureFrame]]] = {}
        for m in self.messages():
            if m.message_type != CAPTURE_TYPE:
                continue
            f = CaptureFrame.from_bytes(m.data)
            key = (f.run_id, f.actor_id, f.env_index, f.episode)
            if f.episode_start and key in open_:
                # The same episode number started again (an actor restart):
                # what was open can never end.
                yield self._episode(open_.pop(key), rgb, ss, keep_frames, complete=False)
            open_.setdefault(key, []).append((m.topic, f))
            if f.episode_end:
                yield self._episode(open_.pop(key), rgb, ss, keep_frames, complete=True)
        for frames in open_.values():
            yield self._episode(frames, rgb, ss, keep_frames, complete=False)

    @staticmethod
    def _episode(items: list[tuple[str, CaptureFrame]], rgb: bool, ss: bool, keep: bool, complete: bool) -> Episode:
        items.sort(key=lambda tf: tf[1].step)
        frames = [f for _, f in items]
        first = frames[0]
        return Episode(
            actor_id=first.actor_id,
            run_id=first.run_id,
            env_index=first.env_index,
            episode=first.episode,
            steps=np.array([f.step for f in frames], np.uint32),
            actions=np.array([f.action for f in frames], np.int64),
            rewards=np.array([f.reward for f in frames], np.float32),
            timestamps_ns=np.array([f.timestamp_ns for f in frames], np.uint64),
            policy_versions=np.array([f.policy_version for f in frames], np.uint64),
            game_variables=_variables([f.game_variables for f in frames]),
            observation_variables=_variables([f.observation_variables for f in frames]),
            rgb=_decode([f.rgb for f in frames]) if rgb else None,
            ss=_decode([f.ss for f in frames]) if ss else None,
            complete=complete,
            topic=items[0][0],
            frames=frames if keep else [],
        )


def read_episodes(path: str | os.PathLike[str], rgb: bool = True, ss: bool = True) -> list[Episode]:
    """All episodes of a log (see :meth:`LogFile.episodes`)."""
    return list(LogFile(path).episodes(rgb=rgb, ss=ss))
