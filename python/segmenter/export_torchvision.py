"""Saves a torchvision DeepLabV3 state dict as .safetensors for segdoom.

usage: export_torchvision.py OUT.safetensors
       [--arch resnet50|resnet101|mobilenet_v3_large]
       [--classes 13] [--seed 0] [--weights FILE.pth] [--input IN.safetensors
       --logits OUT_LOGITS.safetensors]

Without --weights the model is randomly initialised (seeded): what the
equivalence test compares against. With --weights (a state dict you have,
e.g. pretrained torchvision weights downloaded elsewhere) those are saved.
With --input, the model's eval-mode logits on that input are saved too.
"""

import argparse

import torch
from safetensors.torch import load_file, save_file
from torchvision.models.segmentation import (
    deeplabv3_mobilenet_v3_large,
    deeplabv3_resnet50,
    deeplabv3_resnet101,
)

BUILDERS = {
    "resnet50": deeplabv3_resnet50,
    "resnet101": deeplabv3_resnet101,
    "mobilenet_v3_large": deeplabv3_mobilenet_v3_large,
}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out")
    p.add_argument("--arch", default="resnet50", choices=sorted(BUILDERS))
    p.add_argument("--classes", type=int, default=13)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--weights")
    p.add_argument("--input")
    p.add_argument("--logits")
    a = p.parse_args()
    torch.manual_seed(a.seed)
    build = BUILDERS[a.arch]
    model = build(weights=None, weights_backbone=None, num_classes=a.classes, aux_loss=False)
    if a.weights:
        state = torch.load(a.weights, map_location="cpu")
        state = {k: v for k, v in state.items() if not k.startswith("aux_classifier.")}
        model.load_state_dict(state)
    model.eval()
    # Random running statistics, so a test also checks that batch norm uses them.
    if not a.weights:
        with torch.no_grad():
            for m in model.modules():
                if isinstance(m, torch.nn.BatchNorm2d):
                    m.running_mean.uniform_(-0.1, 0.1)
                    m.running_var.uniform_(0.5, 1.5)
    state = {k: v.contiguous() for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    save_file(state, a.out, metadata={"segdoom.arch": a.arch, "segdoom.classes": str(a.classes)})
    if a.input:
        x = load_file(a.input)["x"]
        with torch.no_grad():
            out = model(x)["out"]
        save_file({"logits": out.contiguous()}, a.logits)


if __name__ == "__main__":
    main()
