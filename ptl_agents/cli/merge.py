"""``ptl merge``: one agent planning with the pooled ensembles of several."""

from __future__ import annotations

import argparse
import pathlib

from ptl_agents.cli.checks import _usage_error


def add_command(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``ptl merge`` and its options to ``sub``, with ``common``'s (``--debug``)."""
    merge = sub.add_parser(
        "merge", parents=[common],
        help="one agent planning with the pooled ensembles of several (e.g. seeds trained "
             "side by side)",
    )  # fmt: skip
    merge.add_argument("agents", type=pathlib.Path, nargs="+",
                       help="two or more agent .zip of one task")  # fmt: skip
    merge.add_argument("-o", "--output", type=pathlib.Path, required=True,
                       help="the merged agent's .zip (not one of the inputs)")  # fmt: skip


def cmd_merge(args: argparse.Namespace) -> None:
    """``ptl merge``: one agent from several, planning with all their members, and the
    runs' data beside it where each agent has its own."""
    from ptl_agents.runs import merge_runs

    if len(args.agents) < 2:
        raise _usage_error(f"ptl merge needs two or more agents, got {len(args.agents)}")
    output = args.output if args.output.suffix else args.output.with_suffix(".zip")
    for path in args.agents:  # loading them checks that they are checkpoints
        if path.resolve() == output.resolve():
            raise _usage_error(f"--output {output} is one of the agents; write elsewhere")
    merged = merge_runs(args.agents, output, log=print)
    members = merged.model_settings.ensemble_size
    print(f"wrote {output}: {members} members from {len(args.agents)} agents, "
          f"{merged.num_timesteps} env steps in all")  # fmt: skip
