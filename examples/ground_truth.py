"""The ceiling of a task: MPPI with the true simulator as its model, beside the hold pose.

Before hours of learning, check that the planner can do the task at all: this
evaluates :class:`~ptl_agents.GroundTruthPolicy` (no training; every candidate is
simulated exactly from the env's state) over distinct deterministic episodes and
prints it in the results-table format beside the hold-pose row. It is slow: about
1-3 s per step at N=200, H=7 on 2 cores.

    python examples/ground_truth.py --env PTL-Baoding-Big-v0 --episodes 3 --n-samples 200
"""

from __future__ import annotations

import argparse
import time

import ptl_gym  # noqa: F401  (registers the env ids)
from ptl_agents.evaluation import format_table, ground_truth_row, hold_pose_row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="PTL-Baoding-Big-v0")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--n-samples", type=int, default=200)
    parser.add_argument("--horizon", type=int, default=7)
    parser.add_argument("--kappa", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=1000, help="seed of the evaluation env")
    parser.add_argument("--threads", type=int, default=None, help="simulation threads")
    args = parser.parse_args()
    start = time.perf_counter()
    mppi = {"kappa": args.kappa, "sigma": 0.9, "beta": 0.6}
    oracle = ground_truth_row(args.env, args.episodes, args.seed, horizon=args.horizon,
                              n_samples=args.n_samples, n_threads=args.threads,
                              planner_kwargs=mppi)  # fmt: skip
    minutes = (time.perf_counter() - start) / 60
    hold = hold_pose_row(args.env, args.episodes, args.seed)
    print(f"{args.env}, {args.episodes} episodes, MPPI N={args.n_samples} H={args.horizon} "
          f"kappa={args.kappa}: {minutes:.1f} min")  # fmt: skip
    print(format_table([oracle, hold]))


if __name__ == "__main__":
    main()
