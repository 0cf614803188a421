"""The options several commands share (configuration, ``--overwrite``) and what they resolve to."""

from __future__ import annotations

import argparse
import pathlib

from ptl_agents.cli.checks import _at_least, _check_device
from ptl_agents.presets import PRESETS


def _config_options(parser: argparse.ArgumentParser, default_preset: str = "quick") -> None:
    group = parser.add_argument_group("configuration")
    group.add_argument("--preset", choices=sorted(PRESETS), default=None,
                       help=f"named hyperparameters (default {default_preset}; paper = the "
                            "paper's numbers, for a GPU or a cluster)")  # fmt: skip
    group.add_argument(
        "--config",
        type=pathlib.Path,
        default=None,
        help="YAML file of keys to override the preset (may name 'preset:')",
    )
    group.add_argument("--set", dest="overrides", action="append", default=[],
                       metavar="KEY=VALUE",
                       help="override one setting by its dotted path, e.g. "
                            "planner.n_samples=300, planner.kwargs.kappa=10 or "
                            "evaluation_planner.kwargs.kappa=15; repeatable")  # fmt: skip
    group.add_argument("--seed", type=int, default=None, help="seed of the run (default 0)")
    group.add_argument("--threads", type=int, default=None,
                       help="torch threads, >= 1 (default: torch's choice)")  # fmt: skip
    parser.set_defaults(default_preset=default_preset)


def _run_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--overwrite", action="store_true",
                        help="start afresh: remove the run files (agent, buffer, config, logs, "
                             "results) already in the output folder. Without it a run there is "
                             "continued if its config.yaml matches (total_timesteps, minutes and "
                             "eval_episodes may change) and refused otherwise")  # fmt: skip


def _resolve(args: argparse.Namespace) -> dict:
    from ptl_agents import config as cfg

    overrides = list(args.overrides)
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    config = cfg.resolve(args.preset, args.config, overrides, default_preset=args.default_preset)
    _check_device(config)
    return config


def _threads(args: argparse.Namespace) -> None:
    if getattr(args, "threads", None) is not None:
        _at_least(args, "threads")
        import torch

        torch.set_num_threads(args.threads)
