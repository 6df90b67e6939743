"""SB3 PPO agents with the thesis network, saved by SB3 itself, for `segdoom import sb3`.

Used by segdoom/tests/import.rs. For each case it builds SB3's PPO with the
thesis CNN as features extractor (ppo_sb3.py's ThesisExtractor, the
policy_torch.py network) and the thesis heads (two Tanh layers, 64 wide; 128
for SS(4)) on 256x144 uint8 observations, trains it on one rollout of 16 steps
(so weights and batch-norm statistics move), saves it with model.save(), and
writes the eval-mode logits, log-probabilities and values SB3 computes on
fresh observations (its own preprocessing: /255).

It also writes the zips an import must refuse: SB3's default CnnPolicy
(NatureCNN), separate policy and value extractors, an archive without
policy.pth, and one whose policy.pth is a pickle that would create a file
if it were ever unpickled.

usage: sb3_import.py OUT_DIR
"""

import io
import json
import os
import sys
import zipfile

import gymnasium as gym
import numpy as np
import torch
from safetensors.torch import save_file
from stable_baselines3 import PPO
from torch import nn

sys.path.insert(0, os.path.dirname(__file__))
from ppo_sb3 import ThesisExtractor  # noqa: E402

HEIGHT, WIDTH, ACTIONS = 144, 256, 18


class Noise(gym.Env):
    """Random frames and rewards: only the shapes matter."""

    def __init__(self, channels, seed):
        self.observation_space = gym.spaces.Box(0, 255, (channels, HEIGHT, WIDTH), np.uint8)
        self.action_space = gym.spaces.Discrete(ACTIONS)
        self.rng = np.random.default_rng(seed)

    def _obs(self):
        return self.rng.integers(0, 256, self.observation_space.shape, dtype=np.uint8)

    def reset(self, seed=None, options=None):
        return self._obs(), {}

    def step(self, action):
        return self._obs(), float(self.rng.normal()), bool(self.rng.random() < 0.05), False, {}


def ppo(channels, width, **policy):
    spec = {"representation": "ss", "stack": channels, "height": HEIGHT, "width": WIDTH, "features": 128}
    spec["representation"] = {1: "ss", 3: "rgb", 4: "rgb_ss"}.get(channels, "ss_stack")
    # ortho_init=False: PyTorch's default initialisation is as good a test
    # and skips QR decompositions of the 25,088-wide feature layer.
    kwargs = dict(net_arch=dict(pi=[width, width], vf=[width, width]), activation_fn=nn.Tanh, ortho_init=False,
                  features_extractor_class=ThesisExtractor, features_extractor_kwargs=dict(spec=spec))
    kwargs.update(policy)
    return PPO("CnnPolicy", Noise(channels, 1), n_steps=16, batch_size=8, n_epochs=1, learning_rate=1e-3,
               policy_kwargs=kwargs, device="cpu", seed=0)


def outputs(model, channels, path):
    obs = np.random.default_rng(2).integers(0, 256, (6, channels, HEIGHT, WIDTH), dtype=np.uint8)
    policy = model.policy
    policy.set_training_mode(False)
    with torch.no_grad():
        x = torch.as_tensor(obs)
        features = policy.extract_features(x)
        latent_pi, latent_vf = policy.mlp_extractor(features)
        out = {
            "obs": x,
            "logits": policy.action_net(latent_pi),
            "values": policy.value_net(latent_vf).squeeze(-1),
            # SB3's own path: Categorical's normalised logits, predict_values.
            "log_probs": policy.get_distribution(x).distribution.logits,
            "sb3_values": policy.predict_values(x).squeeze(-1),
        }
    save_file({k: v.contiguous() for k, v in out.items()}, path)


def main():
    out = sys.argv[1]
    torch.manual_seed(0)
    torch.set_num_threads(2)
    cases = {"ss": (1, 64), "ss4": (4, 128)}
    for name, (channels, width) in cases.items():
        model = ppo(channels, width)
        model.learn(16)
        model.save(os.path.join(out, f"{name}.zip"))
        outputs(model, channels, os.path.join(out, f"{name}.safetensors"))

    # What must be refused.
    nature = PPO("CnnPolicy", Noise(1, 1), n_steps=16, batch_size=8, device="cpu", seed=0,
                 policy_kwargs=dict(ortho_init=False))
    nature.save(os.path.join(out, "nature.zip"))
    ppo(1, 64, share_features_extractor=False).save(os.path.join(out, "separate.zip"))
    with zipfile.ZipFile(os.path.join(out, "nopolicy.zip"), "w") as z:
        z.writestr("data", json.dumps({"n_envs": 1}))
    marker = os.path.join(out, "PICKLE_RAN")

    class Payload:
        def __reduce__(self):
            return (open, (marker, "w"))

    payload = io.BytesIO()
    torch.save({"action_net.weight": Payload()}, payload)
    with zipfile.ZipFile(os.path.join(out, "ss.zip")) as src, \
            zipfile.ZipFile(os.path.join(out, "pickle.zip"), "w") as dst:
        for item in src.namelist():
            if item != "policy.pth":
                dst.writestr(item, src.read(item))
        dst.writestr("policy.pth", payload.getvalue())
    print(json.dumps({"cases": sorted(cases)}))


if __name__ == "__main__":
    main()
