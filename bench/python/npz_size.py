"""The baseline of `segdoom bench recorder`: the thesis' own recording format,
`np.savez_compressed` of the same frames and per-step data.

usage: npz_size.py FRAMES_DIR
FRAMES_DIR holds masks.u8 (N x H x W), rgb.u8 (N x H x W x 3), steps.f32
(N x 8: action, reward, x, y, angle, health, ammo, frags) and shape.json
({"n", "height", "width"}). Prints {"ss_bytes", "rgb_ss_bytes", "n"}: the
sizes of an SS-only and an RGB+SS .npz of them.
"""

import io
import json
import sys
from pathlib import Path

import numpy as np


def main():
    d = Path(sys.argv[1])
    shape = json.loads((d / "shape.json").read_text())
    n, h, w = shape["n"], shape["height"], shape["width"]
    masks = np.fromfile(d / "masks.u8", np.uint8).reshape(n, h, w)
    rgb = np.fromfile(d / "rgb.u8", np.uint8).reshape(n, h, w, 3)
    steps = np.fromfile(d / "steps.f32", np.float32).reshape(n, -1)
    sizes = {}
    for name, arrays in [("ss_bytes", dict(ss=masks)), ("rgb_ss_bytes", dict(ss=masks, rgb=rgb))]:
        buf = io.BytesIO()
        np.savez_compressed(buf, steps=steps, **arrays)
        sizes[name] = buf.getbuffer().nbytes
    sizes["n"] = n
    print(json.dumps(sizes))


if __name__ == "__main__":
    main()
