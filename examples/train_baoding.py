"""Train a source agent on Baoding (two big balls) from scratch, with TensorBoard logging.

    python examples/train_baoding.py --preset quick --output outputs/train_baoding
    tensorboard --logdir outputs/train_baoding

Writes into ``--output``: the agent (``agent.zip``), its replay buffer
(``replay_buffer.pkl``), the per-iteration metrics (``progress.csv``) and the
TensorBoard events. ``--minutes`` stops training after a wall-clock budget (the
model is still trained on what was collected and saved).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import torch
from stable_baselines3.common.logger import configure

import ptl_gym  # noqa: F401  (registers the env ids)
from ptl_agents import PRESETS, TOTAL_TIMESTEPS, PTLAgent, get_preset
from ptl_agents.runs import WallClockLimit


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

    args.output.mkdir(parents=True, exist_ok=True)
    env = gym.make(args.env)
    agent = PTLAgent("MPCPolicy", env, seed=args.seed, verbose=1, **get_preset(args.preset))
    agent.set_logger(configure(str(args.output), ["stdout", "csv", "tensorboard"]))
    total = args.total_timesteps or TOTAL_TIMESTEPS[args.preset]
    callback = WallClockLimit(args.minutes) if args.minutes else None
    start = time.perf_counter()
    agent.learn(total_timesteps=total, callback=callback)
    if callback is not None and agent.num_timesteps < total:
        agent.train()  # a stop mid-iteration leaves new data: fit the model on it too
    elapsed = time.perf_counter() - start
    agent.save(args.output / "agent.zip")
    agent.save_replay_buffer(args.output / "replay_buffer.pkl")
    minutes = elapsed / 60
    print(f"trained {agent.num_timesteps} steps in {minutes:.1f} min; outputs in {args.output}")


if __name__ == "__main__":
    main()
