"""segdoom.sb3.CompressedRolloutBuffer against SB3's RolloutBuffer: the same
stored SS rollout gives the same minibatches, and PPO trains to the same
weights."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.logger import Logger

from conftest import blocks_mask
from segdoom.sb3 import CompressedRolloutBuffer

# Small SS frames (1 x H x W class ids, as the thesis' 1 x 144 x 256) keep the
# CNN cheap; NatureCNN needs at least 36 x 36.
SHAPE = (1, 40, 64)
SPACE = gym.spaces.Box(0, 255, SHAPE, np.uint8)
ACTIONS = gym.spaces.Discrete(18)


def _rollout(n_steps, n_envs, seed=0):
    rng = np.random.default_rng(seed)
    return dict(
        obs=np.stack([[blocks_mask(rng, *SHAPE[1:])[None] for _ in range(n_envs)] for _ in range(n_steps)]),
        actions=rng.integers(0, 18, (n_steps, n_envs)),
        rewards=rng.normal(size=(n_steps, n_envs)).astype(np.float32),
        starts=(rng.random((n_steps, n_envs)) < 0.05).astype(np.float32),
        values=rng.normal(size=(n_steps, n_envs)).astype(np.float32),
        log_probs=-rng.random((n_steps, n_envs)).astype(np.float32),
        last_values=rng.normal(size=n_envs).astype(np.float32),
        dones=np.zeros(n_envs, bool),
    )


def _fill(buf, r):
    for t in range(len(r["obs"])):
        buf.add(r["obs"][t], r["actions"][t], r["rewards"][t], r["starts"][t],
                th.as_tensor(r["values"][t]), th.as_tensor(r["log_probs"][t]))
    buf.compute_returns_and_advantage(th.as_tensor(r["last_values"]), r["dones"])


def test_get_yields_the_same_minibatches():
    n_steps, n_envs = 48, 3
    r = _rollout(n_steps, n_envs)
    ref = RolloutBuffer(n_steps, SPACE, ACTIONS, "cpu", gae_lambda=0.95, gamma=0.99, n_envs=n_envs)
    ours = CompressedRolloutBuffer(n_steps, SPACE, ACTIONS, "cpu", gae_lambda=0.95, gamma=0.99, n_envs=n_envs,
                                   num_classes=13)
    _fill(ref, r)
    _fill(ours, r)
    np.testing.assert_array_equal(ours.decode_observations(), r["obs"])
    for batch in (32, None, 7):
        np.random.seed(5)
        a = list(ref.get(batch))
        np.random.seed(5)
        b = list(ours.get(batch))
        assert len(a) == len(b) > 0
        for x, y in zip(a, b):
            for name in x._fields:
                tx, ty = getattr(x, name), getattr(y, name)
                assert tx.dtype == ty.dtype and tx.shape == ty.shape, name
                assert th.equal(tx, ty), name
    # Memory: the observations are most of SB3's buffer, a sliver of ours.
    assert ours.nbytes() < ref.observations.nbytes / 5


class MaskEnv(gym.Env):
    """A seeded stream of SS-like masks; reward for action 0."""

    observation_space = SPACE
    action_space = ACTIONS

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return blocks_mask(self.np_random, *SHAPE[1:])[None], {}

    def step(self, action):
        self.t += 1
        obs = blocks_mask(self.np_random, *SHAPE[1:])[None]
        return obs, float(action == 0), self.t >= 20, False, {}


def _ppo(buffer_class, **kw):
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env(MaskEnv, n_envs=2, seed=3)
    return PPO("CnnPolicy", env, n_steps=32, batch_size=16, n_epochs=2, seed=11, device="cpu",
               rollout_buffer_class=buffer_class, **kw)


def test_ppo_trains_to_the_same_weights():
    """One PPO.train() on the same stored rollout, then a whole learn()."""
    r = _rollout(32, 2, seed=9)
    models = []
    for cls, kw in ((RolloutBuffer, {}), (CompressedRolloutBuffer, {"num_classes": 13})):
        th.manual_seed(0)
        m = _ppo(cls, rollout_buffer_kwargs=kw)
        m.set_logger(Logger(folder=None, output_formats=[]))  # configure(None) would make /tmp/SB3-*
        _fill(m.rollout_buffer, r)
        np.random.seed(1)
        th.manual_seed(1)
        m.train()
        models.append(m)
    a, b = (m.policy.state_dict() for m in models)
    init = _ppo(RolloutBuffer).policy.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert th.equal(a[k], b[k]), k
    assert any(not th.equal(a[k], init[k]) for k in a), "train() changed nothing: the test would prove nothing"

    learned = []
    for cls, kw in ((RolloutBuffer, {}), (CompressedRolloutBuffer, {"num_classes": 13})):
        m = _ppo(cls, rollout_buffer_kwargs=kw)
        m.set_logger(Logger(folder=None, output_formats=[]))
        m.learn(128)
        learned.append(m.policy.state_dict())
    for k in learned[0]:
        assert th.equal(learned[0][k], learned[1][k]), k


def test_rejects_what_it_cannot_store():
    with pytest.raises(ValueError, match="integer"):
        CompressedRolloutBuffer(8, gym.spaces.Box(-1, 1, (4,), np.float32), ACTIONS)
    buf = CompressedRolloutBuffer(8, SPACE, ACTIONS, "cpu", num_classes=13)
    with pytest.raises(ValueError, match="out of range"):
        buf.add(np.full((1, *SHAPE), 20, np.uint8), np.zeros(1), np.zeros(1), np.zeros(1),
                th.zeros(1), th.zeros(1))


def test_frame_stacks_round_trip():
    """SS(4)-like C x H x W observations (stored as one C*H x W mask each)."""
    space = gym.spaces.Box(0, 255, (4, 24, 32), np.uint8)
    rng = np.random.default_rng(2)
    buf = CompressedRolloutBuffer(6, space, ACTIONS, "cpu", n_envs=2, num_classes=13)
    obs = np.stack([[np.stack([blocks_mask(rng, 24, 32) for _ in range(4)]) for _ in range(2)] for _ in range(6)])
    for t in range(6):
        buf.add(obs[t], np.zeros(2), np.zeros(2), np.zeros(2), th.zeros(2), th.zeros(2))
    np.testing.assert_array_equal(buf.decode_observations(), obs)
    buf.compute_returns_and_advantage(th.zeros(2), np.zeros(2, bool))
    flat = obs.swapaxes(0, 1).reshape(12, 4, 24, 32)
    np.random.seed(0)
    perm = np.random.permutation(12)
    np.random.seed(0)
    (batch,) = list(buf.get())
    np.testing.assert_array_equal(batch.observations.numpy(), flat[perm])
