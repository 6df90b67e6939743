"""Stable-Baselines3 rollout buffers on the thesis SS setting: memory and PPO wall time.

Three buffers, one run, the same seeded PPO on the same frames:

- SB3's ``RolloutBuffer`` (uncompressed uint8 observations),
- sb3-extra-buffers' ``CompressedRolloutBuffer`` (the thesis author's
  library) with its best codec on these frames (the smallest; picked on a
  sample first, or ``--sb3x-method``),
- ``segdoom.sb3.CompressedRolloutBuffer`` (segv1, minibatches decoded in Rust).

The thesis SS setting (DESIGN.md section 5, "PPO"): observations 1 x 144 x
256 class ids (Box 0..255 uint8, scaled /255 as images), the thesis CNN,
4 envs x 4096 steps per rollout (16,384 samples), batch 32, 3 epochs, 18
actions. The frames are real Map 1 masks (``segdoom codec record``), so the
buffers compress what a real run stores.

Two measurements, each over the three buffers in one run:

1. The buffer alone at the full thesis size: 16,384 frames through
   ``add()``, GAE, then ``get(32)`` for 3 epochs (every minibatch decoded):
   its memory and its own time.
2. PPO wall time: a seeded ``PPO.learn()`` of one rollout and one
   ``train()`` with each buffer, the environment replaying the frames
   (``--ppo-steps`` per env: the thesis' 4096 take tens of minutes per
   buffer on a 2-core machine). The final weights must equal SB3's.

usage: sb3_buffers.py --frames frames.npz [--ppo-steps 512] [--repeat 1] [--json]
  frames.npz: ``segdoom codec record --wad map1 --frames 2000 --out frames.npz``
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "checks"))
from policy_torch import Extractor  # noqa: E402  (the thesis CNN, as ppo_sb3.py uses it)

from segdoom.sb3 import CompressedRolloutBuffer as SegdoomBuffer  # noqa: E402

with contextlib.redirect_stdout(io.StringIO()):  # it announces its codecs on stdout
    from sb3_extra_buffers.compressed import CompressedRolloutBuffer as ExtraBuffer
    from sb3_extra_buffers.compressed.compression_methods import COMPRESSION_METHOD_MAP


class ThesisExtractor(BaseFeaturesExtractor):
    def __init__(self, observation_space, spec):
        super().__init__(observation_space, spec["features"])
        e = Extractor(spec)
        self.cnn, self.linear = e.cnn, e.linear

    def forward(self, x):
        return self.linear(self.cnn(x))


class ReplayEnv(gym.Env):
    """Plays back recorded masks (each env from its own offset); a reward
    that depends on the action so PPO has something to learn."""

    def __init__(self, frames, offset):
        self.frames, self.offset = frames, offset
        h, w = frames.shape[1:]
        self.observation_space = gym.spaces.Box(0, 255, (1, h, w), np.uint8)
        self.action_space = gym.spaces.Discrete(18)

    def _obs(self):
        return self.frames[(self.offset + self.t) % len(self.frames)][None]

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        reward = float(action == self.t % 18)
        return self._obs(), reward, False, self.t >= 1050, {}  # ~a 150 s thesis episode at frame skip 4


def nbytes(buf) -> int:
    """Bytes the buffer holds: every array (object arrays with the objects
    they point to) and every bytes-like attribute."""
    total = 0
    for v in vars(buf).values():
        if isinstance(v, np.ndarray):
            total += v.nbytes
            if v.dtype == object:
                total += sum(sys.getsizeof(x) for x in v.ravel() if x is not None)
        elif isinstance(v, (bytes, bytearray)):
            total += sys.getsizeof(v)
    return total


def best_extra_method(frames, sample=256):
    """sb3-extra-buffers' smallest codec on these frames (its own compress())."""
    kw = dict(elem_type=np.uint8, runs_type=np.uint16)
    sizes = {}
    for name in ("rle", "gzip", "zstd", "lz4-frame", "lz4-block"):
        if name in COMPRESSION_METHOD_MAP:
            m = COMPRESSION_METHOD_MAP[name]
            sizes[name] = sum(len(m.compress(f.ravel(), **kw)) for f in frames[:sample])
    return min(sizes, key=sizes.get), sizes


def run(name, cls, kwargs, frames, args):
    spec = dict(representation="ss", height=frames.shape[1], width=frames.shape[2], features=128, stack=1)
    env = DummyVecEnv([lambda i=i: ReplayEnv(frames, i * len(frames) // args.n_envs) for i in range(args.n_envs)])
    model = PPO("CnnPolicy", env, n_steps=args.n_steps, batch_size=args.batch, n_epochs=args.epochs,
                learning_rate=1e-3, gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5,
                max_grad_norm=0.5, seed=0, device="cpu", rollout_buffer_class=cls, rollout_buffer_kwargs=kwargs,
                policy_kwargs=dict(features_extractor_class=ThesisExtractor, features_extractor_kwargs=dict(spec=spec),
                                   net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh,
                                   optimizer_kwargs=dict(eps=1e-5)))
    model.set_logger(Logger(folder=None, output_formats=[]))
    train_time = [0.0]
    train = model.train

    def timed_train():
        t = time.perf_counter()
        train()
        train_time[0] += time.perf_counter() - t

    model.train = timed_train
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.n_steps * args.n_envs)
    total = time.perf_counter() - t0
    buf = model.rollout_buffer
    obs = buf.observations
    obs_bytes = (obs.nbytes + (sum(sys.getsizeof(x) for x in obs.ravel()) if obs.dtype == object else 0)
                 if isinstance(obs, np.ndarray) else len(buf._blob) + buf._lengths.nbytes + buf._offsets.nbytes)
    weights = {k: v.clone() for k, v in model.policy.state_dict().items()}
    return dict(buffer=name, buffer_bytes=nbytes(buf), obs_bytes=obs_bytes, total_s=total, train_s=train_time[0],
                collect_s=total - train_time[0]), weights


def buffer_only(name, cls, kwargs, frames, args):
    """Fill, GAE, and 3 epochs of minibatches, at the thesis size."""
    space = gym.spaces.Box(0, 255, (1, *frames.shape[1:]), np.uint8)
    rng = np.random.default_rng(0)
    n, e = args.n_steps, args.n_envs
    t0 = time.perf_counter()
    buf = cls(n, space, gym.spaces.Discrete(18), "cpu", gae_lambda=0.95, gamma=0.99, n_envs=e, **kwargs)
    for t in range(n):
        obs = np.stack([frames[(t + i * len(frames) // e) % len(frames)][None] for i in range(e)])
        buf.add(obs, rng.integers(0, 18, (e, 1)), rng.random(e).astype(np.float32), np.zeros(e, np.float32),
                th.as_tensor(rng.random(e).astype(np.float32)), th.as_tensor(-rng.random(e).astype(np.float32)))
    buf.compute_returns_and_advantage(th.zeros(e), np.zeros(e, bool))
    t1 = time.perf_counter()
    mem = nbytes(buf)
    np.random.seed(0)
    checksum = 0
    for _ in range(args.epochs):
        for batch in buf.get(args.batch):
            checksum += int(batch.observations[:, 0, ::37, ::41].sum())
    t2 = time.perf_counter()
    return dict(buffer=name, buffer_bytes=mem, fill_s=t1 - t0, minibatches_s=t2 - t1, checksum=checksum)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", required=True, help="an .npz of `segdoom codec record` (array ss: N x H x W)")
    p.add_argument("--n-steps", type=int, default=4096, help="steps per env of the buffer-only measurement")
    p.add_argument("--ppo-steps", type=int, default=512, help="steps per env of the PPO measurement")
    p.add_argument("--n-envs", type=int, default=4)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--sb3x-method", help="sb3-extra-buffers codec [default: its smallest on these frames]")
    p.add_argument("--repeat", type=int, default=1, help="PPO runs per buffer, round robin; the fastest counts")
    p.add_argument("--skip-ppo", action="store_true")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    frames = np.ascontiguousarray(np.load(args.frames)["ss"], dtype=np.uint8)
    method, sizes = (args.sb3x_method, {}) if args.sb3x_method else best_extra_method(frames)
    buffers = [
        ("SB3 RolloutBuffer", RolloutBuffer, {}),
        (f"sb3-extra-buffers ({method})", ExtraBuffer, dict(compression_method=method)),
        ("segdoom segv1", SegdoomBuffer, dict(num_classes=13)),
    ]

    alone = [buffer_only(name, cls, kw, frames, args) for name, cls, kw in buffers]
    assert len({r["checksum"] for r in alone}) == 1, "the buffers yielded different minibatches"

    ppo = []
    if not args.skip_ppo:
        ppo_args = argparse.Namespace(**{**vars(args), "n_steps": args.ppo_steps})
        # Warm torch up (first-call allocations, thread pools) outside every timing.
        run("warmup", RolloutBuffer, {}, frames, argparse.Namespace(**{**vars(args), "n_steps": 32, "epochs": 1}))
        # Round robin, --repeat times, keeping each buffer's fastest run: on
        # a shared machine the minimum is the least disturbed measurement.
        best, weights = {}, {}
        for _ in range(args.repeat):
            for name, cls, kw in buffers:
                row, w = run(name, cls, kw, frames, ppo_args)
                if name not in best or row["total_s"] < best[name]["total_s"]:
                    best[name] = row
                weights[name] = w
        ppo = [best[name] for name, _, _ in buffers]
        weights = [weights[name] for name, _, _ in buffers]
        for r, w in zip(ppo, weights):
            r["time_vs_sb3"] = r["total_s"] / ppo[0]["total_s"]
            r["same_weights_as_sb3"] = all(th.equal(weights[0][k], v) for k, v in w.items())
    out = dict(setting=dict(obs=[1, *frames.shape[1:]], n_envs=args.n_envs, n_steps=args.n_steps,
                            ppo_steps=args.ppo_steps, repeat=args.repeat, batch=args.batch, epochs=args.epochs,
                            frames=len(frames), torch_threads=th.get_num_threads()),
               sb3x_sizes_on_sample=sizes, buffer_only=alone, ppo=ppo)
    if args.json:
        print(json.dumps(out))
        return
    s = out["setting"]
    print(f"thesis SS: obs 1x{s['obs'][1]}x{s['obs'][2]} uint8, {s['n_envs']} envs, batch {s['batch']}, "
          f"{s['epochs']} epochs; {s['frames']} recorded frames; {s['torch_threads']} torch threads")
    if sizes:
        print("sb3-extra-buffers codecs, bytes on a 256-frame sample: "
              + ", ".join(f"{k} {v}" for k, v in sorted(sizes.items(), key=lambda kv: kv[1])))
    print(f"\nbuffer alone, {s['n_envs']} x {s['n_steps']} = {s['n_envs'] * s['n_steps']} samples:")
    print("| buffer | memory | vs SB3 | fill (add + GAE) | 3 epochs of get() |")
    print("|---|---|---|---|---|")
    for r in alone:
        share = 100 * r["buffer_bytes"] / alone[0]["buffer_bytes"]
        print(f"| {r['buffer']} | {r['buffer_bytes'] / 2**20:.2f} MiB | {share:.2f} % | "
              f"{r['fill_s']:.2f} s | {r['minibatches_s']:.2f} s |")
    if ppo:
        print(f"\nPPO.learn(), one rollout of {s['n_envs']} x {s['ppo_steps']} and one train() "
              f"(fastest of {args.repeat}, round robin):")
        print("| buffer | wall (collect + train) | vs SB3 | same weights as SB3 |")
        print("|---|---|---|---|")
        for r in ppo:
            print(f"| {r['buffer']} | {r['total_s']:.1f} s ({r['collect_s']:.1f} + {r['train_s']:.1f}) | "
                  f"{100 * (r['time_vs_sb3'] - 1):+.1f} % | {'yes' if r['same_weights_as_sb3'] else 'NO'} |")


if __name__ == "__main__":
    main()
