"""``ptl train``: train an agent from scratch, one seed or several side by side, and evaluate it."""

from __future__ import annotations

import argparse
import pathlib
from typing import Any

from ptl_agents.cli.checks import _at_least, _check_trainable, _usage_error
from ptl_agents.cli.evaluate import _print_table
from ptl_agents.cli.options import _config_options, _resolve, _run_options


def add_command(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``ptl train`` and its options to ``sub``, with ``common``'s (``--debug``)."""
    train = sub.add_parser("train", parents=[common], help="train an agent from scratch on an env")
    train.add_argument("env_id", help="a registered env id, e.g. PTL-Baoding-Big-v0")
    train.add_argument("--output", type=pathlib.Path, default=None,
                       help="run folder (default outputs/train-ENV_ID)")  # fmt: skip
    train.add_argument("--seeds", type=int, default=1,
                       help="train this many seeds (seed, seed+1, ...) side by side, one torch "
                            "thread each, into OUTPUT/seed<N> (default 1)")  # fmt: skip
    train.add_argument("--workers", type=int, default=None,
                       help="seeds at once with --seeds (default: one per free core)")  # fmt: skip
    train.add_argument("--merge", action="store_true",
                       help="with --seeds N >= 2: also write OUTPUT/merged.zip, one agent that "
                            "plans with every seed's ensemble members (ptl merge), and "
                            "evaluate it as a row of its own")  # fmt: skip
    _run_options(train)
    _config_options(train)


def preset_hint(config: dict[str, Any]) -> str | None:
    """A line pointing to ``cpu_float32`` when the ``cpu`` preset would plan in float32 on a CPU.

    Without native bfloat16 a ``cpu`` step is mostly planning, and planning the training
    rollouts with fewer candidates bought more steps and a better model in equal time.
    """
    if config.get("preset") != "cpu" or config.get("precision") != "auto":
        return None
    import torch
    from stable_baselines3.common.utils import get_device

    from ptl_agents.precision import resolve_precision

    device = get_device(config.get("device", "auto"))  # "auto" as the agent resolves it
    if device.type != "cpu" or resolve_precision("auto", device) != torch.float32:
        return None
    return ("note: this CPU has no native bfloat16, so the cpu preset plans in float32, where "
            "planning is most of a step; --preset cpu_float32 plans its training rollouts with "
            "200 candidates instead of 700 (1.4x the steps in 120 minutes on 2 such cores), "
            "adds action noise and evaluates with kappa 15: rotation 0.37-0.45 in its 120-"
            "minute runs there (docs/results.md)")  # fmt: skip


def cmd_train(args: argparse.Namespace) -> None:
    """``ptl train``: train an agent from scratch into a run folder, then evaluate it."""
    from ptl_agents.runs import evaluate_run, train_run

    config = _resolve(args)
    output = args.output or pathlib.Path(f"outputs/train-{args.env_id}")
    _at_least(args, "seeds")
    _at_least(args, "workers")
    _check_trainable(args.env_id)
    if args.merge and args.seeds < 2:
        raise _usage_error(f"--merge pools the ensembles of --seeds N >= 2 runs, got --seeds "
                           f"{args.seeds}")  # fmt: skip
    hint = preset_hint(config)
    if hint:
        print(hint)
    if args.seeds > 1:
        _train_seeds(args, config, output)
        return
    agent = train_run(args.env_id, config, output, progress_bar=True, overwrite=args.overwrite,
                      log=print)  # fmt: skip
    _print_table(evaluate_run(agent, args.env_id, output, config["eval_episodes"], "trained"))
    print(f"run folder: {output} (agent.zip, replay_buffer.npz, config.yaml, progress.csv, "
          f"results.md; TensorBoard: tensorboard --logdir {output})")  # fmt: skip


def _train_seeds(args: argparse.Namespace, config: dict, output: pathlib.Path) -> None:
    from ptl_agents.evaluation import evaluate_agents, write_results
    from ptl_agents.runs import train_seeds, usable_cores

    seeds = [config["seed"] + i for i in range(args.seeds)]
    workers = min(args.workers or usable_cores(), len(seeds))
    print(f"training seeds {seeds} side by side: {workers} at a time, one torch thread each")
    runs = train_seeds(args.env_id, config, output, seeds, workers, overwrite=args.overwrite)
    agents = [pathlib.Path(r["folder"]) / "agent.zip" for r in runs]
    rows = evaluate_agents(agents, args.env_id, config["eval_episodes"], label="trained",
                           progress_bar=True)  # fmt: skip
    if args.merge:
        from ptl_agents.runs import merge_runs

        merged = output / "merged.zip"
        merge_runs(agents, merged, log=print)
        pooled = evaluate_agents([merged], args.env_id, config["eval_episodes"],
                                 label=f"merged ({len(agents)} seeds' members)",
                                 include_hold_pose=False, progress_bar=True)  # fmt: skip
        rows = [rows[0], *pooled, *rows[1:]]
    write_results(rows, output, "results")
    _print_table(rows)
    print(f"run folders: {', '.join(r['folder'] for r in runs)}; results.md in {output}")
