"""The baseline of `segdoom bench train`: SB3 PPO on the thesis SS game with
4 SubprocVecEnv ViZDoom envs, the way the thesis' original code trained.

Each env is the thesis game of raw_loop.py (Map 1, 8 bots, frame skip 4), its
observation the ground-truth SS mask built from the labels buffer in numpy
with the same class table as segdoom (1 x H x W uint8); the policy is the
thesis CNN (policy_torch.py) inside SB3's CnnPolicy (inputs /255). The reward
is frags gained (the shaped thesis reward costs a few arithmetic operations
per step, nothing next to rendering and the network). PPO: n_steps per env,
batch 32, 3 epochs, lr 1e-3, as the thesis-ss preset.

Prints one JSON line: {"steps", "seconds", "frames_per_second", "rollouts"}.
With --profile the run is under torch.profiler and the line also holds
where its time went: "kernel_seconds" (self CPU time of the convolution and
GEMM ops both sides run, as ppo_sb3.py's profile counts them), "op_seconds"
(every op), "collect_seconds" and "train_seconds" (SB3's two phases, wall),
"env_wait_seconds" (collect waiting on the env processes) and
"env_cpu_seconds" (those processes' own CPU). The profiler slows the run:
time it without --profile.
"""

import argparse
import json
import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import SubprocVecEnv
from torch import nn

here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, here)
sys.path.insert(0, os.path.join(here, "..", "checks"))
from raw_loop import ACTIONS, add_bots, game_arguments, make_game  # noqa: E402

# actor/src/mask.rs: class ids by object_name (2..11); 0 for anything else.
OBJECT_CLASSES = {n: i + 2 for i, n in enumerate(
    ["ItemFog", "TeleportFog", "BulletPuff", "Blood", "Clip", "ShellBox", "Shotgun",
     "Medikit", "DeadDoomPlayer", "DoomPlayer"])}
WALL, SELF = 1, 12


def build_mask(state, height):
    buf = state.labels_buffer
    lut = np.zeros(256, np.uint8)
    lut[1] = WALL
    labels = state.labels
    for i, lab in enumerate(labels):
        last_player = i + 1 == len(labels) and lab.object_name == "DoomPlayer"
        lut[lab.value] = SELF if last_player else OBJECT_CLASSES.get(lab.object_name, 0)
    mask = lut[buf]
    mask[height * 120 // 144:] = 0
    return mask[None]


class DoomSS(gym.Env):
    def __init__(self, args, seed):
        args = argparse.Namespace(**vars(args))
        args.seed = seed
        self.args = args
        self.game = make_game(args)
        self.height = 144
        self.observation_space = gym.spaces.Box(0, 255, (1, 144, 256), np.uint8)
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self.last = np.zeros((1, 144, 256), np.uint8)
        self.frags = 0.0

    def _obs(self):
        state = self.game.get_state()
        if state is not None:
            self.last = build_mask(state, self.height)
        return self.last

    def reset(self, seed=None, options=None):
        self.game.new_episode()
        add_bots(self.game, self.args.bots)
        self.frags = self.game.get_game_variable(__import__("vizdoom").GameVariable.FRAGCOUNT)
        return self._obs(), {}

    def step(self, action):
        self.game.make_action(ACTIONS[int(action)], 4)
        if self.game.is_episode_finished():
            return self.last, 0.0, False, True, {}
        if self.game.is_player_dead():
            self.game.respawn_player()
        frags = self.game.get_game_variable(__import__("vizdoom").GameVariable.FRAGCOUNT)
        reward, self.frags = frags - self.frags, frags
        return self._obs(), float(reward), False, False, {}


class Rollouts(BaseCallback):
    def __init__(self):
        super().__init__()
        self.rollouts = 0
        self.first_start = None

    def _on_rollout_start(self):
        if self.first_start is None:
            self.first_start = time.perf_counter()

    def _on_rollout_end(self):
        self.rollouts += 1

    def _on_step(self):
        return True


def main():
    from ppo_sb3 import ThesisExtractor

    p = game_arguments(argparse.ArgumentParser(description=__doc__))
    p.add_argument("--envs", type=int, default=4)
    p.add_argument("--n-steps", type=int, default=512)
    p.add_argument("--rollouts", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--spec", required=True, help="the network spec as segdoom writes it (JSON)")
    p.add_argument("--profile", action="store_true", help="under torch.profiler, with where the time went")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    spec = json.loads(args.spec)
    # From before the envs start, as segdoom train's wall clock is.
    started = time.perf_counter()
    env = SubprocVecEnv([lambda i=i: DoomSS(args, i) for i in range(args.envs)])
    w = spec["head_width"]
    kwargs = dict(net_arch=dict(pi=[w, w], vf=[w, w]), activation_fn=nn.Tanh,
                  features_extractor_class=ThesisExtractor, features_extractor_kwargs=dict(spec=spec))
    model = PPO("CnnPolicy", env, n_steps=args.n_steps, batch_size=32, n_epochs=3, learning_rate=1e-3,
                gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
                policy_kwargs=kwargs, device="cpu", seed=0, verbose=0)
    cb = Rollouts()
    total = args.envs * args.n_steps * args.rollouts
    out = {}
    if args.profile:
        out = profiled_learn(model, env, total, cb)
    else:
        model.learn(total_timesteps=total, callback=cb)
    seconds = time.perf_counter() - started
    env.close()
    out.update({"steps": model.num_timesteps, "seconds": seconds,
                "frames_per_second": model.num_timesteps / seconds, "rollouts": cb.rollouts})
    print(json.dumps(out))


def cpu_seconds(pid):
    """utime + stime of a process from /proc (USER_HZ 100), 0 if gone."""
    try:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / 100.0


def profiled_learn(model, env, total, cb):
    """model.learn under torch.profiler, timing SB3's phases and the waits on
    the env processes (wrapping the methods, not changing what they do)."""
    from ppo_sb3 import KERNELS
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    spent = {"collect_seconds": 0.0, "train_seconds": 0.0, "env_wait_seconds": 0.0}

    def timed(obj, name, key):
        inner = getattr(obj, name)

        def wrapper(*a, **kw):
            t = time.perf_counter()
            try:
                return inner(*a, **kw)
            finally:
                spent[key] += time.perf_counter() - t
        setattr(obj, name, wrapper)

    timed(model, "collect_rollouts", "collect_seconds")
    timed(model, "train", "train_seconds")
    timed(env, "step_wait", "env_wait_seconds")
    pids = [p.pid for p in env.processes]
    env_cpu0 = sum(cpu_seconds(p) for p in pids)
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        model.learn(total_timesteps=total, callback=cb)
    spent["env_cpu_seconds"] = sum(cpu_seconds(p) for p in pids) - env_cpu0
    kernels = {g: 0.0 for g in ("convolution", "gemm")}
    ops = 0.0
    for e in prof.key_averages():
        s = e.self_cpu_time_total / 1e6
        ops += s
        for g in kernels:
            if e.key in KERNELS[g]:
                kernels[g] += s
    spent.update({"kernel_seconds": kernels, "op_seconds": ops})
    return spent


if __name__ == "__main__":
    main()
