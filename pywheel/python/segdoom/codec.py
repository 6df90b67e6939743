"""Class-id masks to and from segdoom's codecs.

A mask is a 2-D ``uint8`` array of class ids (13 classes, ids 0..12, at
144x256 in the thesis; any shape and up to 256 classes here). Codecs:
``segv1`` (the default: runs that differ from the row above), ``rle`` and
``rle4`` (the thesis' RLE and RLE-EX) and ``raw``.

Every decoder checks its input against the declared shape and class count:
a truncated, oversized or garbage buffer raises ``ValueError`` with the
codec's message, never crashes the interpreter. Batch functions release the
GIL while they work, so threads decode in parallel.

>>> import numpy as np, segdoom.codec as c
>>> mask = np.zeros((144, 256), np.uint8); mask[60:80, 100:140] = 11
>>> data = c.encode(mask)
>>> bool((c.decode(data, mask.shape) == mask).all())
True
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import Any

import numpy as np

from . import _native
from ._native import EncodedFrame

__all__ = [
    "IMAGE_CODECS",
    "MASK_CODECS",
    "THESIS_NUM_CLASSES",
    "EncodedFrame",
    "decode",
    "decode_batch",
    "decode_frame",
    "encode",
    "encode_batch",
    "encode_frame",
]

#: Mask codec names, in the order segdoom's benchmarks print them.
MASK_CODECS: tuple[str, ...] = tuple(_native.MASK_CODECS)
#: Image codec names (RGB frames of capture logs).
IMAGE_CODECS: tuple[str, ...] = tuple(_native.IMAGE_CODECS)
#: The thesis' class count (DESIGN.md section 5): ids 0..12.
THESIS_NUM_CLASSES: int = _native.THESIS_NUM_CLASSES


def _masks(masks: Any, ndim: int, what: str) -> np.ndarray:
    arr = np.asarray(masks)
    if arr.dtype != np.uint8:
        raise ValueError(
            f"{what} has dtype {arr.dtype}; masks are uint8 class ids "
            f"(use .astype(numpy.uint8) if every id is below 256)"
        )
    if arr.ndim != ndim:
        want = "(H, W)" if ndim == 2 else "(N, H, W)"
        raise ValueError(f"{what} has shape {arr.shape}; expected {want}")
    return np.ascontiguousarray(arr)


def _shape(shape: Sequence[int]) -> tuple[int, int]:
    try:
        h, w = (operator.index(v) for v in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be (height, width), got {shape!r}") from None
    if not (0 < h < 2**32 and 0 < w < 2**32):
        raise ValueError(f"shape {(h, w)} must be positive")
    return h, w


def encode(mask: np.ndarray, codec: str = "segv1", num_classes: int = THESIS_NUM_CLASSES) -> bytes:
    """Encodes a ``(H, W)`` uint8 mask; every id must be below ``num_classes``.

    Raises ``ValueError`` for a wrong dtype or shape, an unknown codec or an
    id out of range.
    """
    arr = _masks(mask, 2, "mask")
    return _native.encode(arr, arr.shape[0], arr.shape[1], codec, num_classes)


def decode(
    data: bytes | bytearray | memoryview | np.ndarray,
    shape: Sequence[int],
    codec: str = "segv1",
    num_classes: int = THESIS_NUM_CLASSES,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Decodes one mask of ``shape`` (height, width) into a new uint8 array
    (or into ``out``, a writable C-contiguous uint8 array of that size).

    Raises ``ValueError`` when ``data`` is not a valid encoding of such a mask.
    """
    h, w = _shape(shape)
    return _native.decode(data, h, w, codec, num_classes, out)


def encode_batch(masks: np.ndarray, codec: str = "segv1", num_classes: int = THESIS_NUM_CLASSES) -> list[bytes]:
    """Encodes an ``(N, H, W)`` uint8 stack of masks, one ``bytes`` each (GIL released)."""
    arr = _masks(masks, 3, "masks")
    n, h, w = arr.shape
    if n == 0:
        return []
    return _native.encode_batch(arr, n, h, w, codec, num_classes)


def decode_batch(
    datas: Sequence[bytes | bytearray | memoryview],
    shape: Sequence[int],
    codec: str = "segv1",
    num_classes: int = THESIS_NUM_CLASSES,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Decodes encoded masks of one ``shape`` into an ``(N, H, W)`` array (GIL
    released). The first bad frame raises ``ValueError`` naming its index."""
    h, w = _shape(shape)
    return _native.decode_batch(list(datas), h, w, codec, num_classes, out)


def encode_frame(array: np.ndarray, codec: str | None = None, num_classes: int = THESIS_NUM_CLASSES) -> EncodedFrame:
    """An ``EncodedFrame`` of a ``(H, W)`` mask (default codec ``segv1``) or an
    ``(H, W, C)`` uint8 image (default ``lz4``)."""
    arr = np.asarray(array)
    if arr.dtype != np.uint8:
        raise ValueError(f"array has dtype {arr.dtype}; frames are uint8")
    return EncodedFrame.encode(np.ascontiguousarray(arr), codec, num_classes)


def decode_frame(frame: EncodedFrame | bytes) -> np.ndarray:
    """Decodes an ``EncodedFrame`` (or its serialised protobuf) into
    ``(H, W)`` for masks or ``(H, W, C)`` for images."""
    if not isinstance(frame, EncodedFrame):
        frame = EncodedFrame.from_bytes(frame)
    return frame.decode()
