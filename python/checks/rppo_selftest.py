"""Standalone check of rppo_sb3.py, without Rust.

For a vector spec and a tiny image spec it builds sb3-contrib's own fresh
RecurrentPPO network, saves its weights under their state-dict names with
the "segdoom.spec" metadata, steps the policy through a random rollout (with
episode starts mid-rollout) to get the LSTM states collect_rollouts would
store, then runs rppo_sb3.py in both modes and checks:
- the outputs exist, and the update changed the weights;
- forward mode: log_softmax(logits)[argmax] matches evaluate_actions'
  log_prob (1e-5), its stepped states match the ones this script stepped,
  and evaluate_actions' values match the stepped values;
- the same split_indices give bit-identical weights, other ones do not.

usage: rppo_selftest.py   (exits non-zero on failure)
"""

import json
import os
import subprocess
import sys
import tempfile
import time

import torch
from safetensors.torch import load_file, save_file

sys.path.insert(0, os.path.dirname(__file__))
from rppo_sb3 import RecurrentPPO, DummyVecEnv, Still, ThesisExtractor, build, nn, states  # noqa: E402

SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "rppo_sb3.py")
N_ENVS, N_STEPS = 2, 16

SPECS = {
    "vector": dict(representation="vector", obs_dim=4, num_actions=2, head_width=64, lstm_hidden=16),
    # 44x44, not 36x36: the thesis CNN must leave more than one value per channel
    # (36x36 ends at 1x1, and policy_torch.Extractor sizes itself with a
    # one-sample batch in train mode, which batch norm refuses).
    "image": dict(representation="ss", channels=1, height=44, width=44, stack=1, num_actions=18, head_width=64,
                  features=128, lstm_hidden=64),
}

HYPER = dict(n_epochs=3, learning_rate=3e-4, gamma=0.99, gae_lambda=0.95, clip_range=0.2, clip_range_vf=0.2,
             ent_coef=0.01, vf_coef=0.5, max_grad_norm=0.5, normalize_advantage=True)


def obs_shape(spec):
    return (spec["obs_dim"],) if spec["representation"] == "vector" else (1, spec["height"], spec["width"])


def make_weights(spec, path, g):
    """sb3-contrib's own fresh network (random BN statistics), saved under its names, aliases left out."""
    w = spec["head_width"]
    kwargs = dict(net_arch=dict(pi=[w, w], vf=[w, w]), activation_fn=nn.Tanh, ortho_init=False,
                  lstm_hidden_size=spec["lstm_hidden"], n_lstm_layers=1, shared_lstm=True, enable_critic_lstm=False)
    if spec["representation"] == "vector":
        policy = "MlpLstmPolicy"
    else:
        policy = "CnnLstmPolicy"
        kwargs.update(features_extractor_class=ThesisExtractor, features_extractor_kwargs=dict(spec=spec),
                      normalize_images=False)
    env = DummyVecEnv([lambda: Still(obs_shape(spec), spec["num_actions"]) for _ in range(N_ENVS)])
    model = RecurrentPPO(policy, env, n_steps=N_STEPS, policy_kwargs=kwargs, device="cpu", seed=1)
    sd = model.policy.state_dict()
    with torch.no_grad():
        for k, v in sd.items():
            if k.endswith("running_mean"):
                v.copy_(torch.randn(v.shape, generator=g) * 0.1)
            elif k.endswith("running_var"):
                v.copy_(torch.rand(v.shape, generator=g) + 0.5)
    all_keys = list(sd.keys())
    ours = {k: v.clone().contiguous() for k, v in sd.items()
            if not k.startswith(("pi_features_extractor.", "vf_features_extractor."))}
    save_file(ours, path, metadata={"segdoom.spec": json.dumps(spec)})
    return all_keys, list(ours.keys())


def make_rollout(spec, weights, path, g, forward_path):
    """A random rollout whose values, log-probs and LSTM states come from stepping the policy."""
    case = dict(weights=weights, n_envs=N_ENVS)
    model, _ = build(case, spec, N_STEPS, obs_shape(spec))
    policy = model.policy
    policy.set_training_mode(False)
    obs = torch.randn((N_STEPS, N_ENVS, *obs_shape(spec)), generator=g)
    starts = torch.zeros(N_STEPS, N_ENVS)
    starts[0, 0] = 1.0
    starts[5, 0] = starts[6, 0] = 1.0  # a one-step episode
    starts[11, 1] = 1.0
    h0 = torch.randn(N_ENVS, spec["lstm_hidden"], generator=g) * 0.5
    c0 = torch.randn(N_ENVS, spec["lstm_hidden"], generator=g) * 0.5
    lstm = states(h0, c0)
    rec = {k: [] for k in ("actions", "values", "log_probs", "hidden", "cell")}
    torch.manual_seed(2)
    with torch.no_grad():
        for t in range(N_STEPS):
            rec["hidden"].append(lstm.pi[0][0].clone())
            rec["cell"].append(lstm.pi[1][0].clone())
            actions, values, log_probs, lstm = policy(obs[t], lstm, starts[t])
            rec["actions"].append(actions.float())
            rec["values"].append(values.flatten())
            rec["log_probs"].append(log_probs.flatten())
        last_values = policy.predict_values(torch.randn((N_ENVS, *obs_shape(spec)), generator=g), lstm.vf,
                                            torch.tensor([0.0, 1.0])).flatten()
    r = {k: torch.stack(v) for k, v in rec.items()}
    r.update(obs=obs, episode_starts=starts, rewards=torch.randn(N_STEPS, N_ENVS, generator=g),
             last_values=last_values, dones=torch.tensor([0.0, 1.0]))
    save_file({k: v.contiguous() for k, v in r.items()}, path)
    save_file({"obs": obs.contiguous(), "episode_starts": starts, "hidden": h0, "cell": c0}, forward_path)
    return r


def run(case, d, name):
    path = os.path.join(d, name + ".json")
    json.dump(case, open(path, "w"))
    subprocess.run([sys.executable, SCRIPT, path], check=True)
    assert os.path.exists(case["output"]), case["output"]
    return load_file(case["output"])


def check(kind, spec, d):
    g = torch.Generator().manual_seed(7)
    weights = os.path.join(d, kind + "_weights.safetensors")
    all_keys, saved = make_weights(spec, weights, g)
    rollout = os.path.join(d, kind + "_rollout.safetensors")
    fwd_in = os.path.join(d, kind + "_forward_in.safetensors")
    r = make_rollout(spec, weights, rollout, g, fwd_in)
    base = dict(weights=weights, rollout=rollout, n_envs=N_ENVS, n_steps=N_STEPS, batch_size=10, hyper=HYPER)

    f = run(dict(base, rollout=fwd_in, mode="forward", output=os.path.join(d, kind + "_fwd.safetensors")),
            d, kind + "_fwd")
    A = spec["num_actions"]
    assert f["logits"].shape == (N_STEPS, N_ENVS, A), f["logits"].shape
    torch.testing.assert_close(f["hidden"], r["hidden"], rtol=0, atol=0)
    torch.testing.assert_close(f["cell"], r["cell"], rtol=0, atol=0)
    torch.testing.assert_close(f["values"], r["values"], rtol=0, atol=0)
    logp = torch.log_softmax(f["logits"], -1)
    picked = logp.max(-1).values.transpose(0, 1).reshape(-1)  # sequence-major
    err = (picked - f["eval.log_prob"]).abs().max().item()
    assert err < 1e-5, f"log_prob mismatch {err}"
    verr = (f["values"].transpose(0, 1).reshape(-1) - f["eval.values"]).abs().max().item()
    assert verr < 1e-5, f"values mismatch {verr}"
    ent = -(logp.exp() * logp).sum(-1).transpose(0, 1).reshape(-1)
    eerr = (ent - f["eval.entropy"]).abs().max().item()
    assert eerr < 1e-5, f"entropy mismatch {eerr}"

    before = load_file(weights)
    outs = {}
    for name, splits in (("a", [3, 17, 30]), ("b", [3, 17, 30]), ("c", [0, 9, 25])):
        outs[name] = run(dict(base, split_indices=splits, output=os.path.join(d, f"{kind}_{name}.safetensors")),
                         d, f"{kind}_{name}")
    a, b, c = outs["a"], outs["b"], outs["c"]
    ours = {k for k in before if not k.endswith("num_batches_tracked")}
    assert set(a) == ours | {"sb3.advantages", "sb3.returns"}, set(a) ^ ours
    assert a["sb3.advantages"].shape == (N_STEPS, N_ENVS)
    changed = [k for k in ours if not torch.equal(a[k], before[k])]
    assert "lstm_actor.weight_ih_l0" in changed and "action_net.weight" in changed, changed
    assert all(torch.equal(a[k], b[k]) for k in a), "same split_indices, different weights"
    assert any(not torch.equal(a[k], c[k]) for k in ours), "different split_indices, same weights"
    case = dict(base, split_indices=[3, 17, 30], output=os.path.join(d, "unused"), time=True, threads=1)
    json.dump(case, open(os.path.join(d, "time.json"), "w"))
    p = subprocess.run([sys.executable, SCRIPT, os.path.join(d, "time.json")], check=True, capture_output=True,
                       text=True)
    assert "train_seconds" in json.loads(p.stdout), p.stdout
    assert not os.path.exists(case["output"])
    print(json.dumps(dict(kind=kind, state_dict=all_keys, saved=saved, changed=len(changed), of=len(ours),
                          log_prob_err=err, train=json.loads(p.stdout))))


def main():
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        for kind, spec in SPECS.items():
            check(kind, spec, d)
    print(f"rppo_selftest: ok in {time.perf_counter() - started:.1f}s")


if __name__ == "__main__":
    main()
