"""segdoom for Python: the mask codecs, episode logs and an SB3 rollout buffer.

The codecs are segdoom's own (the Rust ``segdoom-codec`` crate, not a Python
port): ``segv1`` masks decode here exactly as on the bus and in MCAP files.

- :mod:`segdoom.codec`: ``encode``/``decode`` class-id masks, batches (GIL
  released), and the ``EncodedFrame`` wire message.
- :mod:`segdoom.logs`: MCAP episode logs (``segdoom recorder``,
  ``segdoom eval --record``) read as per-episode numpy arrays.
- :mod:`segdoom.sb3`: ``CompressedRolloutBuffer`` for Stable-Baselines3's PPO
  (imports stable_baselines3 and torch, so it is not imported here).
"""

from . import codec, logs
from ._native import THESIS_NUM_CLASSES
from .codec import EncodedFrame, decode, decode_batch, encode, encode_batch

__all__ = [
    "THESIS_NUM_CLASSES",
    "EncodedFrame",
    "codec",
    "decode",
    "decode_batch",
    "encode",
    "encode_batch",
    "logs",
]
__version__ = "0.1.0"
