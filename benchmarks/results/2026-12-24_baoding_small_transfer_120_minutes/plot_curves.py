"""The figure of docs/results.md: each row's pooled snapshots (thick) and single seeds (thin)
against wall minutes and target steps, beside the hold pose and the simulator as the model.

    python plot_curves.py RUNS/ttc_seeds OUTPUT.png
"""

import json
import pathlib
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from ptl_agents.competence import GROUND_TRUTH_LEVELS

ENV = "PTL-Baoding-Small-v0"
METRICS = (("drop_free_fraction", "drop-free fraction"),
           ("rotation_progress", "rotation progress"), ("reward", "mean reward"))  # fmt: skip
COLORS = {"ptl": "tab:blue", "scratch": "tab:orange"}


def curves(root: pathlib.Path) -> dict[tuple[str, str], list[dict]]:
    found: dict[tuple[str, str], list[dict]] = {}
    hold = None
    for row in COLORS:
        done: dict = {}
        for part in (root / row).glob("pooled-evaluations-*.json"):
            done.update(json.loads(part.read_text()))
        for key, value in done.items():
            if key.startswith("pooled/"):
                found.setdefault((row, "pooled"), []).append(
                    {**value, "minutes": float(key.split("/")[1])}
                )
            elif key.startswith("hold pose/"):
                hold = value
        for seed in sorted((root / row).glob("seed*")):
            for score in (seed / "snapshots").glob("min*.eval-2000x20.json"):
                minutes = float(score.name.split(".")[0][3:])
                found.setdefault((row, seed.name), []).append(
                    {**json.loads(score.read_text()), "minutes": minutes}
                )
    return found, hold


def main(root: str, output: str) -> None:
    found, hold = curves(pathlib.Path(root))
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for (row, label), points in sorted(found.items()):
        points.sort(key=lambda p: p["minutes"])
        pooled = label == "pooled"
        for line, x in zip(axes, ("minutes", "datapoints"), strict=True):
            for axis, (metric, title) in zip(line, METRICS, strict=True):
                axis.plot([p[x] for p in points], [p[metric] for p in points], color=COLORS[row],
                          linewidth=2.5 if pooled else 0.8, alpha=1.0 if pooled else 0.5,
                          marker="o" if pooled else None,
                          label=f"{row}, {'two seeds pooled' if pooled else label}")  # fmt: skip
                axis.set_xlabel("wall minutes" if x == "minutes" else "target env steps")
                axis.set_ylabel(title)
    for line in axes:
        for axis, (metric, _) in zip(line, METRICS, strict=True):
            axis.axhline(hold[metric], color="grey", linestyle="--", label="hold pose")
            axis.axhline(GROUND_TRUTH_LEVELS[ENV][metric], color="black", linestyle=":",
                         label="simulator as the model")  # fmt: skip
    axes[0][2].set_ylim(-300, 10)
    axes[1][2].set_ylim(-300, 10)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{ENV}: PTL against scratch, 20 held-out episodes a point (eval seed 2000)")
    fig.tight_layout()
    fig.savefig(output, dpi=100)


if __name__ == "__main__":
    main(*sys.argv[1:3])
