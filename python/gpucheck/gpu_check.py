"""scripts/gpu-check: what a borrowed GPU machine can measure of segdoom.

The GPU machines lent to this project carry their own PyTorch (2.11, Python
3.12), no Rust toolchain and no network, and take at most 64 MiB of files
(DESIGN.md section 6), so the segdoom binary (tch, built against torch 2.15)
cannot run there. This script runs, in plain PyTorch, the GPU-side algorithms
segdoom uses and the models it serves and trains:

1. decode: the learner's device-side mask decode (policy/src/obs.rs,
   masks_from_spans): segv1 spans, parsed on the host by the Rust codec,
   expanded with repeat_interleave, copies filled by a running maximum of the
   literal rows, then a gather. Checked frame by frame against the CRC-32 of
   the masks the Rust codec decoded from real Map 1 frames (the fixture in
   python/gpucheck/fixtures, made by segdoom/tests/gpu_check.rs), then timed
   against shipping the decoded bytes.
2. segmenter: torchvision's DeepLabV3 with MobileNetV3-Large and ResNet-101
   backbones (random weights, 13 classes), inference on the thesis input (RGB
   rows 0-119 of a 256x144 frame: 120x256, DESIGN.md section 5) at batch
   1/4/16/32.
3. update: one PPO minibatch step as Stable-Baselines3's PPO.train() takes it
   (the thesis CNN, clipped surrogate, value loss, gradient clipping at 0.5,
   Adam with eps 1e-5) at the thesis batch of 32, for SS and RGB+SS, once
   with SB3's per-minibatch host reads (.item() of the losses, clip fraction,
   approximate KL) and once without.

It writes gpu-check.json and gpu-check.md into the output directory. Runs on a
CPU too (--device cpu, with --quick for a short run), which is how the test
suite checks it.
"""

import argparse
import datetime
import json
import math
import os
import platform
import sys
import time
import zlib
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

HERE = Path(__file__).resolve().parent
FIXTURE = HERE / "fixtures" / "map1-segv1.json"

# policy/src/obs.rs: the thesis fed masks as id * 20 / 255, RGB as / 255.
SS_SCALE = 20.0 / 255.0
# codec/src/frame.rs COPY_ABOVE: a span of pixels equal to the pixel above.
COPY_ABOVE = -1
NUM_CLASSES = 13
NUM_ACTIONS = 18
# Thesis segmentation input: RGB rows 0-119 of the 256x144 frame.
SEG_INPUT = (120, 256)
# Thesis observation: the full 144x256 frame.
OBS = (144, 256)
# PPO hyperparameters of the thesis (DESIGN.md section 5).
PPO = {"batch": 32, "lr": 1e-3, "clip": 0.2, "vf_coef": 0.5, "ent_coef": 0.0, "max_grad_norm": 0.5, "adam_eps": 1e-5}


def now():
    return time.perf_counter()


class Clock:
    """Wall time of a device's work: synchronises CUDA before each reading."""

    def __init__(self, device):
        self.cuda = device.type == "cuda"

    def sync(self):
        if self.cuda:
            torch.cuda.synchronize()

    def time(self, fn, warmup, iters):
        """Seconds per call of fn, best of three rounds of iters calls (a
        borrowed machine has neighbours; the best round is the machine's)."""
        for _ in range(warmup):
            fn()
        self.sync()
        best = math.inf
        for _ in range(3 if iters > 1 else 1):
            t = now()
            for _ in range(iters):
                fn()
            self.sync()
            best = min(best, (now() - t) / iters)
        return best


# --- 1. mask decode ---------------------------------------------------------


def load_fixture(path):
    """The fixture: spans as the Rust codec parses them, and per frame the
    CRC-32 of its mask decoded by the Rust codec."""
    meta = json.loads(Path(path).read_text())
    if meta.get("format") != "segdoom.gpu_check.fixture.v1":
        raise ValueError(f"{path}: not a gpu-check fixture (format {meta.get('format')!r})")
    blob = (Path(path).parent / meta["blob"]).read_bytes()
    if sys.byteorder != "little":
        raise RuntimeError("the fixture's arrays are little-endian; this machine is not")

    def section(name, dtype):
        off, length = meta["sections"][name]
        if off + length > len(blob):
            raise ValueError(f"{path}: section {name} runs past the end of {meta['blob']}")
        return torch.frombuffer(bytearray(blob[off : off + length]), dtype=dtype)

    values = section("values_i16", torch.int16)
    lengths = section("lengths_i32", torch.int32).to(torch.int64)
    counts = meta["span_counts"]
    n, h, w = meta["frames"], meta["height"], meta["width"]
    if len(counts) != n or len(meta["crc32"]) != n or sum(counts) != values.numel() or values.numel() != lengths.numel():
        raise ValueError(f"{path}: span counts, CRCs and arrays disagree")
    starts = [0]
    for c in counts:
        starts.append(starts[-1] + c)
    per_frame = [lengths[starts[i] : starts[i + 1]].sum().item() for i in range(n)]
    if any(p != h * w for p in per_frame):
        raise ValueError(f"{path}: a frame's spans do not cover {h}x{w} pixels")
    return {"meta": meta, "values": values, "lengths": lengths, "starts": starts, "n": n, "h": h, "w": w}


def frames_spans(fx, indices):
    """Concatenated spans of the fixture frames at indices (host tensors)."""
    v = torch.cat([fx["values"][fx["starts"][i] : fx["starts"][i + 1]] for i in indices])
    l = torch.cat([fx["lengths"][fx["starts"][i] : fx["starts"][i + 1]] for i in indices])
    return v, l


def masks_from_spans(values, lengths, n, h, w):
    """[n, h, w] uint8 class ids from spans on their device: the algorithm of
    policy/src/obs.rs masks_from_spans. A copied pixel takes the value of the
    nearest literal pixel above it in its column (0 when there is none, the
    first row's prediction), which a running maximum of the literal rows'
    indices finds for every pixel at once."""
    device = values.device
    x = torch.repeat_interleave(values, lengths, output_size=n * h * w).view(n, h, w)
    literal = x.ne(COPY_ABOVE)
    # Row r of a literal pixel is r + 1; 0 stands for the zero row above the frame.
    rows = torch.arange(1, h + 1, device=device, dtype=torch.int64).view(1, h, 1)
    source = (rows * literal.to(torch.int64)).cummax(1).values
    ids = x.clamp_min(0).to(torch.uint8)
    padded = torch.cat([torch.zeros(n, 1, w, dtype=torch.uint8, device=device), ids], 1)
    return padded.gather(1, source)


def check_decode(fx, device, batch):
    """Decodes every fixture frame on device in batches; counts the frames
    whose mask has the CRC-32 of the Rust decode."""
    crcs = fx["meta"]["crc32"]
    equal, bad = 0, []
    for start in range(0, fx["n"], batch):
        idx = list(range(start, min(start + batch, fx["n"])))
        v, l = frames_spans(fx, idx)
        masks = masks_from_spans(v.to(device), l.to(device), len(idx), fx["h"], fx["w"]).cpu()
        for j, i in enumerate(idx):
            if zlib.crc32(tensor_bytes(masks[j])) == crcs[i]:
                equal += 1
            else:
                bad.append(i)
    return {"frames": fx["n"], "equal": equal, "mismatched_frames": bad[:20], "batch": batch, "ok": equal == fx["n"]}


def tensor_bytes(t):
    """A CPU uint8 tensor's bytes, without numpy where the machine has none."""
    try:
        return t.contiguous().numpy().tobytes()
    except (RuntimeError, ImportError):
        return bytes(t.flatten().tolist())


def bench_decode(fx, device, clock, batches, warmup, iters):
    rows = []
    h, w = fx["h"], fx["w"]
    for b in batches:
        idx = [i % fx["n"] for i in range(b)]
        v, l = frames_spans(fx, idx)
        span_bytes = v.numel() * 2 + l.numel() * 8
        # What the learner ships per batch: the spans (i16 values, i64
        # lengths, as policy/src/obs.rs builds them), decoded on the device.
        t_spans = clock.time(lambda: masks_from_spans(v.to(device), l.to(device), b, h, w), warmup, iters)
        row = {
            "batch": b,
            "ms_per_batch": 1e3 * t_spans,
            "frames_per_s": b / max(t_spans, 1e-9),
            "span_bytes_per_frame": span_bytes / b,
            "mask_bytes_per_frame": h * w,
            "raw_copy_ms_per_batch": None,
            "raw_copy_frames_per_s": None,
        }
        if device.type != "cpu":
            # The alternative: decode on the host, ship every mask byte (the
            # host decode's own time not counted). On a CPU there is nothing
            # to ship.
            host = masks_from_spans(v, l, b, h, w)
            t_raw = clock.time(lambda: host.to(device), warmup, iters)
            row["raw_copy_ms_per_batch"] = 1e3 * t_raw
            row["raw_copy_frames_per_s"] = b / max(t_raw, 1e-9)
        rows.append(row)
    return rows


# --- 2. segmentation models -------------------------------------------------


def bench_segmenter(device, clock, models, batches, precisions, warmup, iters, budget, size=SEG_INPUT):
    from torchvision.models import segmentation as seg

    rows = []
    for name in models:
        ctor = getattr(seg, name)
        torch.manual_seed(0)
        model = ctor(weights=None, weights_backbone=None, num_classes=NUM_CLASSES, aux_loss=False).eval().to(device)
        for precision in precisions:
            for b in batches:
                if budget.spent():
                    budget.skip(f"segmenter {name} {precision} batch {b}")
                    continue
                x = torch.randn(b, 3, *size, device=device)

                def forward():
                    with torch.inference_mode(), torch.autocast(device.type, torch.bfloat16, enabled=precision == "bf16"):
                        return model(x)["out"]

                # The first call warms up too; with iters 0 (--quick) it is
                # the one timed.
                t = now()
                out = forward()
                clock.sync()
                first = now() - t
                if tuple(out.shape) != (b, NUM_CLASSES, *size):
                    raise RuntimeError(f"{name}: output {tuple(out.shape)}, expected {(b, NUM_CLASSES, *size)}")
                t = clock.time(forward, warmup - 1, iters) if iters > 0 else first
                rows.append({"model": name, "precision": precision, "batch": b, "input": list(size),
                             "ms_per_batch": 1e3 * t, "frames_per_s": b / max(t, 1e-9), "cold": iters == 0})
        del model
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return rows


# --- 3. the learner's update ------------------------------------------------


def orthogonal(module, gain):
    """SB3's init: orthogonal weights with a gain, zero biases."""
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv2d)):
            nn.init.orthogonal_(m.weight, gain=gain)
            if m.bias is not None:
                m.bias.data.fill_(0.0)


class ThesisPolicy(nn.Module):
    """The thesis network (DESIGN.md section 5), as segdoom's policy crate and
    python/checks/policy_torch.py build it: three conv + BN + ReLU layers, a
    128-wide BN1d layer, separate two-layer Tanh heads of 64."""

    def __init__(self, channels, h, w, features=128, head=64):
        super().__init__()
        self.cnn = nn.Sequential(
            nn.Conv2d(channels, 32, 5, 4), nn.BatchNorm2d(32), nn.ReLU(),
            nn.Conv2d(32, 64, 4, 2), nn.BatchNorm2d(64), nn.ReLU(),
            nn.Conv2d(64, 64, 3, 1), nn.BatchNorm2d(64), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.cnn(torch.zeros(2, channels, h, w)).shape[1]
        self.flat = flat
        self.linear = nn.Sequential(nn.Linear(flat, features), nn.BatchNorm1d(features), nn.ReLU())
        mlp = lambda: nn.Sequential(nn.Linear(features, head), nn.Tanh(), nn.Linear(head, head), nn.Tanh())
        self.policy_net, self.value_net = mlp(), mlp()
        self.action_net = nn.Linear(head, NUM_ACTIONS)
        self.value_head = nn.Linear(head, 1)
        for part, gain in ((self.cnn, math.sqrt(2)), (self.linear, math.sqrt(2)), (self.policy_net, math.sqrt(2)),
                           (self.value_net, math.sqrt(2)), (self.action_net, 0.01), (self.value_head, 1.0)):
            orthogonal(part, gain)

    def forward(self, x):
        f = self.linear(self.cnn(x))
        return self.action_net(self.policy_net(f)), self.value_head(self.value_net(f)).squeeze(-1)


REPRESENTATIONS = {"ss": [True], "rgb_ss": [False, False, False, True]}


def bench_update(device, clock, representations, batches, sync_modes, warmup, iters, buffer, budget):
    rows = []
    h, w = OBS
    for rep in representations:
        is_ss = REPRESENTATIONS[rep]
        c = len(is_ss)
        scale = torch.tensor([SS_SCALE if s else 1.0 / 255.0 for s in is_ss], device=device).view(1, c, 1, 1)
        g = torch.Generator().manual_seed(0)
        # The rollout stays on the host as uint8, as SB3's RolloutBuffer
        # keeps it; each minibatch crosses to the device.
        obs = torch.randint(0, 256, (buffer, c, h, w), dtype=torch.uint8, generator=g)
        for k, s in enumerate(is_ss):
            if s:
                obs[:, k] = torch.randint(0, NUM_CLASSES, (buffer, h, w), dtype=torch.uint8, generator=g)
        actions = torch.randint(0, NUM_ACTIONS, (buffer,), generator=g)
        old_logp = -torch.rand(buffer, generator=g) * 3
        advantages = torch.randn(buffer, generator=g)
        returns = torch.randn(buffer, generator=g)
        for b in batches:
            torch.manual_seed(0)
            model = ThesisPolicy(c, h, w).to(device).train()
            opt = torch.optim.Adam(model.parameters(), lr=PPO["lr"], eps=PPO["adam_eps"])
            for syncs in sync_modes:
                if budget.spent():
                    budget.skip(f"update {rep} batch {b} {syncs}")
                    continue
                state = {"pos": buffer}
                perm = {"p": None}
                stats = []

                def step():
                    if state["pos"] + b > buffer:
                        perm["p"] = torch.randperm(buffer, generator=g)
                        state["pos"] = 0
                    i = perm["p"][state["pos"] : state["pos"] + b]
                    state["pos"] += b
                    x = obs[i].to(device, non_blocking=True).float() * scale
                    a, lp_old = actions[i].to(device), old_logp[i].to(device)
                    adv, ret = advantages[i].to(device), returns[i].to(device)
                    logits, values = model(x)
                    dist = torch.distributions.Categorical(logits=logits)
                    logp, entropy = dist.log_prob(a), dist.entropy()
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                    ratio = torch.exp(logp - lp_old)
                    policy_loss = -torch.min(adv * ratio, adv * ratio.clamp(1 - PPO["clip"], 1 + PPO["clip"])).mean()
                    value_loss = F.mse_loss(ret, values)
                    entropy_loss = -entropy.mean()
                    loss = policy_loss + PPO["ent_coef"] * entropy_loss + PPO["vf_coef"] * value_loss
                    if syncs == "sb3":
                        # PPO.train() reads these back every minibatch.
                        stats.append((policy_loss.item(), value_loss.item(), entropy_loss.item(),
                                      ((ratio - 1).abs() > PPO["clip"]).float().mean().item()))
                        with torch.no_grad():
                            log_ratio = logp - lp_old
                            stats.append(((torch.exp(log_ratio) - 1) - log_ratio).mean().cpu().item())
                    opt.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(model.parameters(), PPO["max_grad_norm"])
                    opt.step()

                t = clock.time(step, warmup, iters)
                rows.append({"representation": rep, "channels": c, "batch": b, "syncs": syncs,
                             "ms_per_step": 1e3 * t, "steps_per_s": 1 / max(t, 1e-9), "samples_per_s": b / max(t, 1e-9)})
    return rows


# --- running it all ---------------------------------------------------------


class Budget:
    """Stops starting new measurements once the time is spent, so a run on a
    borrowed machine ends inside its slot with what it has."""

    def __init__(self, seconds):
        self.start, self.seconds, self.skipped = now(), seconds, []

    def spent(self):
        return now() - self.start > self.seconds

    def skip(self, what):
        self.skipped.append(what)


def device_info(device):
    info = {
        "device": str(device),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "threads": torch.get_num_threads(),
        "cpus": os.cpu_count(),
    }
    try:
        import torchvision

        info["torchvision"] = torchvision.__version__
    except ImportError:
        info["torchvision"] = None
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        info.update({
            "name": p.name,
            "memory_gib": round(p.total_memory / 2**30, 1),
            "capability": f"{p.major}.{p.minor}",
            "cuda": torch.version.cuda,
            "cudnn": torch.backends.cudnn.version(),
            "tf32_matmul": torch.backends.cuda.matmul.allow_tf32,
            "tf32_cudnn": torch.backends.cudnn.allow_tf32,
        })
    else:
        name = platform.processor()
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
        info["name"] = name or "cpu"
    return info


def markdown(r):
    d = r["device"]
    lines = [
        f"# gpu-check: {d['name']}",
        "",
        f"{r['finished']}; torch {d['torch']}, torchvision {d['torchvision']}, Python {d['python']}"
        + (f", CUDA {d.get('cuda')}, cuDNN {d.get('cudnn')}" if d["device"].startswith("cuda") else f", {d['threads']} threads")
        + (", **quick run**" if r["quick"] else "")
        + f"; {r['seconds']:.0f} s in all.",
        "",
    ]
    if r["quick"]:
        lines += ["A quick run checks that everything runs: its figures come from one or two calls each, "
                  "cold, and measure nothing.", ""]
    dec = r.get("decode")
    if dec:
        c = dec["check"]
        lines += [
            "## Mask decode (segv1 spans, repeat_interleave on the device)",
            "",
            f"Check against the Rust codec: {c['equal']}/{c['frames']} Map 1 frames equal"
            + (" (**MISMATCH** in frames " + ", ".join(map(str, c["mismatched_frames"])) + ")" if not c["ok"] else "")
            + ".",
            "",
            "| batch | spans: ms/batch | spans: frames/s | span bytes/frame | raw masks: ms/batch | raw masks: frames/s |",
            "|---:|---:|---:|---:|---:|---:|",
        ]
        for t in dec["throughput"]:
            raw_ms, raw_fps = t["raw_copy_ms_per_batch"], t["raw_copy_frames_per_s"]
            raw = f"| {raw_ms:.3f} | {raw_fps:,.0f} |" if raw_ms is not None else "| - | - |"
            lines.append(f"| {t['batch']} | {t['ms_per_batch']:.3f} | {t['frames_per_s']:,.0f} | {t['span_bytes_per_frame']:,.0f} "
                         + raw)
        lines.append("")
    if r.get("segmenter"):
        lines += [
            "## DeepLabV3 inference ({}x{}, 13 classes, random weights)".format(*r["segmenter"][0]["input"]),
            "",
            "| model | precision | batch | ms/batch | frames/s |",
            "|---|---|---:|---:|---:|",
        ]
        for s in r["segmenter"]:
            lines.append(f"| {s['model']} | {s['precision']} | {s['batch']} | {s['ms_per_batch']:.2f} | {s['frames_per_s']:,.1f} |")
        lines.append("")
    if r.get("update"):
        lines += [
            f"## PPO update step (thesis CNN, {OBS[0]}x{OBS[1]}, float32, SB3 semantics)",
            "",
            "`sb3`: with PPO.train()'s per-minibatch host reads of the losses; `none`: without.",
            "",
            "| representation | batch | host reads | ms/step | steps/s | samples/s |",
            "|---|---:|---|---:|---:|---:|",
        ]
        for u in r["update"]:
            lines.append(f"| {u['representation']} | {u['batch']} | {u['syncs']} | {u['ms_per_step']:.2f} | {u['steps_per_s']:,.1f} "
                         f"| {u['samples_per_s']:,.0f} |")
        lines.append("")
    if r["skipped"]:
        lines += ["Skipped (time budget spent): " + "; ".join(r["skipped"]) + ".", ""]
    return "\n".join(lines) + "\n"


def ints(text):
    try:
        out = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers")
    if not out or any(x < 1 for x in out):
        raise argparse.ArgumentTypeError(f"{text!r}: expected positive integers")
    return out


def main(argv=None):
    p = argparse.ArgumentParser(prog="scripts/gpu-check", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=os.environ.get("OUT") or "gpu-check-out",
                   help="output directory for gpu-check.json and gpu-check.md [default: $OUT, else ./gpu-check-out]")
    p.add_argument("--device", default=None, help="torch device [default: cuda if available, else cpu]")
    p.add_argument("--quick", action="store_true", help="few iterations and small batches (a test run on a CPU)")
    p.add_argument("--only", default="decode,segmenter,update", help="comma-separated parts to run")
    p.add_argument("--fixture", default=str(FIXTURE), help="the decode fixture's manifest")
    p.add_argument("--seg-batches", type=ints, default=None, help="segmenter batch sizes [default: 1,4,16,32; quick: 1]")
    p.add_argument("--update-batches", type=ints, default=None, help="update batch sizes [default: the thesis' 32]")
    p.add_argument("--budget-s", type=float, default=420.0,
                   help="start no new measurement after this many seconds (the borrowed slot is 8 minutes)")
    args = p.parse_args(argv)
    parts = {x.strip() for x in args.only.split(",") if x.strip()}
    unknown = parts - {"decode", "segmenter", "update"}
    if unknown:
        p.error(f"--only: unknown part(s) {sorted(unknown)}; use decode, segmenter, update")
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: torch sees no CUDA device here")
    quick = args.quick
    budget = Budget(args.budget_s)
    clock = Clock(device)
    started = now()
    report = {"schema": "segdoom.gpu_check.v1", "quick": quick, "device": device_info(device)}

    def say(msg):
        print(f"[{now() - started:6.1f}s] {msg}", file=sys.stderr, flush=True)

    ok = True
    if "decode" in parts:
        try:
            fx = load_fixture(args.fixture)
        except (OSError, ValueError, KeyError, RuntimeError) as e:
            print(f"gpu-check: cannot read the decode fixture {args.fixture}: {e}", file=sys.stderr)
            return 2
        check = check_decode(fx, device, batch=64)
        say(f"decode check: {check['equal']}/{check['frames']} frames equal the Rust decode")
        ok &= check["ok"]
        batches = [32] if quick else [32, 256, 1024, 4096]
        report["decode"] = {
            "fixture": {k: fx["meta"][k] for k in ("source", "frames", "height", "width", "codec")},
            "check": check,
            "throughput": bench_decode(fx, device, clock, batches, 0 if quick else 10, 1 if quick else 50),
        }
        say("decode timed")
    if "segmenter" in parts:
        models = ["deeplabv3_mobilenet_v3_large", "deeplabv3_resnet101"]
        batches = args.seg_batches or ([1] if quick else [1, 4, 16, 32])
        precisions = ["fp32", "bf16"] if device.type == "cuda" else ["fp32"]
        # --quick (a test on a 2-core CPU) runs a quarter of the thesis
        # input: ResNet-101 takes seconds a frame there.
        size = (SEG_INPUT[0] // 2, SEG_INPUT[1] // 2) if quick else SEG_INPUT
        report["segmenter"] = bench_segmenter(device, clock, models, batches, precisions,
                                              1 if quick else 5, 0 if quick else 20, budget, size)
        say("segmenter timed")
    if "update" in parts:
        batches = args.update_batches or [PPO["batch"]]
        report["update"] = bench_update(device, clock, ["ss", "rgb_ss"], batches, ["sb3", "none"],
                                        0 if quick else 20, 1 if quick else 200,
                                        max(batches) * (2 if quick else 16), budget)
        say("update timed")
    report["skipped"] = budget.skipped
    report["seconds"] = now() - started
    report["finished"] = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    report["ok"] = bool(ok)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gpu-check.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "gpu-check.md").write_text(markdown(report))
    say(f"wrote {out / 'gpu-check.json'} and {out / 'gpu-check.md'}")
    if not ok:
        print("gpu-check: the device decode differs from the Rust codec (see gpu-check.json)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
