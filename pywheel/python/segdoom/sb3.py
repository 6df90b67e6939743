"""A Stable-Baselines3 rollout buffer that keeps SS observations compressed.

``CompressedRolloutBuffer`` is a drop-in ``RolloutBuffer`` for on-policy
algorithms::

    from stable_baselines3 import PPO
    from segdoom.sb3 import CompressedRolloutBuffer
    model = PPO("CnnPolicy", env, rollout_buffer_class=CompressedRolloutBuffer,
                rollout_buffer_kwargs=dict(num_classes=13))

Each observation is encoded with ``segv1`` as it is added (about 0.2 % of
the RGB bytes on thesis Map 1 frames, README "What works today") and each
minibatch is decoded in one Rust call. Everything else (GAE, the shuffling,
the minibatch order, the dtypes) is SB3's, so with the same seed ``get()``
yields the same minibatches as SB3's ``RolloutBuffer`` and training gives the
same weights.

Observations must be integer class ids: a ``Box`` of integer dtype (uint8 in
practice; the thesis' SS input is ``1 x 144 x 256`` uint8 ids 0..12, scaled
/255 by the policy as images are). Channel-first stacks (``C x H x W``, e.g.
SS(4)) are encoded as one ``C*H x W`` mask, still lossless.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import Any

import numpy as np

try:
    import torch as th
    from gymnasium import spaces
    from stable_baselines3.common.buffers import BaseBuffer, RolloutBuffer
    from stable_baselines3.common.type_aliases import RolloutBufferSamples
    from stable_baselines3.common.vec_env import VecNormalize
except ImportError as e:  # the codecs and logs need numpy only; this module needs SB3
    raise ImportError(f"segdoom.sb3 needs stable-baselines3 and torch ({e}): pip install 'segdoom[sb3]'") from e

from . import _native

__all__ = ["CompressedRolloutBuffer"]


class CompressedRolloutBuffer(RolloutBuffer):
    """SB3's ``RolloutBuffer`` with observations stored as ``segv1`` masks.

    :param num_classes: class ids are ``0..num_classes-1``; by default the
        observation space's ``high + 1`` (capped at 256). Passing the real
        count (13 in the thesis) makes the codec reject ids out of range.
    :param codec: the mask codec (``segv1``; ``rle``, ``rle4``, ``raw`` for
        comparisons).

    The other parameters are ``RolloutBuffer``'s. ``observations`` is not an
    array here (the frames live in one compressed blob); use
    :meth:`decode_observations` to get them back.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        gae_lambda: float = 1,
        gamma: float = 0.99,
        n_envs: int = 1,
        num_classes: int | None = None,
        codec: str = "segv1",
    ):
        if not isinstance(observation_space, spaces.Box) or not np.issubdtype(observation_space.dtype, np.integer):
            raise ValueError(
                f"CompressedRolloutBuffer stores class-id masks: it needs a Box of integer dtype, "
                f"got {observation_space}; use SB3's RolloutBuffer for other observations"
            )
        if len(observation_space.shape) == 0:
            raise ValueError("CompressedRolloutBuffer needs observations of at least one dimension")
        if num_classes is None:
            num_classes = int(min(int(np.max(observation_space.high)) + 1, 256))
        if not 1 <= num_classes <= 256:
            raise ValueError(f"num_classes = {num_classes}: masks hold 1 to 256 classes")
        if codec not in _native.MASK_CODECS:
            raise ValueError(f"unknown mask codec {codec!r}: use one of {', '.join(_native.MASK_CODECS)}")
        self.num_classes = num_classes
        self.codec = codec
        shape = observation_space.shape
        # One mask per observation: all leading dims stacked into rows.
        self._mask_w = int(shape[-1])
        self._mask_h = int(np.prod(shape[:-1], dtype=np.int64)) if len(shape) > 1 else 1
        self._obs_dtype = observation_space.dtype
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs=n_envs)

    def reset(self) -> None:
        # SB3's RolloutBuffer.reset, less the observation array: that one
        # allocation is the buffer's whole size (16,384 x 1 x 144 x 256
        # bytes = 604 MB in the thesis setting).
        self.actions = np.zeros((self.buffer_size, self.n_envs, self.action_dim), dtype=self.action_space.dtype)
        self.rewards = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.returns = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.episode_starts = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.values = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.log_probs = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.advantages = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.observations = None  # type: ignore[assignment]
        # Encoded observations back to back, in add() order (step-major:
        # slot = step * n_envs + env), and each one's length.
        self._blob = bytearray()
        self._lengths = np.zeros((self.buffer_size, self.n_envs), dtype=np.int64)
        self._offsets: np.ndarray | None = None
        self._slot_of: np.ndarray | None = None
        self.generator_ready = False
        BaseBuffer.reset(self)

    def _encode(self, obs: Any) -> None:
        if isinstance(obs, th.Tensor):
            obs = obs.cpu().numpy()
        obs = np.asarray(obs)
        if obs.dtype != np.uint8:
            if not np.issubdtype(obs.dtype, np.integer):
                raise ValueError(
                    f"observations have dtype {obs.dtype}; CompressedRolloutBuffer stores integer class ids"
                )
            if obs.size and (obs.min() < 0 or obs.max() >= self.num_classes):
                raise ValueError(f"observation ids must be in 0..{self.num_classes - 1}")
            obs = obs.astype(np.uint8)
        obs = np.ascontiguousarray(obs.reshape(self.n_envs, self._mask_h, self._mask_w))
        blob, lengths = _native.encode_concat(
            obs, self.n_envs, self._mask_h, self._mask_w, self.codec, self.num_classes
        )
        self._blob += blob
        self._lengths[self.pos] = lengths

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        episode_start: np.ndarray,
        value: th.Tensor,
        log_prob: th.Tensor,
    ) -> None:
        """SB3's ``add``, with the observations encoded instead of copied."""
        if len(log_prob.shape) == 0:
            # Reshape 0-d tensor to avoid error
            log_prob = log_prob.reshape(-1, 1)
        action = action.reshape((self.n_envs, self.action_dim))
        self._encode(obs)
        self.actions[self.pos] = np.array(action)
        self.rewards[self.pos] = np.array(reward)
        self.episode_starts[self.pos] = np.array(episode_start)
        self.values[self.pos] = value.clone().cpu().numpy().flatten()
        self.log_probs[self.pos] = log_prob.clone().cpu().numpy()
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True

    def _prepare(self) -> None:
        # SB3 flattens (step, env) to env * buffer_size + step
        # (swap_and_flatten); the blob is in step-major add() order.
        offsets = np.zeros(self.buffer_size * self.n_envs + 1, dtype=np.int64)
        np.cumsum(self._lengths.reshape(-1), out=offsets[1:])
        self._offsets = offsets
        flat = np.arange(self.buffer_size * self.n_envs, dtype=np.int64)
        self._slot_of = (flat % self.buffer_size) * self.n_envs + flat // self.buffer_size

    def get(self, batch_size: int | None = None) -> Generator[RolloutBufferSamples, None, None]:
        """SB3's ``get``: the same permutation drawn from numpy's global RNG,
        the same minibatch order and sizes."""
        assert self.full, ""
        indices = np.random.permutation(self.buffer_size * self.n_envs)
        if not self.generator_ready:
            for tensor in ["actions", "values", "log_probs", "advantages", "returns"]:
                self.__dict__[tensor] = self.swap_and_flatten(self.__dict__[tensor])
            self._prepare()
            self.generator_ready = True
        if batch_size is None:
            batch_size = self.buffer_size * self.n_envs
        start_idx = 0
        while start_idx < self.buffer_size * self.n_envs:
            yield self._get_samples(indices[start_idx : start_idx + batch_size])
            start_idx += batch_size

    def _decode(self, flat_inds: np.ndarray) -> np.ndarray:
        if self._offsets is None or self._slot_of is None:
            self._prepare()
        assert self._offsets is not None and self._slot_of is not None
        slots = np.ascontiguousarray(self._slot_of[flat_inds], dtype=np.int64)
        masks = _native.decode_gather(
            self._blob, self._offsets, slots, self._mask_h, self._mask_w, self.codec, self.num_classes
        )
        obs = masks.reshape((len(slots), *self.obs_shape))
        return obs if obs.dtype == self._obs_dtype else obs.astype(self._obs_dtype)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> RolloutBufferSamples:
        obs = self._decode(batch_inds)
        data = (
            # Cast to float32 (backward compatible), as SB3 does
            self.actions[batch_inds].astype(np.float32, copy=False),
            self.values[batch_inds].flatten(),
            self.log_probs[batch_inds].flatten(),
            self.advantages[batch_inds].flatten(),
            self.returns[batch_inds].flatten(),
        )
        # obs is a fresh array: no copy needed to hand it to torch.
        return RolloutBufferSamples(self.to_torch(obs, copy=False), *tuple(map(self.to_torch, data)))

    def decode_observations(self) -> np.ndarray:
        """All stored observations as ``(buffer_size, n_envs, *obs_shape)``
        (what SB3's ``observations`` holds before ``get()``)."""
        flat = np.arange(self.buffer_size * self.n_envs, dtype=np.int64)
        # Decode in add() order: slot = step * n_envs + env.
        offsets = np.zeros(self.buffer_size * self.n_envs + 1, dtype=np.int64)
        np.cumsum(self._lengths.reshape(-1), out=offsets[1:])
        n = self.pos * self.n_envs if not self.full else self.buffer_size * self.n_envs
        masks = _native.decode_gather(
            self._blob, offsets, flat[:n], self._mask_h, self._mask_w, self.codec, self.num_classes
        )
        obs = np.zeros((self.buffer_size * self.n_envs, *self.obs_shape), dtype=self._obs_dtype)
        obs[:n] = masks.reshape((n, *self.obs_shape))
        return obs.reshape((self.buffer_size, self.n_envs, *self.obs_shape))

    def nbytes(self) -> int:
        """Bytes the buffer's storage holds (arrays and the compressed blob)."""
        arrays = [self.actions, self.rewards, self.returns, self.episode_starts, self.values, self.log_probs,
                  self.advantages, self._lengths]
        extra = [a for a in (self._offsets, self._slot_of) if a is not None]
        return len(self._blob) + sum(a.nbytes for a in arrays + extra)
