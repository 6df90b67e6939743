"""Rebuilds segdoom's policy network in plain torch.nn and runs it.

Used by policy/tests/torch_equivalence.rs. For every case it
- loads segdoom's .safetensors file into an independently written torch module
  with load_state_dict(strict=True) and runs the saved input in eval mode, then
  in train mode (batch statistics, as PPO updates use);
- builds a second module of the same spec with PyTorch's own random weights
  (and random batch-norm statistics), saves it as "torch_weights" for segdoom
  to load, and runs it in eval mode.
All outputs go to "output" for the Rust side to compare.

usage: policy_torch.py CASES.json   (a list of {"weights", "input", "output", "torch_weights"})
"""

import json
import sys

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn


def channels(spec):
    return {"rgb": 3, "ss": 1, "rgb_ss": 4, "ss_stack": spec["stack"], "vector": 0}[spec["representation"]]


class Extractor(nn.Module):
    def __init__(self, spec):
        super().__init__()
        c, h, w = channels(spec), spec["height"], spec["width"]
        self.cnn = nn.Sequential(
            nn.Conv2d(c, 32, 5, 4), nn.BatchNorm2d(32), nn.ReLU(),
            nn.Conv2d(32, 64, 4, 2), nn.BatchNorm2d(64), nn.ReLU(),
            nn.Conv2d(64, 64, 3, 1), nn.BatchNorm2d(64), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.cnn(torch.zeros(1, c, h, w)).shape[1]
        f = spec["features"]
        self.linear = nn.Sequential(nn.Linear(flat, f), nn.BatchNorm1d(f), nn.ReLU())

    def forward(self, x):
        return self.linear(self.cnn(x))


class MlpExtractor(nn.Module):
    def __init__(self, inputs, width):
        super().__init__()
        head = lambda: nn.Sequential(nn.Linear(inputs, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh())
        self.policy_net = head()
        self.value_net = head()


class Policy(nn.Module):
    def __init__(self, spec):
        super().__init__()
        vector = spec["representation"] == "vector"
        self.features_extractor = nn.Flatten() if vector else Extractor(spec)
        inputs = spec["obs_dim"] if vector else spec["features"]
        w = spec["head_width"]
        self.mlp_extractor = MlpExtractor(inputs, w)
        self.action_net = nn.Linear(w, spec["num_actions"])
        self.value_net = nn.Linear(w, 1)

    def forward(self, x):
        f = self.features_extractor(x)
        logits = self.action_net(self.mlp_extractor.policy_net(f))
        values = self.value_net(self.mlp_extractor.value_net(f)).squeeze(-1)
        return logits, values


def main():
    torch.manual_seed(0)
    for case in json.load(open(sys.argv[1])):
        with safe_open(case["weights"], "pt") as f:
            meta = f.metadata()
        spec = json.loads(meta["segdoom.spec"])
        obs = load_file(case["input"])["obs"]
        model = Policy(spec)
        model.load_state_dict(load_file(case["weights"]), strict=True)
        out = {}
        with torch.no_grad():
            model.eval()
            out["logits"], out["values"] = model(obs)
            model.train()
            out["train_logits"], out["train_values"] = model(obs)
            theirs = Policy(spec)
            for name, buf in theirs.named_buffers():
                if name.endswith("running_mean"):
                    buf.copy_(torch.randn_like(buf) * 0.1)
                elif name.endswith("running_var"):
                    buf.copy_(torch.rand_like(buf) + 0.5)
            theirs.eval()
            out["torch_logits"], out["torch_values"] = theirs(obs)
        save_file(theirs.state_dict(), case["torch_weights"], metadata=meta)
        save_file({k: v.contiguous() for k, v in out.items()}, case["output"])


if __name__ == "__main__":
    main()
