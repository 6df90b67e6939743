"""The figures of `segdoom report`: box-and-whisker plots per map and a grid of heatmaps.

Usage: python report.py SPEC.json

SPEC.json (written by segdoom report) holds:
  boxes: [{map, title, out, series: [{label, kind: bots|gt|rt, values, thesis_mean}]}]
  heatmaps: {out, rows: [label], cols: [label], cells: [[PNG path or null]]}

Box plots follow the thesis' fig:eval-box: one box per agent and input (GTSS,
RTSS) and the bots, the mean in parentheses in each label; the thesis' mean,
where it has one, is a diamond. The heatmap panels are drawn by segdoom
(eplog's thesis heatmap); this only lays them out with titles. A figure with
no data is still written, saying so, so the report's links never break.
"""

import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402

COLOURS = {"bots": "tab:gray", "gt": "tab:blue", "rt": "tab:orange"}


def box_figure(spec):
    series = spec["series"]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(series) + 2), 4.5))
    if not series:
        ax.text(0.5, 0.5, "no evaluations for this map", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
    else:
        values = [s["values"] for s in series]
        means = [sum(v) / len(v) if v else float("nan") for v in values]
        labels = [f"{s['label']}\n({m:.2f})" for s, m in zip(series, means)]
        parts = ax.boxplot(values, patch_artist=True, showmeans=False)
        ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=8)
        for patch, s in zip(parts["boxes"], series):
            patch.set_facecolor(COLOURS.get(s["kind"], "tab:green"))
            patch.set_alpha(0.5)
        xs = list(range(1, len(series) + 1))
        ax.scatter(xs, means, marker="o", color="black", s=18, zorder=3, label="our mean")
        thesis = [(x, s["thesis_mean"]) for x, s in zip(xs, series) if s.get("thesis_mean") is not None]
        if thesis:
            ax.scatter([x for x, _ in thesis], [t for _, t in thesis], marker="D", color="tab:red", s=30,
                       zorder=3, label="thesis mean")
        n = max(len(v) for v in values)
        ax.set_ylabel("frags per episode")
        ax.grid(axis="y", alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
        ax.set_title(f"{spec['title']} (up to {n} episodes a box)")
    fig.tight_layout()
    fig.savefig(spec["out"], dpi=100)
    plt.close(fig)


def heatmap_grid(spec):
    rows, cols, cells = spec["rows"], spec["cols"], spec["cells"]
    if not rows or not cols:
        fig, ax = plt.subplots(figsize=(6, 3))
        ax.text(0.5, 0.5, "no recordings with positions", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        fig.tight_layout()
    else:
        fig, axes = plt.subplots(len(rows), len(cols), figsize=(3.6 * len(cols), 3.2 * len(rows)), squeeze=False)
        for r, row in enumerate(rows):
            for c, col in enumerate(cols):
                ax = axes[r][c]
                ax.set_xticks([])
                ax.set_yticks([])
                path = cells[r][c] if r < len(cells) and c < len(cells[r]) else None
                if path:
                    ax.imshow(mpimg.imread(path))
                else:
                    ax.text(0.5, 0.5, "no recording", ha="center", va="center", transform=ax.transAxes)
                if r == 0:
                    ax.set_title(col, fontsize=9)
                if c == 0:
                    ax.set_ylabel(row, fontsize=9)
        fig.suptitle("Positional density heatmaps (disk of radius 10, intensity max(0, 10 - d) per visit)")
        # Room above the column titles for the suptitle.
        fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / len(rows) / 3.2))
    fig.savefig(spec["out"], dpi=100)
    plt.close(fig)


def main():
    with open(sys.argv[1]) as f:
        spec = json.load(f)
    for b in spec["boxes"]:
        box_figure(b)
        print(b["out"])
    heatmap_grid(spec["heatmaps"])
    print(spec["heatmaps"]["out"])


if __name__ == "__main__":
    main()
