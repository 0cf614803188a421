"""``ptl render``: an MP4 of one deterministic rollout of an agent."""

from __future__ import annotations

import argparse
import pathlib

from ptl_agents.cli.checks import _at_least, _check_agent_on


def add_command(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``ptl render`` and its options to ``sub``, with ``common``'s (``--debug``)."""
    render = sub.add_parser(
        "render", parents=[common], help="write an MP4 of one deterministic rollout"
    )
    render.add_argument("agent", type=pathlib.Path, help="the agent .zip")
    render.add_argument("env_id", help="the env id")
    render.add_argument("-o", "--output", type=pathlib.Path, required=True, help="the .mp4")
    render.add_argument("--steps", type=int, default=100, help="steps at most (>= 1)")
    render.add_argument("--seed", type=int, default=0, help="seed of the env reset")


def cmd_render(args: argparse.Namespace) -> None:
    """``ptl render``: an MP4 of one deterministic rollout of an agent."""
    from ptl_agents.runs import render_video

    _at_least(args, "steps")
    _check_agent_on(args.agent, args.env_id)
    frames = render_video(args.agent, args.env_id, args.output, args.steps, args.seed,
                          progress_bar=True)  # fmt: skip
    print(f"wrote {frames} frames to {args.output}")
