"""Evaluate agents (one checkpoint per training seed) in the paper's table format.

    python examples/evaluate.py outputs/seed0/agent.zip outputs/seed1/agent.zip \
        --env PTL-Baoding-Small-v0 --episodes 10 --label ptl --output outputs/eval

Prints reward, mean final score, SR_reward, SR_score (mean ± std over the agents),
drop-free fraction, rotation progress, training time and datapoints, with the
hold-pose (zero action) policy as a reference row, and writes ``<name>.md``,
``.csv`` and ``.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import ptl_gym  # noqa: F401  (registers the env ids)
from ptl_agents.evaluation import EVAL_SEED, evaluate_agents, format_table, write_results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("agents", nargs="+", type=Path, help="PTLAgent checkpoints")
    parser.add_argument("--env", required=True, help="evaluation env id")
    parser.add_argument("--episodes", type=int, default=10, help="rollouts per agent (K)")
    parser.add_argument("--seed", type=int, default=EVAL_SEED, help="seed of the evaluation envs")
    parser.add_argument("--label", default="agent")
    parser.add_argument("--name", default="results", help="base name of the written files")
    parser.add_argument("--output", type=Path, default=Path("outputs/evaluation"))
    args = parser.parse_args()
    rows = evaluate_agents(args.agents, args.env, args.episodes, args.seed, args.label)
    write_results(rows, args.output, args.name)
    print(format_table(rows))


if __name__ == "__main__":
    main()
