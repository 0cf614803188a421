"""Train a source agent on Baoding (two big balls) from scratch, with TensorBoard logging.

    python examples/train_baoding.py --preset quick --output outputs/train_baoding
    tensorboard --logdir outputs/train_baoding

Writes into ``--output``: the agent (``agent.zip``), its replay buffer
(``replay_buffer.npz``), the resolved ``config.yaml``, the per-iteration metrics
(``progress.csv``) and the TensorBoard events. ``--minutes`` stops training after a
wall-clock budget. The same as ``ptl train``, written out as a script.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from ptl_agents import config
from ptl_agents.presets import PRESETS
from ptl_agents.runs import train_run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="PTL-Baoding-Big-v0", help="registered env id")
    parser.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    parser.add_argument("--total-timesteps", type=int, default=None,
                        help="env steps (default: the preset's suggestion)")  # fmt: skip
    parser.add_argument("--minutes", type=float, default=None, help="wall-clock budget")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (1 per run when runs share the cores)")  # fmt: skip
    parser.add_argument("--output", type=Path, default=Path("outputs/train_baoding"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    import ptl_gym  # noqa: F401  (registers the env ids)

    overrides = [f"seed={args.seed}", f"minutes={'null' if args.minutes is None else args.minutes}"]
    if args.total_timesteps:
        overrides.append(f"total_timesteps={args.total_timesteps}")
    run_config = config.resolve(args.preset, None, overrides)
    start = time.perf_counter()
    agent = train_run(args.env, run_config, args.output, verbose=True)
    minutes = (time.perf_counter() - start) / 60
    print(f"trained {agent.num_timesteps} steps in {minutes:.1f} min; outputs in {args.output}")


if __name__ == "__main__":
    main()
