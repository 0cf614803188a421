"""``ptl transfer``: train a target agent from a source agent (a path or a shipped name)."""

from __future__ import annotations

import argparse
import pathlib

from ptl_agents.cli.checks import _check_agent_on, _check_trainable, _usage_error
from ptl_agents.cli.evaluate import _print_table
from ptl_agents.cli.options import _config_options, _resolve, _run_options


def add_command(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``ptl transfer`` and its options to ``sub``, with ``common``'s (``--debug``)."""
    transfer = sub.add_parser(
        "transfer", parents=[common], help="transfer a trained agent to another env"
    )
    transfer.add_argument("source", type=pathlib.Path,
                          help="the source agent's .zip, or a pretrained agent's name "
                               "(ptl pretrained lists them)")  # fmt: skip
    transfer.add_argument("env_id", help="the target env id")
    transfer.add_argument("--method", default="ptl",
                          choices=["ptl", "pnn", "pnn_v1", "finetune", "scratch"],
                          help="how the target model is built (docs/transfer.md)")  # fmt: skip
    transfer.add_argument(
        "--selection",
        default="priority",
        choices=["priority", "uniform", "none"],
        help="which source trajectories are kept (none: no source data)",
    )
    transfer.add_argument("--source-buffer", type=pathlib.Path, default=None,
                          help="the source's replay buffer (default: replay_buffer.npz, or a "
                               "legacy replay_buffer.pkl, beside SOURCE)")  # fmt: skip
    transfer.add_argument("--source-members", type=_member_list, default=None, metavar="K,K,...",
                          help="build the target on these members of the source ensemble "
                               "(of a pooled source such as baoding-big, 0,1,2 is its first "
                               "run); default: all")  # fmt: skip
    transfer.add_argument(
        "--output",
        type=pathlib.Path,
        default=None,
        help="run folder (default outputs/transfer-ENV_ID-METHOD)",
    )
    _run_options(transfer)
    _config_options(transfer)


def _member_list(text: str) -> list[int]:
    try:
        return [int(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected member indices separated by commas (0,1,2), got {text!r}"
        ) from None


def cmd_transfer(args: argparse.Namespace) -> None:
    """``ptl transfer``: train a target agent from a source agent (a path or a shipped name)."""
    from ptl_agents.pretrained import is_pretrained_name, pretrained_files
    from ptl_agents.runs import evaluate_run, transfer_run

    config = _resolve(args)
    _check_trainable(args.env_id)
    if not args.source.exists() and is_pretrained_name(str(args.source)):
        files = pretrained_files(str(args.source))  # refuses a missing or changed file
        args.source = files["agent"]
        if args.source_buffer is None and args.selection != "none":
            args.source_buffer = files["buffer"]
    _check_agent_on(args.source, args.env_id)
    buffer = args.source_buffer
    if buffer is not None and not buffer.exists():
        raise FileNotFoundError(f"no source replay buffer at {buffer}")
    if buffer is None and args.selection != "none":
        from ptl_agents.runs import BUFFER_FILE, agent_buffer_file

        beside = agent_buffer_file(args.source)
        if beside is None:
            raise _usage_error(
                f"no source replay buffer: pass --source-buffer, put "
                f"{args.source.stem}.{BUFFER_FILE} beside {args.source}, or use --selection none"
            )
        buffer = beside
    output = args.output or pathlib.Path(f"outputs/transfer-{args.env_id}-{args.method}")
    agent = transfer_run(args.source, args.env_id, config, output, method=args.method,
                         selection=args.selection, source_buffer=buffer, progress_bar=True,
                         overwrite=args.overwrite, log=print,
                         source_members=args.source_members)  # fmt: skip
    label = f"{args.method}, {args.selection}"
    _print_table(evaluate_run(agent, args.env_id, output, config["eval_episodes"], label))
    print(f"run folder: {output}")
