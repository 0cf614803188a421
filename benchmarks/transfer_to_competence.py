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
        [--eval-seed 5000] [--output DIR]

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
COMPETENT = {"drop_free_fraction": 0.8, "rotation_progress": 0.5}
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
    from ptl_agents.runs import pin_one_thread, train_run, transfer_run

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
    from ptl_agents.runs import run_side_by_side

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


def _competent(row: dict[str, Any], hold: dict[str, Any]) -> bool:
    return (row["drop_free_fraction"] >= COMPETENT["drop_free_fraction"]
            and row["rotation_progress"] >= COMPETENT["rotation_progress"]
            and row["reward"] > hold["reward"])  # fmt: skip


def time_to_competence(points: list[tuple[float, bool]]) -> float | None:
    """The first snapshot's minutes that is competent while the next one is too."""
    points = sorted(points)
    for (minutes, ok), (_, next_ok) in zip(points, points[1:], strict=False):
        if ok and next_ok:
            return minutes
    return None


def evaluate(args: argparse.Namespace) -> None:
    import torch

    from ptl_agents.evaluation import evaluate_agents, hold_pose_row
    from ptl_agents.runs import snapshot_files

    torch.set_num_threads(1)
    path = args.output / EVALUATIONS_FILE
    done: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    key = f"hold pose/{args.eval_seed}/{args.episodes}"
    if key not in done:
        done[key] = hold_pose_row(args.target, args.episodes, args.eval_seed)
    hold = done[key]
    folders = sorted(p.parent.parent for p in args.output.glob("*/seed*/snapshots/min*.zip"))
    for folder in dict.fromkeys(folders):
        row, seed = folder.parent.name, folder.name
        for minutes, snapshot in snapshot_files(folder):
            if args.every and round(minutes) % args.every:
                continue
            key = f"{row}/{seed}/{minutes:g}/{args.eval_seed}/{args.episodes}"
            if key in done:
                continue
            result = evaluate_agents([snapshot], args.target, args.episodes, args.eval_seed,
                                     label=f"{row} {seed} {minutes:g} min",
                                     include_hold_pose=False)[0]  # fmt: skip
            result["competent"] = _competent(result, hold)
            done[key] = result
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(done, indent=1, default=float))
            os.replace(tmp, path)  # a killed evaluation keeps what it finished
            print(f"{key}: reward {result['reward']:.1f} drop-free "
                  f"{result['drop_free_fraction']:.2f} rotation "
                  f"{result['rotation_progress']:.2f} steps {result['datapoints']:.0f}",
                  flush=True)  # fmt: skip
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(done, indent=1, default=float))
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="step", required=True)
    for name in ("train", "evaluate"):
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
    evaluator.add_argument("--eval-seed", type=int, default=5000)
    evaluator.add_argument(
        "--every", type=int, default=0, help="evaluate only snapshots at multiples of these minutes"
    )
    args = parser.parse_args(argv)
    train(args) if args.step == "train" else evaluate(args)


if __name__ == "__main__":
    main()
