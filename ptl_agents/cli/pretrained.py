"""``ptl pretrained``: list the shipped pretrained agents."""

from __future__ import annotations

import argparse


def add_command(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``ptl pretrained`` and its options to ``sub``, with ``common``'s (``--debug``)."""
    sub.add_parser("pretrained", parents=[common],
                   help="list the shipped pretrained agents, how they were trained and how "
                        "good they are")  # fmt: skip


def cmd_pretrained(args: argparse.Namespace) -> None:
    """``ptl pretrained``: list the shipped source agents."""
    from ptl_agents.pretrained import describe

    del args
    print(describe())
