"""Frags per episode over training against a random policy's (segdoom train).

Usage: python frags.py RUN_DIR [OUT.png]

Reads RUN_DIR/episodes.csv (one row per training episode, written by the
learner) and, when present, RUN_DIR/baseline-random.csv (episodes of a random
policy, written by `segdoom eval --random`), and draws frags per episode
against environment steps: each episode as a dot, a rolling mean, and the
random policy's mean with its 95 % interval as a band.
"""

import csv
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read(path):
    with open(path, newline="") as f:
        return [
            {k: float(v) if k != "actor" else v for k, v in row.items()}
            for row in csv.DictReader(f)
        ]


def rolling(values, window):
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def main():
    run_dir = Path(sys.argv[1])
    out = Path(sys.argv[2]) if len(sys.argv) > 2 else run_dir / "frags.png"
    episodes = read(run_dir / "episodes.csv")
    baseline_path = run_dir / "baseline-random.csv"
    baseline = read(baseline_path) if baseline_path.exists() else []

    fig, (ax, ax_ret) = plt.subplots(1, 2, figsize=(12, 4.5))
    steps = [e["time/total_timesteps"] for e in episodes]
    frags = [e["frags"] for e in episodes]
    returns = [e["return"] for e in episodes]
    window = max(1, min(20, len(episodes) // 5 or 1))
    if episodes:
        ax.scatter(steps, frags, s=8, alpha=0.3, color="tab:blue", label="training episode")
        ax.plot(steps, rolling(frags, window), color="tab:blue", lw=2,
                label=f"training, mean of last {window}")
        ax_ret.scatter(steps, returns, s=8, alpha=0.3, color="tab:green")
        ax_ret.plot(steps, rolling(returns, window), color="tab:green", lw=2)
    if baseline:
        b = [e["frags"] for e in baseline]
        m = sum(b) / len(b)
        sd = math.sqrt(sum((x - m) ** 2 for x in b) / max(1, len(b) - 1))
        half = 1.96 * sd / math.sqrt(len(b))
        ax.axhline(m, color="tab:red", lw=2, label=f"random policy ({len(b)} episodes): {m:.2f}")
        ax.axhspan(m - half, m + half, color="tab:red", alpha=0.15)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("frags per episode")
    ax.set_title("Frags per 150 s deathmatch episode")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax_ret.set_xlabel("environment steps")
    ax_ret.set_ylabel("return per episode")
    ax_ret.set_title("Shaped return (training reward)")
    ax_ret.grid(alpha=0.3)
    fig.suptitle(f"{run_dir.name}: {len(episodes)} training episodes")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    print(out)


if __name__ == "__main__":
    main()
