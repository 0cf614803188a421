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
        [--source baoding-big] [--source-members 0,1,2|all] [--target PTL-Baoding-Small-v0]
        [--output DIR]
    python benchmarks/transfer_to_competence.py evaluate [--episodes 20] [--eval-seed 2000]
        [--workers 2] [--output DIR] [--extra LABEL=AGENT.zip ...] [--rows a,b]
        [--pooled-every 2]
    python benchmarks/transfer_to_competence.py report [--output DIR] [--pooled-every 2]

From a shipped source the transfer rows are built on its first run's members
(``--source-members``, default :data:`~ptl_agents.tables.SHIPPED_SOURCE_MEMBERS`), as
the measured rows were (from that run's own file). Each row's seeds are also pooled
in pairs (``pooled/<row>/seed<a>+<b>/``, scored as the row ``<row>, pooled``) at every
``--pooled-every``-th snapshot and at the snapshots between that their time to
competence depends on, as ``ptl experiment`` does. ``--extra`` evaluates agents that
train nowhere here (the source zero-shot) on the same episodes; ``report`` writes
``results.md`` (each row's time to competence, every snapshot) and ``curves.png``
(drop-free, the task's progress measure and reward against wall minutes and target
steps, the hold pose, the extras and, where measured, the ground-truth planner as
levels). The cube is judged by its own bar (the goal
reached in half the episodes instead of the rotation; :mod:`ptl_agents.competence`).

Both steps resume: a killed run continues from its last checkpoint with what is left
of its minutes; each snapshot's score is kept beside it
(:mod:`ptl_agents.snapshot_evaluation`), and each extra agent's beside its copy in
``extras/``. Results recorded before 2026-12-24 were
scored by an earlier form of this step (``evaluations*.json`` keyed by row/seed/minute).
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


def _commit() -> str:
    try:
        here = pathlib.Path(__file__).parent
        done = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=here)  # fmt: skip
        return done.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def source_members(source: str, given: str) -> list[int] | None:
    """The members the targets are built on: ``given`` ("K,K,..." or "all"), or by
    default a shipped source's first run (:data:`~ptl_agents.tables.SHIPPED_SOURCE_MEMBERS`)
    and all members of a source given by path."""
    from ptl_agents.tables import shipped_source_members

    if given == "all":
        return None
    if given:
        return [int(k) for k in given.split(",")]
    members = shipped_source_members(source, "ptl")
    return None if members is None else list(members)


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
        members = source_members(source, args["source_members"])
        if is_pretrained_name(source):
            files = pretrained_files(source)
            source, buffer = str(files["agent"]), buffer or str(files.get("buffer"))
        agent = transfer_run(source, args["target"], config, folder, method=method,
                             selection=selection, source_buffer=buffer, log=print,
                             source_members=members)  # fmt: skip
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
                "source_buffer": args.source_buffer,
                "source_members": args.source_members}  # fmt: skip
    tasks = [(row, seed, settings) for row in rows
             for seed in range(args.first_seed, args.first_seed + args.seeds)]  # fmt: skip
    for result in run_side_by_side(_train_cell, tasks, args.workers):
        print(json.dumps(result))


def _at_least_zero(text: str) -> int:
    """``--pooled-every``: a whole number >= 0 (0: the seeds are not pooled)."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (0: not pooled), got {value}")
    return value


def _cells(output: pathlib.Path, rows: str) -> list[tuple[str, int, pathlib.Path]]:
    """Every ``(row, seed, run folder)`` under ``output`` with snapshots (``rows``: only
    these, comma-separated)."""
    chosen = rows.split(",") if rows else None
    cells = []
    for snapshots in sorted(output.glob("*/seed*/snapshots")):
        folder = snapshots.parent
        if chosen is None or folder.parent.name in chosen:
            cells.append((folder.parent.name, int(folder.name.removeprefix("seed")), folder))
    return cells


EXTRAS_FOLDER = "extras"


def _extras(output: pathlib.Path) -> dict[str, pathlib.Path]:
    """The extra agents kept under ``output/extras`` (copies), by label."""
    labels = output / EXTRAS_FOLDER / "labels.json"
    names = json.loads(labels.read_text()) if labels.exists() else {}
    return {label: output / EXTRAS_FOLDER / name for label, name in names.items()}


def _add_extras(output: pathlib.Path, extras: list[str]) -> dict[str, pathlib.Path]:
    """Copy each ``LABEL=AGENT`` into ``output/extras``, so that it is scored as a
    snapshot is (its score beside the copy) and never inside a shipped package."""
    import shutil

    known = _extras(output)
    folder = output / EXTRAS_FOLDER
    for text in extras:
        label, _, agent = text.partition("=")
        if not label or not agent:
            raise SystemExit(f"--extra wants LABEL=AGENT.zip, got {text!r}")
        if label not in known:
            folder.mkdir(parents=True, exist_ok=True)
            known[label] = folder / f"extra{len(known)}.zip"
            shutil.copyfile(agent, known[label])
    if known:
        _write(folder / "labels.json", {label: path.name for label, path in known.items()})
    return known


def _scored(
    output: pathlib.Path, rows: str, target: str, episodes: int, eval_seed: int,
    pooled_every: int, workers: int | None,
) -> dict[str, Any]:  # fmt: skip
    """Every snapshot of ``rows`` (all if empty) scored, and each row's seeds pooled in
    pairs at every ``pooled_every``-th snapshot and where their time to competence
    needs it (0: not pooled), as ``ptl experiment`` scores a wall-clock table."""
    from ptl_agents.snapshot_evaluation import evaluate_with_pairs

    return evaluate_with_pairs(_cells(output, rows), output, pooled_every, target, episodes,
                               eval_seed, workers)[0]  # fmt: skip


def evaluate(args: argparse.Namespace) -> None:
    """Every snapshot, the pooled pairs and every ``--extra`` agent, side by side
    (``--workers``), each score kept beside its file
    (:mod:`ptl_agents.snapshot_evaluation`)."""
    from ptl_agents.run_callbacks import snapshot_files
    from ptl_agents.side_by_side import run_side_by_side
    from ptl_agents.snapshot_evaluation import evaluate_snapshot, evaluation_file

    def scored() -> int:
        snapshots = [path for *_, folder in cells for _, path in snapshot_files(folder)]
        pooled = (args.output / "pooled").glob("*/*/snapshots/min*.zip")
        return sum(evaluation_file(path, args.eval_seed, args.episodes).exists()
                   for path in [*extras.values(), *snapshots, *pooled])  # fmt: skip

    extras = _add_extras(args.output, args.extra)
    cells = _cells(args.output, args.rows)
    if not any(snapshot_files(folder) for *_, folder in cells) and not extras:
        raise SystemExit(f"{args.output} holds no ROW/seedN/snapshots/min*.zip and no --extra: "
                         "run the train step")  # fmt: skip
    before = scored()
    todo = [(str(path), args.target, args.episodes, args.eval_seed) for path in extras.values()
            if not evaluation_file(path, args.eval_seed, args.episodes).exists()]  # fmt: skip
    if todo:
        run_side_by_side(evaluate_snapshot, todo, args.workers)
    if cells:
        _scored(args.output, args.rows, args.target, args.episodes, args.eval_seed,
                args.pooled_every, args.workers)  # fmt: skip
    after = scored()
    print(f"scored {after - before} agents now ({after} in all, pooled ones included)")


def _write(path: pathlib.Path, done: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(done, indent=1, default=float))
    os.replace(tmp, path)


def report(args: argparse.Namespace) -> None:
    """``results.md`` (each row's time to competence, every point, the extra agents)
    and ``curves.png`` (with the hold pose, the extras and the ground-truth planner);
    a snapshot not scored yet is scored first, on one core, pooled pairs included
    (``--pooled-every``, as ``evaluate``: run that first)."""
    from ptl_agents.competence import GROUND_TRUTH_LEVELS, is_competent
    from ptl_agents.snapshot_evaluation import (
        competence_report,
        competence_summary,
        evaluate_snapshot,
        plot_points,
    )

    evaluated = _scored(args.output, "", args.target, args.episodes, args.eval_seed,
                        args.pooled_every, workers=1)  # fmt: skip
    extras = {label: evaluate_snapshot(str(path), args.target, args.episodes, args.eval_seed)
              for label, path in _extras(args.output).items()}  # fmt: skip
    rows = list(dict.fromkeys(p["row"] for p in evaluated["points"]))
    summary = competence_summary(evaluated, rows)
    text = competence_report(f"Transfer to competence on {args.target}", args.target, evaluated,
                             summary, args.episodes, args.eval_seed)  # fmt: skip
    text += ("\n| agent, not trained here | reward | mean final score | SR(score) | drop-free "
             "| rotation | competent |\n|---|---|---|---|---|---|---|\n")  # fmt: skip
    for label, row in extras.items():
        competent = is_competent(row, evaluated["hold"], args.target)
        text += (f"| {label} | {row['reward']:.1f} | {row['mean_final_score']:.3f} | "
                 f"{row['success_rate_score']:.2f} | {row['drop_free_fraction']:.2f} | "
                 f"{row['rotation_progress']:.2f} | {competent} |\n")  # fmt: skip
    (args.output / "results.md").write_text(text)
    print(text)
    levels = dict(extras)
    if args.target in GROUND_TRUTH_LEVELS:
        levels["simulator as the model"] = GROUND_TRUTH_LEVELS[args.target]
    plot_points(evaluated, args.target, args.output / "curves.png", levels)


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
    trainer.add_argument("--source-members", default="", metavar="K,K,...|all",
                         help="the source members the targets are built on (default: a "
                              "shipped source's first run, SHIPPED_SOURCE_MEMBERS; a path's "
                              "all members)")  # fmt: skip
    trainer.add_argument("--workers", type=int, default=None)
    trainer.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    for name in ("evaluate", "report"):
        step = sub.choices[name]
        step.add_argument("--episodes", type=int, default=20)
        step.add_argument("--eval-seed", type=int, default=2000)
        step.add_argument("--pooled-every", type=_at_least_zero, default=2, metavar="N",
                          help="pool each row's seeds in pairs at every N-th snapshot and "
                               "between where the time to competence needs it; 0: not")  # fmt: skip
    evaluator = sub.choices["evaluate"]
    evaluator.add_argument("--rows", default="", help="evaluate only these rows' snapshots")
    evaluator.add_argument("--workers", type=int, default=None,
                           help="evaluators side by side (default: the usable cores)")  # fmt: skip
    evaluator.add_argument("--extra", action="append", default=[], metavar="LABEL=AGENT",
                           help="also evaluate this agent (e.g. the source zero-shot)")  # fmt: skip
    args = parser.parse_args(argv)
    {"train": train, "evaluate": evaluate, "report": report}[args.step](args)


if __name__ == "__main__":
    main()
