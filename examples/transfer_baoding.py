"""Transfer a trained Baoding source agent (two big balls) to two small balls.

    python examples/train_baoding.py --preset quick --output outputs/train_baoding
    python examples/transfer_baoding.py --source outputs/train_baoding --method ptl \
        --preset quick --output outputs/transfer_ptl
    tensorboard --logdir outputs/transfer_ptl

``--source`` is the folder ``train_baoding.py`` wrote (``agent.zip`` and
``replay_buffer.npz``). ``--method scratch --selection none`` without source data
(``--no-source-data``) is the from-scratch baseline on the same target budget. The
run ends with an evaluation (deterministic planning) beside the hold-pose policy,
written as ``results.md``/``.csv``/``.json`` into ``--output``. The same as
``ptl transfer``, written out as a script.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

import ptl_gym  # noqa: F401  (registers the env ids)
from ptl_agents import config
from ptl_agents.evaluation import format_table
from ptl_agents.presets import PRESETS
from ptl_agents.progressive import TRANSFER_METHODS
from ptl_agents.run_folders import buffer_file
from ptl_agents.runs import evaluate_run, transfer_run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, required=True, help="folder of the source run")
    parser.add_argument("--env", default="PTL-Baoding-Small-v0", help="target env id")
    parser.add_argument("--method", default="ptl", choices=TRANSFER_METHODS)
    parser.add_argument("--selection", default="priority", choices=["priority", "uniform", "none"])
    parser.add_argument("--no-source-data", action="store_true", help="use no source samples")
    parser.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    parser.add_argument("--total-timesteps", type=int, default=None)
    parser.add_argument("--minutes", type=float, default=None, help="wall-clock budget")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (1 per run when runs share the cores)")  # fmt: skip
    parser.add_argument("--output", type=Path, default=Path("outputs/transfer"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    overrides = [f"seed={args.seed}", f"minutes={'null' if args.minutes is None else args.minutes}"]
    if args.total_timesteps:
        overrides.append(f"total_timesteps={args.total_timesteps}")
    run_config = config.resolve(args.preset, None, overrides)
    buffer = None if args.no_source_data else buffer_file(args.source)
    agent = transfer_run(args.source / "agent.zip", args.env, run_config, args.output,
                         method=args.method, selection=args.selection, source_buffer=buffer,
                         verbose=True)  # fmt: skip
    label = f"{args.method} ({args.selection if buffer else 'no source data'})"
    print(format_table(evaluate_run(agent, args.env, args.output, args.eval_episodes, label)))
    print(f"outputs in {args.output}")


if __name__ == "__main__":
    main()
