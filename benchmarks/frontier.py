"""The drop/rotation frontier: every evaluated model of some result folders on one plot.

Each learning-speed run's last point (``points.json``: the evaluation planner on the
benchmark episodes) and each ``ptl evaluate`` table kept beside it (``evaluate/*.md``:
the same models planned otherwise, or on held-out episodes) becomes one point,
drop-free fraction against rotation progress. A table is matched to its model by
env steps (the table's ``datapoints`` column equals the run's ``env_steps``), so the
training row and the seed come from the run, and the planning from the table's
file name (``seed0_kappa15.md`` or ``training_n_200_kappa15.md``: ``kappa15``).

The question it answers: does a lever move the frontier (more rotation at the same
drop-free fraction), or only move a model along it? The issue's bar (rotation >= 0.5
at drop-free >= 0.8) is shaded, and the hold pose sits at (1.0, 0.0).

    python benchmarks/frontier.py benchmarks/results/2026-12-18_baoding_big_... [more folders]
        [--output DIR]

Writes ``frontier.csv`` (one line per point), ``frontier.md`` (the mean over seeds per
training row and planning, where every seed of the row has that planning) and
``frontier.png`` to ``--output`` (default ``runs/frontier``).
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import re
from collections import defaultdict
from dataclasses import asdict, dataclass

from ptl_agents.evaluation import HOLD_POSE_LABEL

#: The bar of issue 10: rotation progress and drop-free fraction a model must reach.
BAR_ROTATION, BAR_DROP_FREE = 0.5, 0.8
EVALUATION_PLANNER = "evaluation"
#: The measures each point carries, as ``points.json`` and the evaluation tables name them.
METRICS = ("drop_free_fraction", "rotation_progress", "reward", "mean_final_score")


@dataclass(frozen=True)
class FrontierPoint:
    """One model under one planning: where it sits between drops and rotation."""

    row: str
    seed: int
    planning: str
    env_steps: int
    drop_free_fraction: float
    rotation_progress: float
    reward: float
    mean_final_score: float
    source: str

    @classmethod
    def from_metrics(
        cls, row: str, seed: int, planning: str, env_steps: int, metrics: dict, source: str
    ) -> FrontierPoint:
        """A point whose :data:`METRICS` are read (as floats) from ``metrics``."""
        values = {key: float(metrics[key]) for key in METRICS}
        return cls(row, seed, planning, env_steps, **values, source=source)


def read_markdown_table(path: pathlib.Path) -> list[dict[str, str]]:
    """The rows of the first pipe table in ``path``, as dicts keyed by its header."""
    lines = [line.strip() for line in path.read_text().splitlines()]
    table = [line for line in lines if line.startswith("|")]
    if len(table) < 2:
        raise ValueError(f"{path} holds no Markdown table")

    def cells(line: str) -> list[str]:
        return [cell.strip() for cell in line.strip("|").split("|")]

    header = cells(table[0])
    return [dict(zip(header, cells(line), strict=True)) for line in table[2:]]


def run_points(folder: pathlib.Path) -> list[FrontierPoint]:
    """The last point of every ``points.json`` under ``folder``."""
    points = []
    for path in sorted(folder.rglob("points.json")):
        runs = json.loads(path.read_text())["points"]
        if not runs:
            continue
        last = max(runs, key=lambda point: point["training_minutes"])
        points.append(
            FrontierPoint.from_metrics(
                last["row"],
                int(last["seed"]),
                EVALUATION_PLANNER,
                int(last["env_steps"]),
                last,
                str(path),
            )  # fmt: skip
        )
    return points


def planning_name(stem: str, row: str) -> str:
    """``seed0_kappa15`` or ``<row>_kappa15`` -> ``kappa15``."""
    if stem.startswith(f"{row}_"):
        return stem[len(row) + 1 :]
    return re.sub(r"^seed\d+_", "", stem)


def evaluated_points(folder: pathlib.Path, runs: list[FrontierPoint]) -> list[FrontierPoint]:
    """Every ``evaluate/*.md`` table under ``folder``, matched to its run by env steps."""
    by_steps = {run.env_steps: run for run in runs}
    points = []
    for path in sorted(folder.rglob("evaluate/*.md")):
        for line in read_markdown_table(path):
            if line["row"] == HOLD_POSE_LABEL:
                continue
            steps = int(float(line["datapoints"]))
            run = by_steps.get(steps)
            if run is None:
                raise ValueError(
                    f"{path}: no run in {folder} has {steps} env steps; the tables must sit "
                    f"beside the points.json of the models they evaluate"
                )
            planning = planning_name(path.stem, run.row)
            points.append(
                FrontierPoint.from_metrics(run.row, run.seed, planning, steps, line, str(path))
            )
    return points


def collect(folders: list[pathlib.Path]) -> list[FrontierPoint]:
    """Every run's last point and every evaluation table in ``folders``."""
    points: list[FrontierPoint] = []
    for folder in folders:
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder} is not a results folder")
        runs = run_points(folder)
        if not runs:
            raise ValueError(f"{folder} holds no points.json")
        points += runs + evaluated_points(folder, runs)
    return points


def seed_means(points: list[FrontierPoint]) -> list[dict[str, float | str | int]]:
    """Per training row and planning, the mean over the row's seeds (all of them only)."""
    seeds_of_row: dict[str, set[int]] = defaultdict(set)
    groups: dict[tuple[str, str], list[FrontierPoint]] = defaultdict(list)
    for point in points:
        seeds_of_row[point.row].add(point.seed)
        groups[point.row, point.planning].append(point)
    means = []
    for (row, planning), group in sorted(groups.items()):
        if sorted(point.seed for point in group) != sorted(seeds_of_row[row]):
            continue  # a planning not measured on every seed (or twice on one)
        means.append(
            {
                "row": row,
                "planning": planning,
                "seeds": len(group),
                **{
                    key: sum(getattr(point, key) for point in group) / len(group)
                    for key in ("env_steps", *METRICS)
                },
            }
        )
    return means


def write_outputs(points: list[FrontierPoint], output: pathlib.Path) -> None:
    """``frontier.csv``, ``frontier.md`` and ``frontier.png`` in ``output``."""
    output.mkdir(parents=True, exist_ok=True)
    with open(output / "frontier.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(asdict(points[0])))
        writer.writeheader()
        writer.writerows(asdict(point) for point in points)
    means = seed_means(points)
    lines = [
        "| training row | planning | seeds | env steps | reward | mean final score | "
        "drop-free | rotation |",
        "|---|---|---|---|---|---|---|---|",
    ]
    lines += [
        f"| `{m['row']}` | {m['planning']} | {m['seeds']} | {m['env_steps']:,.0f} | "
        f"{m['reward']:.1f} | {m['mean_final_score']:.3f} | {m['drop_free_fraction']:.3f} | "
        f"{m['rotation_progress']:.3f} |"
        for m in means
    ]
    (output / "frontier.md").write_text("\n".join(lines) + "\n")
    plot(points, output / "frontier.png")


def plot(points: list[FrontierPoint], path: pathlib.Path) -> None:
    """Drop-free fraction against rotation, colour by training row, marker by planning."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted({point.row for point in points})
    plannings = sorted({point.planning for point in points})
    markers = "osD^vx+P*<>hX"
    colours = plt.get_cmap("tab10")
    fig, ax = plt.subplots(figsize=(10.5, 6))
    ax.fill_between([BAR_DROP_FREE, 1.02], BAR_ROTATION, 1.0, color="green", alpha=0.12,
                    label="the bar (rotation >= 0.5, drop-free >= 0.8)")  # fmt: skip
    ax.scatter([1.0], [0.0], color="black", marker="s", s=60, label="hold pose")
    for point in points:
        ax.scatter(
            point.drop_free_fraction,
            point.rotation_progress,
            color=colours(rows.index(point.row) % 10),
            marker=markers[plannings.index(point.planning) % len(markers)],
            s=45,
        )
    for i, row in enumerate(rows):
        ax.scatter([], [], color=colours(i % 10), marker="o", label=f"trained: {row}")
    for i, planning in enumerate(plannings):
        ax.scatter([], [], color="grey", marker=markers[i % len(markers)], label=planning)
    top = max(BAR_ROTATION + 0.1, max(point.rotation_progress for point in points) + 0.05)
    ax.set(xlim=(min(point.drop_free_fraction for point in points) - 0.05, 1.02),
           ylim=(-0.02, top), xlabel="drop-free fraction (20 episodes)",
           ylabel="rotation progress", title="Each model under each planning")  # fmt: skip
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """Command line: the folders to read and where to write."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=pathlib.Path,
                        help="result folders: points.json files, evaluate/*.md")  # fmt: skip
    parser.add_argument("--output", type=pathlib.Path, default=pathlib.Path("runs/frontier"))
    args = parser.parse_args(argv)
    points = collect(args.folders)
    write_outputs(points, args.output)
    print((args.output / "frontier.md").read_text())
    print(f"{len(points)} points; wrote {args.output}/frontier.csv, frontier.md, frontier.png")


if __name__ == "__main__":
    main()
