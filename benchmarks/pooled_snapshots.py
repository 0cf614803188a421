"""The learning curve of a pooled run: its seeds' snapshots merged and evaluated afterwards.

``ptl train ENV --seeds N --merge --set snapshot_minutes=M`` trains N seeds side by
side (one core each) and keeps ``seed<S>/snapshots/min<MMM>.zip`` every M minutes of
each run. This scores, at every minute that all seeds have a snapshot of, the merged
agent (:func:`~ptl_agents.checkpoints.merge_agents`, what ``--merge`` ships) and, with
``--single``, each seed alone, on ``--episodes`` held-out episodes (``--eval-seed``)
with the agents' evaluation planner, beside the hold pose, and says which points are
competent (:func:`~ptl_agents.competence.is_competent`: on the cube drop-free >= 0.8,
SR(score) >= 0.5 and a reward above the hold pose's).

    python benchmarks/pooled_snapshots.py evaluate RUN_FOLDER --env PTL-Cube-Big-v0
        [--episodes 20] [--eval-seed 2000] [--every 20] [--single] [--part 0/2]
    python benchmarks/pooled_snapshots.py report RUN_FOLDER --env PTL-Cube-Big-v0

``--part i/n`` evaluates every n-th minute from the i-th, so two processes share the
cores; each writes its own ``pooled-evaluations-*.json`` (finished points are kept: a
killed evaluation resumes). ``report`` writes ``pooled-results.md`` and
``pooled-curves.png`` into the run folder.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
from typing import Any


def _minutes(folder: pathlib.Path) -> dict[float, dict[str, pathlib.Path]]:
    """Each minute that every seed has a snapshot of, with the seeds' snapshots by the
    name of the seed's folder (``seed6``)."""
    from ptl_agents.run_callbacks import snapshot_files

    seeds = sorted(p for p in folder.glob("seed*") if (p / "snapshots").is_dir())
    if not seeds:
        raise SystemExit(f"{folder} holds no seed*/snapshots/: train with snapshot_minutes")
    per_seed = {seed.name: dict(snapshot_files(seed)) for seed in seeds}
    common = set.intersection(*(set(s) for s in per_seed.values()))
    return {m: {name: s[m] for name, s in per_seed.items()} for m in sorted(common)}


def _line(key: str, row: dict[str, Any]) -> str:
    return (f"{key}: reward {row['reward']:.1f} score {row['mean_final_score']:.3f} "
            f"SR(score) {row['success_rate_score']:.2f} drop-free "
            f"{row['drop_free_fraction']:.2f} competent {row['competent']}")  # fmt: skip


def evaluate(args: argparse.Namespace) -> None:
    import torch

    import ptl_gym  # noqa: F401  (registers the env ids)
    from ptl_agents.checkpoints import merge_agents
    from ptl_agents.competence import is_competent
    from ptl_agents.evaluation import evaluate_agents, hold_pose_row

    torch.set_num_threads(1)
    index, _, count = args.part.partition("/")
    index, count = int(index), int(count or 1)
    path = args.folder / f"pooled-evaluations-{args.eval_seed}-part{index}of{count}.json"
    done: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    hold_key = f"hold pose/{args.eval_seed}/{args.episodes}"
    if index == 0 and hold_key not in done:
        done[hold_key] = hold_pose_row(args.env, args.episodes, args.eval_seed)
        _write(path, done)
    hold = done.get(hold_key) or hold_pose_row(args.env, args.episodes, args.eval_seed)
    chosen = [(m, s) for m, s in _minutes(args.folder).items()
              if not (args.every and round(m) % args.every)]  # fmt: skip
    for minutes, snapshots in chosen[index::count]:
        agents = {"pooled": None, **(snapshots if args.single else {})}
        for label, agent in agents.items():
            key = f"{label}/{minutes:g}/{args.eval_seed}/{args.episodes}"
            if key in done:
                continue
            if agent is None:
                agent = merge_agents(list(snapshots.values()))
            row = evaluate_agents([agent], args.env, args.episodes, args.eval_seed,
                                  label=f"{label} {minutes:g} min",
                                  include_hold_pose=False)[0]  # fmt: skip
            row["competent"] = is_competent(row, hold, args.env)
            done[key] = row
            _write(path, done)
            print(_line(key, row), flush=True)


def _write(path: pathlib.Path, done: dict[str, Any]) -> None:
    temporary = path.with_suffix(".tmp")
    temporary.write_text(json.dumps(done, indent=1, default=float))
    os.replace(temporary, path)


#: What each task's curves show: the terms of its competence bar and the reward.
METRICS = {
    "cube": (("drop_free_fraction", "drop-free fraction"),
             ("success_rate_score", "SR(score): goal reached"), ("reward", "mean reward")),
    "baoding": (("drop_free_fraction", "drop-free fraction"),
                ("rotation_progress", "rotation progress"), ("reward", "mean reward")),
}  # fmt: skip


def report(args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ptl_agents.competence import GROUND_TRUTH_LEVELS, task_of

    metrics = METRICS[task_of(args.env)]
    done: dict[str, Any] = {}
    for part in sorted(args.folder.glob("pooled-evaluations-*.json")):
        done.update(json.loads(part.read_text()))
    holds = {k: v for k, v in done.items() if k.startswith("hold pose/")}
    curves: dict[tuple[str, str, str], list[tuple[float, dict]]] = {}
    for key, row in done.items():
        if not key.startswith("hold pose/"):
            label, minutes, seed, episodes = key.split("/")
            curves.setdefault((label, seed, episodes), []).append((float(minutes), row))
    shares = [(m, t.split(":")[0], ".2f") for m, t in metrics if m != "reward"]
    shares.sort(key=lambda column: column[0] == "drop_free_fraction")  # the last, as before
    columns = [("reward", "reward", ".1f"), ("mean_final_score", "mean final score", ".3f"),
               *shares]  # fmt: skip
    lines = [
        "| agent | eval seed (episodes) | minutes | env steps | "
        + " | ".join(title for _, title, _ in columns)
        + " | competent |",
        "|---|---|---|---|" + "---|" * len(columns) + "---|",
    ]
    for key, hold in holds.items():
        _, seed, episodes = key.split("/")
        cells = " | ".join(f"{hold[m]:{f}}" for m, _, f in columns)
        lines.append(f"| hold pose | {seed} ({episodes}) | 0 | 0 | {cells} | |")
    for (label, seed, episodes), points in sorted(curves.items()):
        for minutes, row in sorted(points, key=lambda p: p[0]):
            cells = " | ".join(f"{row[m]:{f}}" for m, _, f in columns)
            lines.append(f"| {label} | {seed} ({episodes}) | {minutes:g} | "
                         f"{row['datapoints']:.0f} | {cells} | {row['competent']} |")  # fmt: skip
    text = "\n".join([f"# {args.env}: snapshots of {args.folder.name}", "", *lines, ""])
    (args.folder / "pooled-results.md").write_text(text)
    print(text)
    fig, axes = plt.subplots(1, len(metrics), figsize=(5 * len(metrics), 4), squeeze=False)
    for (label, seed, _), points in sorted(curves.items()):
        points.sort(key=lambda p: p[0])
        for axis, (metric, title) in zip(axes[0], metrics, strict=True):
            axis.plot([m for m, _ in points], [r[metric] for _, r in points], marker="o",
                      label=f"{label}, eval seed {seed}",
                      linewidth=2 if label == "pooled" else 1)  # fmt: skip
            axis.set_xlabel("wall minutes of the run")
            axis.set_ylabel(title)
    for axis, (metric, _) in zip(axes[0], metrics, strict=True):
        for hold in holds.values():
            axis.axhline(hold[metric], color="grey", linestyle="--", label="hold pose")
        if args.env in GROUND_TRUTH_LEVELS:
            axis.axhline(GROUND_TRUTH_LEVELS[args.env][metric], color="black", linestyle=":",
                         label="simulator as the model")  # fmt: skip
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{args.env}: pooled snapshots on held-out episodes")
    fig.tight_layout()
    fig.savefig(args.folder / "pooled-curves.png", dpi=110)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    steps = parser.add_subparsers(dest="step", required=True)
    for name in ("evaluate", "report"):
        step = steps.add_parser(name)
        step.add_argument("folder", type=pathlib.Path, help="a ptl train --seeds N folder")
        step.add_argument("--env", required=True, help="the env the runs trained on")
    evaluator = steps.choices["evaluate"]
    evaluator.add_argument("--episodes", type=int, default=20)
    evaluator.add_argument("--eval-seed", type=int, default=2000, help="held-out: not 1000")
    evaluator.add_argument("--every", type=float, default=0, help="only minutes divisible by")
    evaluator.add_argument("--single", action="store_true", help="each seed alone as well")
    evaluator.add_argument("--part", default="0/1", help="i/n: every n-th minute from i")
    args = parser.parse_args(argv)
    (evaluate if args.step == "evaluate" else report)(args)


if __name__ == "__main__":
    main()
