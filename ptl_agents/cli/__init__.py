"""The ``ptl`` command: train, transfer, evaluate, render, run the paper's experiments, demo.

Hyperparameters come from a named preset (``--preset quick|cpu|paper|tiny``),
then a YAML file (``--config run.yaml``), then single overrides
(``--set planner.n_samples=300 --set planner.kwargs.kappa=10``, every setting by
its dotted path: see :mod:`ptl_agents.config`); the resolved
configuration is saved as ``config.yaml`` in every run's output folder.

Only the standard library and the presets are imported at start, so ``ptl --help``
is quick; each command imports torch, the envs and SB3 when it runs. Errors a user
can cause end with exit status 2 and one line ``ptl COMMAND: error: ...``
(``--debug`` shows the traceback).

Each command lives in the module named after it (``ptl_agents.cli.train`` ...),
with its options; :mod:`ptl_agents.cli.options` holds the options several share and
:mod:`ptl_agents.cli.checks` the checks they make before writing anything.
"""

from __future__ import annotations

import argparse
import sys
import zipfile
from collections.abc import Sequence

from ptl_agents.cli import (
    demo,
    evaluate,
    experiment,
    merge,
    pretrained,
    render,
    train,
    transfer,
)

# DEMO_SOURCE and DEMO_TARGET stay in ptl_agents.cli.demo, where demo_source reads them
from ptl_agents.cli.demo import demo_source
from ptl_agents.cli.evaluate import default_evaluate_output, planning_overrides
from ptl_agents.cli.options import _threads
from ptl_agents.cli.train import preset_hint

__all__ = [
    "COMMANDS",
    "DESCRIPTION",
    "build_parser",
    "default_evaluate_output",
    "demo_source",
    "main",
    "planning_overrides",
    "preset_hint",
]

#: ``ptl --help``'s description (the docstring's first line carries reST markup).
DESCRIPTION = (
    "ptl: train, transfer, evaluate and render PTL agents, run the paper's experiments, "
    "or the end-to-end demo. 'ptl COMMAND --help' describes each command."
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ptl`` (all subcommands)."""
    parser = argparse.ArgumentParser(prog="ptl", description=DESCRIPTION)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true",
                        help="show the traceback of an error instead of one line")  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    for command in (train, transfer, evaluate, render, merge, experiment, demo, pretrained):
        command.add_command(sub, common)
    return parser


COMMANDS = {
    "train": train.cmd_train,
    "transfer": transfer.cmd_transfer,
    "evaluate": evaluate.cmd_evaluate,
    "render": render.cmd_render,
    "merge": merge.cmd_merge,
    "experiment": experiment.cmd_experiment,
    "demo": demo.cmd_demo,
    "pretrained": pretrained.cmd_pretrained,
}


def _is_usage_error(err: BaseException) -> bool:
    """Errors a user's input causes (bad values, files, env ids), not internal faults.

    ConfigError is a ValueError. AssertionError, RuntimeError and the like are left
    to traceback: they mean a bug here, not a wrong argument.
    """
    if isinstance(err, ValueError | TypeError | FileNotFoundError | zipfile.BadZipFile):
        return True
    gymnasium = sys.modules.get("gymnasium")  # imported by now if it raised
    return gymnasium is not None and isinstance(err, gymnasium.error.Error)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ptl`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _threads(args)
        COMMANDS[args.command](args)
    except Exception as err:
        if args.debug or not _is_usage_error(err):
            raise
        message = " ".join(str(err).split())  # one line, even for multi-line messages
        print(f"ptl {args.command}: error: {message}", file=sys.stderr)
        return 2
    return 0
