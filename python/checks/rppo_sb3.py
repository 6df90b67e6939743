"""One recurrent PPO update by sb3-contrib's RecurrentPPO, on a rollout and initial weights from segdoom.

The recurrent counterpart of ppo_sb3.py (issue 19). It builds sb3-contrib's
RecurrentPPO with segdoom's recurrent network: the thesis CNN of
policy_torch.py as features extractor (or SB3's FlattenExtractor for
vectors), one LSTM layer shared by actor and critic (shared_lstm=True,
enable_critic_lstm=False), then the usual two tanh heads. It loads segdoom's
initial weights, fills sb3-contrib's RecurrentRolloutBuffer with segdoom's
rollout through the buffer's own add(), lets it compute GAE, and runs
RecurrentPPO.train() itself. The random split that RecurrentRolloutBuffer.get
draws for every epoch is pinned to the case's split_indices.

usage: rppo_sb3.py CASE.json
  {"weights", "rollout", "output", "n_envs", "n_steps", "batch_size",
   "split_indices": [one per epoch], "hyper": {...},
   "mode": "train" (default) | "forward", "time": bool, "profile": bool,
   "threads": int}

mode "train": rollout.safetensors holds obs [n_steps, n_envs, ...], actions,
  rewards, episode_starts, values, log_probs [n_steps, n_envs], hidden and
  cell [n_steps, n_envs, H] (the LSTM state before each step, as
  collect_rollouts stores it), last_values and dones [n_envs]. The output
  holds the updated weights under the loaded names, plus "sb3.advantages"
  and "sb3.returns" [n_steps, n_envs]. With "time": true it prints
  {"train_seconds": ...} for train() alone and saves nothing; with "profile":
  true it prints where train() spends its time (ppo_sb3.profile) instead.
mode "forward": rollout.safetensors holds obs [T, n_envs, ...],
  episode_starts [T, n_envs] and the initial hidden and cell [n_envs, H]. The
  policy steps through time in eval mode as collect_rollouts does; the output
  holds logits [T, n_envs, A], values [T, n_envs], hidden and cell
  [T, n_envs, H] (the state before each step), final_hidden and final_cell
  [n_envs, H], and evaluate_actions over the whole T-step sequences (actions
  the argmax of the logits): eval.values, eval.log_prob, eval.entropy
  [n_envs * T], sequence-major (env 0's T steps first).
"""

import json
import os
import sys
import time

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from sb3_contrib import RecurrentPPO
from sb3_contrib.common.recurrent import buffers as recurrent_buffers
from sb3_contrib.common.recurrent.type_aliases import RNNStates
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

sys.path.insert(0, os.path.dirname(__file__))
from ppo_sb3 import Still, ThesisExtractor, profile  # noqa: E402


class PinnedNumpy:
    """numpy for sb3_contrib.common.recurrent.buffers alone, with random.randint pinned.

    RecurrentRolloutBuffer.get draws `np.random.randint(buffer_size * n_envs)`
    once per call (once per epoch); here the e-th draw returns splits[e].
    """

    def __init__(self, splits, size):
        self.splits, self.size, self.calls = list(splits), size, 0
        outer = self

        class Random:
            def __getattr__(self, name):
                return getattr(np.random, name)

            def randint(self, *args, **kwargs):
                assert args == (outer.size,) and not kwargs, (args, kwargs)
                assert outer.calls < len(outer.splits), "more epochs than split_indices"
                split = outer.splits[outer.calls]
                assert 0 <= split < outer.size, split
                outer.calls += 1
                return split

        self.random = Random()

    def __getattr__(self, name):
        return getattr(np, name)


def build(case, spec, n_steps, obs_shape):
    n_envs, h = case["n_envs"], case.get("hyper", {})
    env = DummyVecEnv([lambda: Still(obs_shape, spec["num_actions"]) for _ in range(n_envs)])
    w = spec["head_width"]
    kwargs = dict(net_arch=dict(pi=[w, w], vf=[w, w]), activation_fn=nn.Tanh, ortho_init=False,
                  lstm_hidden_size=spec["lstm_hidden"], n_lstm_layers=1, shared_lstm=True,
                  enable_critic_lstm=False)
    if spec["representation"] == "vector":
        policy = "MlpLstmPolicy"
    else:
        policy = "CnnLstmPolicy"
        kwargs.update(features_extractor_class=ThesisExtractor, features_extractor_kwargs=dict(spec=spec),
                      normalize_images=False)
    model = RecurrentPPO(policy, env, n_steps=n_steps, batch_size=case.get("batch_size", n_steps * n_envs),
                         n_epochs=h.get("n_epochs", 1), learning_rate=h.get("learning_rate", 3e-4),
                         gamma=h.get("gamma", 0.99), gae_lambda=h.get("gae_lambda", 0.95),
                         clip_range=h.get("clip_range", 0.2), clip_range_vf=h.get("clip_range_vf"),
                         normalize_advantage=h.get("normalize_advantage", True), ent_coef=h.get("ent_coef", 0.0),
                         vf_coef=h.get("vf_coef", 0.5), max_grad_norm=h.get("max_grad_norm", 0.5),
                         policy_kwargs=kwargs, device="cpu", seed=0)
    ours = {k: v for k, v in load_file(case["weights"]).items() if not k.endswith("num_batches_tracked")}
    missing, unexpected = model.policy.load_state_dict(ours, strict=False)
    # SB3 also lists the shared extractor under pi_/vf_features_extractor.
    assert not unexpected, unexpected
    assert all(k.startswith(("pi_features_extractor", "vf_features_extractor")) or k.endswith("num_batches_tracked")
               for k in missing), missing
    return model, ours


def states(hidden, cell):
    """RNNStates as collect_rollouts has them with shared_lstm: vf holds the same values as pi."""
    pi = (hidden.unsqueeze(0).clone().contiguous(), cell.unsqueeze(0).clone().contiguous())
    return RNNStates(pi, (pi[0].clone(), pi[1].clone()))


def train(case, spec, r):
    n_envs, n_steps = case["n_envs"], case["n_steps"]
    model, ours = build(case, spec, n_steps, tuple(r["obs"].shape[2:]))
    buf = model.rollout_buffer
    buf.reset()
    for t in range(n_steps):
        buf.add(r["obs"][t].numpy(), r["actions"][t].numpy().reshape(n_envs, 1), r["rewards"][t].numpy(),
                r["episode_starts"][t].numpy(), r["values"][t].clone(), r["log_probs"][t].clone(),
                lstm_states=states(r["hidden"][t], r["cell"][t]))
    buf.compute_returns_and_advantage(last_values=r["last_values"].clone(), dones=r["dones"].numpy())
    advantages, returns = buf.advantages.copy(), buf.returns.copy()
    n_epochs = model.n_epochs
    splits = case["split_indices"]
    assert len(splits) == n_epochs, (splits, n_epochs)
    pinned = PinnedNumpy(splits, n_steps * n_envs)
    # No outputs, and no folder: configure(None, ...) would create /tmp/SB3-<date>.
    model.set_logger(Logger(folder=None, output_formats=[]))
    recurrent_buffers.np = pinned
    try:
        if case.get("profile"):
            print(json.dumps(profile(model)))
            return
        started = time.perf_counter()
        model.train()
        seconds = time.perf_counter() - started
    finally:
        recurrent_buffers.np = np
    assert pinned.calls == n_epochs, (pinned.calls, n_epochs)
    if case.get("time"):
        print(json.dumps({"train_seconds": seconds}))
        return
    state = {k: v.detach().clone().contiguous() for k, v in model.policy.state_dict().items() if k in ours}
    state["sb3.advantages"] = torch.from_numpy(advantages)
    state["sb3.returns"] = torch.from_numpy(returns)
    save_file(state, case["output"])


def forward(case, spec, r):
    obs, starts = r["obs"].float(), r["episode_starts"].float()
    n_steps, n_envs = starts.shape
    assert n_envs == case["n_envs"], (n_envs, case["n_envs"])
    model, _ = build(case, spec, n_steps, tuple(obs.shape[2:]))
    policy = model.policy
    policy.set_training_mode(False)
    lstm_states = states(r["hidden"].float(), r["cell"].float())
    out = {k: [] for k in ("logits", "values", "hidden", "cell")}
    with torch.no_grad():
        for t in range(n_steps):
            out["hidden"].append(lstm_states.pi[0][0].clone())
            out["cell"].append(lstm_states.pi[1][0].clone())
            # What collect_rollouts calls, for the values and the next states ...
            _, values, _, new_states = policy(obs[t], lstm_states, starts[t])
            # ... and the same actor path through get_distribution, for the logits.
            dist, pi_states = policy.get_distribution(obs[t], lstm_states.pi, starts[t])
            assert torch.equal(pi_states[0], new_states.pi[0]) and torch.equal(pi_states[1], new_states.pi[1])
            out["logits"].append(dist.distribution.logits.clone())
            out["values"].append(values.flatten().clone())
            lstm_states = new_states
        result = {k: torch.stack(v) for k, v in out.items()}
        result["final_hidden"] = lstm_states.pi[0][0].clone()
        result["final_cell"] = lstm_states.pi[1][0].clone()
        # evaluate_actions as train() calls it: one padded minibatch of n_envs
        # whole sequences, sequence-major, each starting from the initial state.
        seq = lambda x: x.transpose(0, 1).reshape(n_envs * n_steps, *x.shape[2:])
        actions = seq(result["logits"].argmax(-1))
        values, log_prob, entropy = policy.evaluate_actions(
            seq(obs), actions, states(r["hidden"].float(), r["cell"].float()), seq(starts))
        result["eval.values"] = values.flatten()
        result["eval.log_prob"] = log_prob.flatten()
        result["eval.entropy"] = entropy.flatten()
    save_file({k: v.contiguous() for k, v in result.items()}, case["output"])


def main():
    case = json.load(open(sys.argv[1]))
    with safe_open(case["weights"], "pt") as f:
        spec = json.loads(f.metadata()["segdoom.spec"])
    if "threads" in case:
        torch.set_num_threads(case["threads"])
    r = load_file(case["rollout"])
    mode = case.get("mode", "train")
    if mode == "train":
        train(case, spec, r)
    elif mode == "forward":
        forward(case, spec, r)
    else:
        raise SystemExit(f"unknown mode {mode!r}")


if __name__ == "__main__":
    main()
