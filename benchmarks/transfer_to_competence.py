"""Transfer to competence: wall minutes each method needs to a competent target agent.

The protocol of the transfer tables at CPU scale (docs/transfer.md): each row
(a transfer method and its source-data selection, or scratch) trains one run per
seed, side by side, one torch thread per core, for up to ``--minutes`` wall minutes
of everything the run does (collection, planning, training). Every
``--snapshot-minutes`` the run keeps a copy of its agent
(``<row>/seed<N>/snapshots/min<MMM>.zip``). ``evaluate`` then scores the snapshots
afterwards on ``--episodes`` held-out episodes of the target (``--eval-seed``) with
the agents' evaluation planner, beside the hold pose, so the evaluation's time is
not in the run's minutes. A snapshot is competent at drop-free >= 0.8, rotation
progress >= 0.5 and a mean reward above the hold pose's; time to competence is the
first competent snapshot whose next one is competent too.

    python benchmarks/transfer_to_competence.py train --rows ptl,scratch --seeds 1
        [--first-seed 1] [--minutes 120] [--snapshot-minutes 10] [--preset cpu_float32]
        [--source baoding-big] [--target PTL-Baoding-Small-v0] [--output DIR]
    python benchmarks/transfer_to_competence.py evaluate [--every 30] [--episodes 20]
        [--eval-seed 2000] [--output DIR] [--extra LABEL=AGENT.zip ...] [--rows a,b]
    python benchmarks/transfer_to_competence.py report [--output DIR]

``--extra`` evaluates agents that train nowhere here (the source zero-shot) on the
same episodes; ``report`` writes ``results.md`` (every snapshot, each row's time to
competence) and ``curves.png`` (drop-free, rotation and reward against wall minutes
and target steps, the hold pose and the ground-truth planner as levels).

Both steps resume: a killed run continues from its last checkpoint with what is left
of its minutes, and finished evaluations are kept in ``evaluations.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
from typing import Any

ROWS: dict[str, tuple[str, str]] = {
    "scratch": ("scratch", "none"),
    "finetune": ("finetune", "priority"),
    "pnn": ("pnn", "priority"),
    "ptl": ("ptl", "priority"),
    "ptl_uniform": ("ptl", "uniform"),
    "ptl_no_selection": ("ptl", "none"),
}
EVALUATIONS_FILE = "evaluations.json"


def _commit() -> str:
    try:
        here = pathlib.Path(__file__).parent
        done = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=here)  # fmt: skip
        return done.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _train_cell(row: str, seed: int, args: dict[str, Any]) -> dict[str, Any]:
    import ptl_gym  # noqa: F401  (a fresh worker process registers the env ids)
    from ptl_agents import config as cfg
    from ptl_agents.pretrained import is_pretrained_name, pretrained_files
    from ptl_agents.runs import train_run, transfer_run
    from ptl_agents.side_by_side import pin_one_thread

    pin_one_thread()
    config = cfg.resolve(args["preset"], None, args["overrides"])
    config.update(seed=seed, minutes=args["minutes"], snapshot_minutes=args["snapshot_minutes"],
                  total_timesteps=10**9)  # fmt: skip
    folder = pathlib.Path(args["output"]) / row / f"seed{seed}"
    method, selection = ROWS[row]
    if method == "scratch":
        agent = train_run(args["target"], config, folder, log=print)
    else:
        source, buffer = args["source"], args["source_buffer"]
        if is_pretrained_name(source):
            files = pretrained_files(source)
            source, buffer = str(files["agent"]), buffer or str(files.get("buffer"))
        agent = transfer_run(source, args["target"], config, folder, method=method,
                             selection=selection, source_buffer=buffer, log=print)  # fmt: skip
    return {"row": row, "seed": seed, "steps": agent.num_timesteps,
            "minutes": agent.training_seconds / 60.0}  # fmt: skip


def train(args: argparse.Namespace) -> None:
    from ptl_agents.side_by_side import run_side_by_side

    rows = args.rows.split(",")
    for row in rows:
        if row not in ROWS:
            raise SystemExit(f"unknown row {row!r}; choose among {sorted(ROWS)}")
    args.output.mkdir(parents=True, exist_ok=True)
    record = {"commit": _commit(), "argv": sys.argv[1:]}
    with open(args.output / "commands.jsonl", "a") as log:
        log.write(json.dumps(record) + "\n")
    settings = {"preset": args.preset, "overrides": args.set, "minutes": args.minutes,
                "snapshot_minutes": args.snapshot_minutes, "output": str(args.output),
                "target": args.target, "source": args.source,
                "source_buffer": args.source_buffer}  # fmt: skip
    tasks = [(row, seed, settings) for row in rows
             for seed in range(args.first_seed, args.first_seed + args.seeds)]  # fmt: skip
    for result in run_side_by_side(_train_cell, tasks, args.workers):
        print(json.dumps(result))


def evaluate(args: argparse.Namespace) -> None:
    import torch

    from ptl_agents.competence import is_competent
    from ptl_agents.evaluation import evaluate_agents, hold_pose_row
    from ptl_agents.run_callbacks import snapshot_files

    torch.set_num_threads(1)
    # one file per evaluating process, so that two can run side by side (--rows)
    part = f"-{args.rows.replace(',', '-')}" if args.rows else ""
    part += f"-from{args.from_minutes:g}" if args.from_minutes else ""
    path = args.output / EVALUATIONS_FILE.replace(".json", f"{part}.json")
    done: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    key = f"hold pose/{args.eval_seed}/{args.episodes}"
    if key not in done:
        done[key] = hold_pose_row(args.target, args.episodes, args.eval_seed)
    hold = done[key]
    folders = sorted(p.parent.parent for p in args.output.glob("*/seed*/snapshots/min*.zip"))
    for folder in dict.fromkeys(folders):
        row, seed = folder.parent.name, folder.name
        if args.rows and row not in args.rows.split(","):
            continue
        for minutes, snapshot in snapshot_files(folder):
            if (args.every and round(minutes) % args.every) or minutes < args.from_minutes:
                continue
            key = f"{row}/{seed}/{minutes:g}/{args.eval_seed}/{args.episodes}"
            if key in done:
                continue
            result = evaluate_agents([snapshot], args.target, args.episodes, args.eval_seed,
                                     label=f"{row} {seed} {minutes:g} min",
                                     include_hold_pose=False)[0]  # fmt: skip
            result["competent"] = is_competent(result, hold, args.target)
            done[key] = result
            _write(path, done)  # a killed evaluation keeps what it finished
            print(f"{key}: reward {result['reward']:.1f} drop-free "
                  f"{result['drop_free_fraction']:.2f} rotation "
                  f"{result['rotation_progress']:.2f} steps {result['datapoints']:.0f}",
                  flush=True)  # fmt: skip
    for text in args.extra:
        label, _, agent = text.partition("=")
        key = f"{label}/-/0/{args.eval_seed}/{args.episodes}"
        if key not in done:
            result = evaluate_agents([agent], args.target, args.episodes, args.eval_seed,
                                     label=label, include_hold_pose=False)[0]  # fmt: skip
            result["competent"] = is_competent(result, hold, args.target)
            done[key] = result
            print(f"{key}: reward {result['reward']:.1f} drop-free "
                  f"{result['drop_free_fraction']:.2f} rotation "
                  f"{result['rotation_progress']:.2f}", flush=True)  # fmt: skip
    _write(path, done)


def _write(path: pathlib.Path, done: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(done, indent=1, default=float))
    os.replace(tmp, path)


#: The simulator as the model on PTL-Baoding-Small-v0 (docs/results.md: MPPI N=200,
#: H=7, PDDM's kappa 20 / sigma 0.9 / beta 0.6, 3 episodes): the ceiling's level.
GROUND_TRUTH_SMALL = {"reward": -9.0, "drop_free_fraction": 1.0, "rotation_progress": 0.95}
METRICS = (("drop_free_fraction", "drop-free fraction"), ("rotation_progress", "rotation progress"),
           ("reward", "mean reward"))  # fmt: skip


def report(args: argparse.Namespace) -> None:
    """``results.md`` and ``curves.png`` from ``evaluations.json``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ptl_agents.competence import lasting_competence

    done: dict[str, Any] = {}
    for part in sorted(args.output.glob(EVALUATIONS_FILE.replace(".json", "*.json"))):
        done.update(json.loads(part.read_text()))
    holds = {k: v for k, v in done.items() if k.startswith("hold pose/")}
    curves: dict[tuple[str, str], list[tuple[float, dict]]] = {}
    extras = []
    for key, row in done.items():
        if key.startswith("hold pose/"):
            continue
        name, seed, minutes, *_ = key.split("/")
        if seed == "-":
            extras.append((name, row))
        else:
            curves.setdefault((name, seed), []).append((float(minutes), row))
    lines = ["| row | seed | minutes | target steps | reward | score | drop-free | rotation | "
             "competent |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for label, row in [*((h["label"], h) for h in holds.values()), *extras]:
        lines.append(f"| {label} | | 0 | 0 | {row['reward']:.1f} | "
                     f"{row['mean_final_score']:.3f} | {row['drop_free_fraction']:.2f} | "
                     f"{row['rotation_progress']:.2f} | {row.get('competent', '')} |")  # fmt: skip
    summary = [
        "| row | seed | time to competence (min) | snapshots evaluated |",
        "|---|---|---|---|",
    ]
    for (name, seed), points in sorted(curves.items()):
        points.sort(key=lambda p: p[0])
        for minutes, row in points:
            lines.append(f"| {name} | {seed} | {minutes:g} | {row['datapoints']:.0f} | "
                         f"{row['reward']:.1f} | {row['mean_final_score']:.3f} | "
                         f"{row['drop_free_fraction']:.2f} | {row['rotation_progress']:.2f} | "
                         f"{row['competent']} |")  # fmt: skip
        reached = lasting_competence([(m, r["competent"]) for m, r in points])
        summary.append(f"| {name} | {seed} | {'not reached' if reached is None else reached} | "
                       f"{len(points)} |")  # fmt: skip
    text = "\n".join(["# Transfer to competence", "", *summary, "", *lines, ""])
    (args.output / "results.md").write_text(text)
    print(text)
    fig, axes = plt.subplots(2, len(METRICS), figsize=(5 * len(METRICS), 7.5), squeeze=False)
    for (name, seed), points in sorted(curves.items()):
        for column, (x_key, x_label) in enumerate((("minutes", "wall minutes of the run"),
                                                   ("steps", "target env steps"))):  # fmt: skip
            for axis, (metric, title) in zip(axes[column], METRICS, strict=True):
                xs = [m if x_key == "minutes" else r["datapoints"] for m, r in points]
                axis.plot(xs, [r[metric] for _, r in points], marker="o",
                          label=f"{name} {seed}")  # fmt: skip
                axis.set_xlabel(x_label)
                axis.set_ylabel(title)
    for axis_row in axes:
        for axis, (metric, _) in zip(axis_row, METRICS, strict=True):
            for hold in holds.values():
                axis.axhline(hold[metric], color="grey", linestyle="--", label="hold pose")
            axis.axhline(GROUND_TRUTH_SMALL[metric], color="black", linestyle=":",
                         label="simulator as the model")  # fmt: skip
            for label, row in extras:
                axis.axhline(row[metric], color="tab:purple", linestyle="-.", label=label)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{args.target}: snapshots evaluated on held-out episodes")
    fig.tight_layout()
    fig.savefig(args.output / "curves.png", dpi=110)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="step", required=True)
    for name in ("train", "evaluate", "report"):
        step = sub.add_parser(name)
        step.add_argument("--output", type=pathlib.Path,
                          default=pathlib.Path("runs/transfer_to_competence"))  # fmt: skip
        step.add_argument("--target", default="PTL-Baoding-Small-v0")
    trainer = sub.choices["train"]
    trainer.add_argument("--rows", default="ptl,scratch")
    trainer.add_argument("--seeds", type=int, default=2)
    trainer.add_argument("--first-seed", type=int, default=1)
    trainer.add_argument("--minutes", type=float, default=120.0)
    trainer.add_argument("--snapshot-minutes", type=float, default=10.0)
    trainer.add_argument("--preset", default="cpu_float32")
    trainer.add_argument("--source", default="baoding-big")
    trainer.add_argument("--source-buffer", default=None)
    trainer.add_argument("--workers", type=int, default=None)
    trainer.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    evaluator = sub.choices["evaluate"]
    evaluator.add_argument("--episodes", type=int, default=20)
    evaluator.add_argument("--rows", default="", help="evaluate only these rows' snapshots")
    evaluator.add_argument("--from-minutes", type=float, default=0.0,
                           help="evaluate only snapshots from these minutes on (a second "
                                "evaluator beside a first)")  # fmt: skip
    evaluator.add_argument("--eval-seed", type=int, default=2000)
    evaluator.add_argument(
        "--every", type=int, default=0, help="evaluate only snapshots at multiples of these minutes"
    )
    evaluator.add_argument("--extra", action="append", default=[], metavar="LABEL=AGENT",
                           help="also evaluate this agent (e.g. the source zero-shot)")  # fmt: skip
    args = parser.parse_args(argv)
    {"train": train, "evaluate": evaluate, "report": report}[args.step](args)


if __name__ == "__main__":
    main()
