"""Type stubs of segdoom._native, the Rust half of the package.

Every function raises ``ValueError`` on a bad buffer, shape, codec name or
class id, with the codec's message; batch functions release the GIL.
"""

from collections.abc import Iterator, Sequence
from os import PathLike
from pathlib import Path

import numpy as np
import numpy.typing as npt
from typing_extensions import Buffer  # collections.abc.Buffer is 3.12+

THESIS_NUM_CLASSES: int
MAX_FRAME_BYTES: int
MASK_CODECS: list[str]
IMAGE_CODECS: list[str]

_U8 = npt.NDArray[np.uint8]

def encode(mask: Buffer, height: int, width: int, codec: str = "segv1", num_classes: int = 13) -> bytes:
    """Encodes one C-contiguous mask of height*width uint8 class ids."""

def encode_batch(
    masks: Buffer, count: int, height: int, width: int, codec: str = "segv1", num_classes: int = 13
) -> list[bytes]:
    """Encodes count masks stored back to back; one bytes each."""

def encode_concat(
    masks: Buffer, count: int, height: int, width: int, codec: str = "segv1", num_classes: int = 13
) -> tuple[bytes, list[int]]:
    """Encodes count masks stored back to back into one bytes and each encoding's length."""

def decode(
    data: Buffer, height: int, width: int, codec: str = "segv1", num_classes: int = 13, out: _U8 | None = None
) -> _U8:
    """Decodes one mask into a new (height, width) array, or into out."""

def decode_batch(
    datas: Sequence[Buffer],
    height: int,
    width: int,
    codec: str = "segv1",
    num_classes: int = 13,
    out: _U8 | None = None,
) -> _U8:
    """Decodes masks of one shape into a new (N, height, width) array, or into out."""

def decode_gather(
    blob: Buffer,
    offsets: npt.NDArray[np.int64],
    slots: npt.NDArray[np.int64],
    height: int,
    width: int,
    codec: str = "segv1",
    num_classes: int = 13,
    out: _U8 | None = None,
) -> _U8:
    """Decodes blob[offsets[k]:offsets[k+1]] for each k in slots into (len(slots), height, width)."""

def decode_frames(frames: Sequence[EncodedFrame], out: _U8 | None = None) -> _U8:
    """Decodes frames of one shape into (N, *frames[0].shape)."""

class EncodedFrame:
    """segdoom.v1.EncodedFrame: a compressed mask (channels 1, num_classes > 0) or image."""

    def __init__(self, codec: str, height: int, width: int, channels: int, num_classes: int, data: Buffer) -> None: ...
    @staticmethod
    def encode(array: Buffer, codec: str | None = None, num_classes: int = 13) -> EncodedFrame:
        """A (H, W) mask (default segv1) or (H, W, C) image (default lz4) as a frame."""
    @staticmethod
    def from_bytes(data: Buffer) -> EncodedFrame:
        """Parses a serialised EncodedFrame and checks its header."""
    def to_bytes(self) -> bytes:
        """The serialised EncodedFrame."""
    def decode(self, out: _U8 | None = None) -> _U8:
        """(H, W) for masks, (H, W, C) interleaved for images."""
    @property
    def codec(self) -> str: ...
    @property
    def height(self) -> int: ...
    @property
    def width(self) -> int: ...
    @property
    def channels(self) -> int: ...
    @property
    def num_classes(self) -> int: ...
    @property
    def data(self) -> bytes: ...
    @property
    def is_mask(self) -> bool: ...
    @property
    def shape(self) -> tuple[int, ...]: ...
    def __eq__(self, other: object) -> bool: ...

class GameVariables:
    """segdoom.v1.GameVariables."""

    NAMES: list[str]
    frags: float
    deaths: float
    health: float
    armor: float
    damage_count: float
    selected_weapon: float
    selected_weapon_ammo: float
    position_x: float
    position_y: float
    angle: float
    ammo: list[float]
    dead: bool
    def values(self) -> list[float]:
        """The scalars in NAMES order (dead as 0.0/1.0)."""

class CaptureFrame:
    """segdoom.v1.CaptureFrame: one environment step as a capturing actor saw it."""

    actor_id: str
    run_id: str
    env_index: int
    episode: int
    step: int
    rgb: EncodedFrame | None
    ss: EncodedFrame | None
    action: int
    reward: float
    game_variables: GameVariables | None
    observation_variables: GameVariables | None
    episode_start: bool
    episode_end: bool
    timestamp_ns: int
    policy_version: int
    @staticmethod
    def from_bytes(data: Buffer) -> CaptureFrame: ...

class LogReader(Iterator[tuple[str, str, int, bytes]]):
    """Streams (topic, message_type, log_time_ns, data) of a segdoom MCAP log."""

    def __init__(self, path: str | PathLike[str]) -> None: ...
    def __iter__(self) -> LogReader: ...
    def __next__(self) -> tuple[str, str, int, bytes]: ...
    @property
    def truncated(self) -> str | None: ...
    @property
    def count(self) -> int: ...
    @property
    def path(self) -> Path: ...
