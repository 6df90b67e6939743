"""One PPO update by Stable-Baselines3, on a rollout and initial weights from segdoom.

Used by learner/tests/sb3_update.rs. It builds SB3's PPO with the same network
(the thesis CNN of policy_torch.py as a features extractor, or SB3's own
MlpPolicy for vectors), loads segdoom's initial weights, fills SB3's
RolloutBuffer with segdoom's rollout (observations already preprocessed),
lets SB3 compute GAE and run PPO.train(), and saves the updated weights and
SB3's advantages and returns for the Rust side to compare.

With "time": true (segdoom bench learner) it also takes "batch_size" and
"threads", and prints {"train_seconds": ...} for PPO.train() alone; with
"profile": true it prints where PPO.train() spends its time instead.

usage: ppo_sb3.py CASE.json
  {"weights", "rollout", "output", "n_envs", "n_steps", "hyper": {...}}
  rollout.safetensors: obs [n_steps, n_envs, ...], actions, rewards,
  episode_starts, values, log_probs [n_steps, n_envs]; last_values, dones [n_envs]
"""

import json
import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from stable_baselines3 import PPO
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

sys.path.insert(0, os.path.dirname(__file__))
from policy_torch import Extractor  # noqa: E402


class ThesisExtractor(BaseFeaturesExtractor):
    def __init__(self, observation_space, spec):
        super().__init__(observation_space, spec["features"])
        e = Extractor(spec)
        self.cnn = e.cnn
        self.linear = e.linear

    def forward(self, x):
        return self.linear(self.cnn(x))


class Still(gym.Env):
    """Only its spaces matter: the rollout comes from segdoom."""

    def __init__(self, obs_shape, n_actions):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, obs_shape, np.float32)
        self.action_space = gym.spaces.Discrete(n_actions)

    def reset(self, seed=None, options=None):
        return np.zeros(self.observation_space.shape, np.float32), {}

    def step(self, action):
        return np.zeros(self.observation_space.shape, np.float32), 0.0, False, False, {}


# The kernels both sides share (oneDNN convolutions, MKL GEMMs) by aten op
# name, forward and backward; everything else PPO.train() spends is outside
# them (Python, the other ops, the profiler's own cost).
KERNELS = {
    "convolution": ("aten::mkldnn_convolution", "aten::convolution_backward", "aten::_convolution",
                    "aten::mkldnn_convolution_backward"),
    "gemm": ("aten::addmm", "aten::mm", "aten::bmm", "aten::matmul"),
    # torch.nn.LSTM's own cell kernels (sb3-contrib's RecurrentPPO; their
    # matrix products are GEMM ops above). segdoom computes the cell from
    # GEMMs and pointwise ops, so this is work both sides do, in other kernels.
    "lstm": ("aten::lstm", "aten::mkldnn_rnn_layer", "aten::mkldnn_rnn_layer_backward",
             "aten::_thnn_fused_lstm_cell", "aten::_thnn_fused_lstm_cell_backward_impl"),
}


def profile(model):
    """model.train() under torch.profiler: seconds per kernel group (self CPU
    time of the ops, every thread), the rest of the ops, and the wall time.
    The wall time under the profiler is longer than without it."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        started = time.perf_counter()
        model.train()
        wall = time.perf_counter() - started
    groups = {g: 0.0 for g in KERNELS}
    ops = 0.0
    for e in prof.key_averages():
        seconds = e.self_cpu_time_total / 1e6
        ops += seconds
        for g, names in KERNELS.items():
            if e.key in names:
                groups[g] += seconds
    return {"profiled_wall_seconds": wall, "op_seconds": ops, "kernel_seconds": groups}


def main():
    case = json.load(open(sys.argv[1]))
    with safe_open(case["weights"], "pt") as f:
        spec = json.loads(f.metadata()["segdoom.spec"])
    r = load_file(case["rollout"])
    n_envs, n_steps, h = case["n_envs"], case["n_steps"], case["hyper"]
    obs_shape = tuple(r["obs"].shape[2:])
    env = DummyVecEnv([lambda: Still(obs_shape, spec["num_actions"]) for _ in range(n_envs)])
    w = spec["head_width"]
    kwargs = dict(net_arch=dict(pi=[w, w], vf=[w, w]), activation_fn=nn.Tanh, ortho_init=False)
    if spec["representation"] == "vector":
        policy = "MlpPolicy"
    else:
        policy = "CnnPolicy"
        kwargs.update(features_extractor_class=ThesisExtractor, features_extractor_kwargs=dict(spec=spec),
                      normalize_images=False)
    if "threads" in case:
        torch.set_num_threads(case["threads"])
    batch_size = case.get("batch_size", n_steps * n_envs)
    model = PPO(policy, env, n_steps=n_steps, batch_size=batch_size, n_epochs=h["n_epochs"],
                learning_rate=h["learning_rate"], gamma=h["gamma"], gae_lambda=h["gae_lambda"],
                clip_range=h["clip_range"], clip_range_vf=h.get("clip_range_vf"), ent_coef=h["ent_coef"],
                vf_coef=h["vf_coef"], max_grad_norm=h["max_grad_norm"], policy_kwargs=kwargs, device="cpu", seed=0)
    ours = {k: v for k, v in load_file(case["weights"]).items() if not k.endswith("num_batches_tracked")}
    missing, unexpected = model.policy.load_state_dict(ours, strict=False)
    # SB3 also lists the shared extractor under pi_/vf_features_extractor.
    assert not unexpected, unexpected
    assert all(k.startswith(("pi_features_extractor", "vf_features_extractor")) or k.endswith("num_batches_tracked")
               for k in missing), missing
    buf = model.rollout_buffer
    buf.reset()
    for t in range(n_steps):
        buf.add(r["obs"][t].numpy(), r["actions"][t].numpy().reshape(n_envs, 1), r["rewards"][t].numpy(),
                r["episode_starts"][t].numpy(), r["values"][t].clone(), r["log_probs"][t].clone())
    buf.compute_returns_and_advantage(last_values=r["last_values"].clone(), dones=r["dones"].numpy())
    advantages, returns = buf.advantages.copy(), buf.returns.copy()
    # No outputs, and no folder: configure(None, ...) would create /tmp/SB3-<date>.
    model.set_logger(Logger(folder=None, output_formats=[]))
    if case.get("profile"):
        print(json.dumps(profile(model)))
        return
    started = time.perf_counter()
    model.train()
    if case.get("time"):
        print(json.dumps({"train_seconds": time.perf_counter() - started}))
        return
    state = {k: v.detach().clone().contiguous() for k, v in model.policy.state_dict().items()
             if k in ours}
    state["sb3.advantages"] = torch.from_numpy(advantages)
    state["sb3.returns"] = torch.from_numpy(returns)
    save_file(state, case["output"])


if __name__ == "__main__":
    main()
