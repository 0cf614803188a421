"""``ptl experiment``: run one of the paper's tables."""

from __future__ import annotations

import argparse
import pathlib

from ptl_agents.cli.checks import _at_least
from ptl_agents.cli.options import _config_options, _resolve


def add_command(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``ptl experiment`` and its options to ``sub``, with ``common``'s (``--debug``)."""
    experiment = sub.add_parser(
        "experiment", parents=[common], help="run one of the paper's tables"
    )
    experiment.add_argument("name", choices=["table1", "table2", "table3", "table4"])
    experiment.add_argument("--seeds", type=int, default=5, help="seeds per row")
    experiment.add_argument(
        "--workers", type=int, default=None, help="cells at once (default: one per free core)"
    )
    experiment.add_argument(
        "--address",
        default=None,
        help="Ray cluster address (default: RAY_ADDRESS, else a local Ray)",
    )
    experiment.add_argument("--cpus-per-cell", type=float, default=1.0, help="Ray CPUs per cell")
    experiment.add_argument("--gpus-per-cell", type=float, default=0.0, help="Ray GPUs per cell")
    experiment.add_argument(
        "--no-ray",
        action="store_true",
        help="run cells in local processes even if Ray is installed",
    )
    experiment.add_argument(
        "--rows",
        type=int,
        nargs="+",
        default=None,
        help="indices of the rows to run (default: all)",
    )
    experiment.add_argument(
        "--output", type=pathlib.Path, default=None, help="experiment folder (default outputs/NAME)"
    )
    experiment.add_argument(
        "--iterations",
        type=int,
        default=None,
        help="give every row this many MPC iterations (the same target budget), overriding "
        "the preset's",
    )
    experiment.add_argument(
        "--source",
        default=None,
        help="transfer from this shipped agent (see `ptl pretrained`) or run folder instead "
        "of training the table's source (preset cpu_transfer: the shipped one by default)",
    )
    _config_options(experiment)


def cmd_experiment(args: argparse.Namespace) -> None:
    """``ptl experiment``: run one of the paper's tables from a config."""
    from ptl_agents.experiments import run_experiment

    config = _resolve(args)
    _at_least(args, "seeds")
    _at_least(args, "workers")
    _at_least(args, "iterations")
    output = args.output or pathlib.Path(f"outputs/{args.name}")
    run_experiment(args.name, config, output, seeds=args.seeds, workers=args.workers,
                   address=args.address, cpus_per_cell=args.cpus_per_cell,
                   gpus_per_cell=args.gpus_per_cell, use_ray=False if args.no_ray else None,
                   rows=args.rows, progress=True, source=args.source,
                   iterations=args.iterations)  # fmt: skip
    from ptl_agents.experiments import table_stem

    stem = table_stem(args.name, args.iterations)
    print((output / f"{stem}.md").read_text())
    print(f"experiment folder: {output} ({stem}.md/.csv/.json, {stem}_curves.png, cells/)")
