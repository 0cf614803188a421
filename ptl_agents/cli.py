"""The ``ptl`` command: train, transfer, evaluate, render, run the paper's experiments, demo.

Hyperparameters come from a named preset (``--preset quick|cpu|paper|tiny``),
then a YAML file (``--config run.yaml``), then single overrides
(``--set planner.n_samples=300 --set planner.kwargs.kappa=10``, every setting by
its dotted path: see :mod:`ptl_agents.config`); the resolved
configuration is saved as ``config.yaml`` in every run's output folder.

Only the standard library and the presets are imported at start, so ``ptl --help``
is quick; each command imports torch, the envs and SB3 when it runs. Errors a user
can cause end with exit status 2 and one line ``ptl COMMAND: error: ...``
(``--debug`` shows the traceback).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys
import time
import zipfile
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from ptl_agents.presets import PRESETS

if TYPE_CHECKING:
    import gymnasium as gym

#: ``ptl --help``'s description (the docstring's first line carries reST markup).
DESCRIPTION = (
    "ptl: train, transfer, evaluate and render PTL agents, run the paper's experiments, "
    "or the end-to-end demo. 'ptl COMMAND --help' describes each command."
)

#: MPC iterations of each demo stage: the quick preset's budget was sized for 15
#: iterations of 100-step rollouts, and counting steps instead let agents that drop
#: early run about 12 times as many trainings.
DEMO_ITERATIONS = 15
DEMO_NOTE = (
    "The quick preset shows the pipeline end to end; it is far too small to reproduce the "
    "paper's numbers (its source agent took 110 GPU-hours). See docs/agent.md for presets."
)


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


def _usage_error(message: str) -> Exception:
    from ptl_agents.config import ConfigError

    return ConfigError(message)


def _at_least(args: argparse.Namespace, name: str, minimum: int = 1) -> None:
    """A numeric option the command would only fail on later (or silently misuse)."""
    value = getattr(args, name.replace("-", "_"), None)
    if value is not None and value < minimum:
        raise _usage_error(f"--{name} must be >= {minimum}, got {value}")


def _check_device(config: dict[str, Any]) -> None:
    """Refuse a CUDA device that is not there (torch would quietly not use it)."""
    device = str(config.get("device", "auto"))
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise _usage_error(
                f"device {device!r} requested but torch.cuda.is_available() is False; "
                f"use device=cpu or auto"
            )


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


def _env_spaces(env_id: str) -> tuple[gym.Space, gym.Space]:
    """Make ``env_id`` once, before anything is written: an unknown id fails here."""
    import gymnasium as gym

    import ptl_gym  # noqa: F401  (registers the env ids the commands name)

    env = gym.make(env_id)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _check_trainable(env_id: str) -> tuple[gym.Space, gym.Space]:
    """PTLAgent plans continuous actions from vector observations: say so up front."""
    from gymnasium import spaces

    observation_space, action_space = _env_spaces(env_id)
    if not isinstance(action_space, spaces.Box):
        raise _usage_error(
            f"{env_id} has a {type(action_space).__name__} action space ({action_space}); "
            f"the agent needs a continuous Box action space"
        )
    if not isinstance(observation_space, spaces.Box):
        raise _usage_error(
            f"{env_id} has a {type(observation_space).__name__} observation space; "
            f"the agent needs a Box observation space"
        )
    return observation_space, action_space


def _checkpoint_shapes(path: pathlib.Path) -> tuple[tuple | None, tuple | None]:
    """The observation and action shapes a checkpoint was trained on, without unpickling."""
    from ptl_agents.ptl import check_checkpoint

    check_checkpoint(path)  # FileNotFoundError or ValueError with a message
    if not path.exists():
        path = path.with_suffix(".zip")  # as check_checkpoint and PTLAgent.load accept
    with zipfile.ZipFile(path) as archive:
        data = json.loads(archive.read("data"))
    # SB3 writes each space's attributes beside its pickle; _shape is Box's
    return tuple(
        tuple(shape) if (shape := data.get(key, {}).get("_shape")) is not None else None
        for key in ("observation_space", "action_space")
    )  # type: ignore[return-value]


def _check_agent_on(path: pathlib.Path, env_id: str) -> None:
    """Refuse an agent whose spaces differ from ``env_id``'s, saying both shapes."""
    obs_shape, action_shape = _checkpoint_shapes(path)
    env_obs, env_action = _env_spaces(env_id)
    ours = (getattr(env_obs, "shape", None), getattr(env_action, "shape", None))
    if None not in (obs_shape, action_shape) and (obs_shape, action_shape) != ours:
        raise _usage_error(
            f"{path} was trained on observations of shape {obs_shape} and actions of shape "
            f"{action_shape}, but {env_id} has observations of shape {ours[0]} and actions "
            f"of shape {ours[1]}"
        )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ptl`` (all subcommands)."""
    parser = argparse.ArgumentParser(prog="ptl", description=DESCRIPTION)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true",
                        help="show the traceback of an error instead of one line")  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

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
    transfer.add_argument(
        "--output",
        type=pathlib.Path,
        default=None,
        help="run folder (default outputs/transfer-ENV_ID-METHOD)",
    )
    _run_options(transfer)
    _config_options(transfer)

    evaluate = sub.add_parser(
        "evaluate", parents=[common], help="evaluate agents beside the hold pose"
    )
    evaluate.add_argument("agents", type=pathlib.Path, nargs="+",
                          help="one or more agent .zip (one per training seed)")  # fmt: skip
    evaluate.add_argument("env_id", help="the evaluation env id")
    evaluate.add_argument("--episodes", type=int, default=10, help="rollouts per agent (>= 1)")
    evaluate.add_argument("--label", default="agent", help="name of the agents' row")
    evaluate.add_argument("--plan", action="append", default=[], metavar="KEY=VALUE",
                          help="evaluate with this setting of the evaluation planner instead "
                               "of the agent's own: n_samples, risk_aversion, target_lead "
                               "(rad, or null for the task's targets), known_targets or "
                               "kwargs.<name> (e.g. kwargs.sigma=0.5), on top of the agent's "
                               "evaluation planner; evaluation_planner=null drops it first "
                               "(plan as trained); experimental.evaluation_drop_risk_weight "
                               "or experimental.evaluation_drop_margin (m) set the "
                               "experimental drop terms; repeatable")  # fmt: skip
    evaluate.add_argument("--eval-seed", type=int, default=None,
                          help="seed of the evaluation episodes (default: the benchmarks' and "
                               "tables' episodes; another seed gives held-out ones)")  # fmt: skip
    evaluate.add_argument("--threads", type=int, default=None,
                          help="torch threads, >= 1 (default: torch's choice)")  # fmt: skip
    evaluate.add_argument(
        "--output",
        type=pathlib.Path,
        default=None,
        help="folder for results.md/.csv/.json (default: beside the agent)",
    )

    render = sub.add_parser(
        "render", parents=[common], help="write an MP4 of one deterministic rollout"
    )
    render.add_argument("agent", type=pathlib.Path, help="the agent .zip")
    render.add_argument("env_id", help="the env id")
    render.add_argument("-o", "--output", type=pathlib.Path, required=True, help="the .mp4")
    render.add_argument("--steps", type=int, default=100, help="steps at most (>= 1)")
    render.add_argument("--seed", type=int, default=0, help="seed of the env reset")

    merge = sub.add_parser(
        "merge", parents=[common],
        help="one agent planning with the pooled ensembles of several (e.g. seeds trained "
             "side by side)",
    )  # fmt: skip
    merge.add_argument("agents", type=pathlib.Path, nargs="+",
                       help="two or more agent .zip of one task")  # fmt: skip
    merge.add_argument("-o", "--output", type=pathlib.Path, required=True,
                       help="the merged agent's .zip (not one of the inputs)")  # fmt: skip

    experiment = sub.add_parser(
        "experiment", parents=[common], help="run one of the paper's tables"
    )
    experiment.add_argument("name", choices=["table1", "table2", "table3", "table4"])
    experiment.add_argument("--seeds", type=int, default=5, help="seeds per row")
    experiment.add_argument(
        "--workers", type=int, default=None, help="cells at once (default: one per free core)"
    )
    experiment.add_argument(
        "--address",
        default=None,
        help="Ray cluster address (default: RAY_ADDRESS, else a local Ray)",
    )
    experiment.add_argument("--cpus-per-cell", type=float, default=1.0, help="Ray CPUs per cell")
    experiment.add_argument("--gpus-per-cell", type=float, default=0.0, help="Ray GPUs per cell")
    experiment.add_argument(
        "--no-ray",
        action="store_true",
        help="run cells in local processes even if Ray is installed",
    )
    experiment.add_argument(
        "--rows",
        type=int,
        nargs="+",
        default=None,
        help="indices of the rows to run (default: all)",
    )
    experiment.add_argument(
        "--output", type=pathlib.Path, default=None, help="experiment folder (default outputs/NAME)"
    )
    experiment.add_argument(
        "--iterations",
        type=int,
        default=None,
        help="give every row this many MPC iterations (the same target budget), overriding "
        "the preset's",
    )
    experiment.add_argument(
        "--source",
        default=None,
        help="transfer from this shipped agent (see `ptl pretrained`) or run folder instead "
        "of training the table's source (preset cpu_transfer: the shipped one by default)",
    )
    _config_options(experiment)

    demo = sub.add_parser(
        "demo", parents=[common], help="the pipeline end to end on the quick preset"
    )
    demo.add_argument("--output", type=pathlib.Path, default=pathlib.Path("outputs/demo"),
                      help="folder for everything the demo writes")  # fmt: skip
    demo.add_argument("--eval-episodes", type=int, default=5, help="evaluation rollouts")
    _run_options(demo)
    _config_options(demo)

    sub.add_parser("pretrained", parents=[common],
                   help="list the shipped pretrained agents, how they were trained and how "
                        "good they are")  # fmt: skip
    return parser


def _print_table(rows: list[dict]) -> None:
    from ptl_agents.evaluation import format_table

    print(format_table(rows))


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
    rows = evaluate_agents(agents, args.env_id, config["eval_episodes"], label="trained")
    if args.merge:
        from ptl_agents.runs import merge_runs

        merged = output / "merged.zip"
        merge_runs(agents, merged, log=print)
        pooled = evaluate_agents([merged], args.env_id, config["eval_episodes"],
                                 label=f"merged ({len(agents)} seeds' members)",
                                 include_hold_pose=False)  # fmt: skip
        rows = [rows[0], *pooled, *rows[1:]]
    write_results(rows, output, "results")
    _print_table(rows)
    print(f"run folders: {', '.join(r['folder'] for r in runs)}; results.md in {output}")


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
                         overwrite=args.overwrite, log=print)  # fmt: skip
    label = f"{args.method}, {args.selection}"
    _print_table(evaluate_run(agent, args.env_id, output, config["eval_episodes"], label))
    print(f"run folder: {output}")


def default_evaluate_output(agent_path: pathlib.Path) -> pathlib.Path:
    """Where ``ptl evaluate`` writes without ``--output``: the agent's folder, except for
    an agent shipped inside the package (``ptl_agents/pretrained``), whose results go to
    ``outputs/evaluate/<its folder name>`` rather than into the installed package."""
    folder = pathlib.Path(agent_path).parent
    package = pathlib.Path(__file__).resolve().parent
    if folder.resolve().is_relative_to(package):
        return pathlib.Path("outputs") / "evaluate" / folder.name
    return folder


def cmd_evaluate(args: argparse.Namespace) -> None:
    """``ptl evaluate``: evaluate agents beside the hold pose and write the tables."""
    from ptl_agents.evaluation import EVAL_SEED, evaluate_agents, write_results

    _at_least(args, "episodes")
    _threads(args)
    for path in args.agents:
        _check_agent_on(path, args.env_id)
    if args.eval_seed is None:
        args.eval_seed = EVAL_SEED
    if args.eval_seed < 0:
        raise _usage_error(f"--eval-seed must be >= 0, got {args.eval_seed}")
    planning = planning_overrides(args.plan)
    label, name = args.label, "results"
    # The row says how it planned and on which episodes; the run's own results stay.
    held_out = [f"eval seed {args.eval_seed}"] if args.eval_seed != EVAL_SEED else []
    notes = list(args.plan) + held_out
    if notes:
        label = f"{label} ({', '.join(notes)})"
    if planning:  # one file per setting: a second --plan must not overwrite the first
        name += "-plan-" + re.sub(r"[^A-Za-z0-9._=-]", "-", "_".join(args.plan))
    if args.eval_seed != EVAL_SEED:
        name += f"-seed{args.eval_seed}"
    rows = evaluate_agents(args.agents, args.env_id, args.episodes, seed=args.eval_seed,
                           label=label, planning=planning)  # fmt: skip
    output = args.output or default_evaluate_output(args.agents[0])
    write_results(rows, output, name)
    _print_table(rows)
    print(f"written: {output}/{name}.md, {name}.csv, {name}.json")


#: ``--plan`` keys of before the groups -> what they are now.
_OLD_PLAN_KEYS = {
    "planner_kwargs": "kwargs.<name>",
    "deterministic_planning": "evaluation_planner=null",
    "drop_risk_weight": "experimental.evaluation_drop_risk_weight",
    "drop_margin": "experimental.evaluation_drop_margin",
}


def planning_overrides(texts: list[str]) -> dict[str, Any]:
    """``--plan KEY=VALUE`` options as :func:`~ptl_agents.evaluation.apply_planning`
    takes them: ``as_trained``, an ``evaluation_planner`` overlay and ``experimental``
    drop terms. The keys are checked here, the values when they are applied (by the
    settings, against the agent's planner)."""
    from ptl_agents import config as cfg
    from ptl_agents.experimental import PLANNING_FIELDS, ExperimentalSettings
    from ptl_agents.settings import PlannerSettings, SettingsError

    fields = PlannerSettings.field_names()
    plain_fields = [f for f in fields if f not in ("kind", "horizon", "kwargs")]
    planning: dict[str, Any] = {"as_trained": False, "evaluation_planner": {},
                                "experimental": {}}  # fmt: skip
    for text in texts:
        path, value = cfg.parse_override(text)
        if path[0] == "evaluation_planner":
            if len(path) == 1:
                if value is not None:
                    raise _usage_error(f"--plan evaluation_planner takes null (plan as trained) "
                                       f"or its fields, e.g. evaluation_planner.n_samples=1000; "
                                       f"got {text!r}")  # fmt: skip
                planning["as_trained"], planning["evaluation_planner"] = True, {}
                continue
            path = path[1:]
        overlay = planning["evaluation_planner"]
        if path[0] in ("kind", "horizon"):
            raise _usage_error(f"--plan cannot change the planner's {path[0]}: the agent plans "
                               f"with its own; got {text!r}")  # fmt: skip
        if path[0] == "kwargs" and len(path) == 2:
            overlay["kwargs"] = {**overlay.get("kwargs", {}), path[1]: value}
        elif len(path) == 1 and path[0] in fields:
            overlay[path[0]] = value
        elif path[0] == "experimental" and len(path) == 2 and path[1] in PLANNING_FIELDS:
            planning["experimental"][path[1]] = value
        else:
            now = _OLD_PLAN_KEYS.get(path[0])
            hint = f" ({path[0]} is now {now})" if now else ""
            raise _usage_error(
                f"--plan sets the evaluation planner's {', '.join(plain_fields)} or "
                f"kwargs.<name>, evaluation_planner=null, or "
                f"experimental.<{'|'.join(PLANNING_FIELDS)}>; got {text!r}{hint}"
            )
    try:  # the values the settings can check without the agent (kwargs need its planner)
        fields_given = {k: v for k, v in planning["evaluation_planner"].items() if k != "kwargs"}
        PlannerSettings().overlay(fields_given)
        ExperimentalSettings(drop_risk_classifier=True).overlay(planning["experimental"])
    except SettingsError as err:
        raise _usage_error(f"--plan: {err}") from None
    return {k: v for k, v in planning.items() if v}


def cmd_render(args: argparse.Namespace) -> None:
    """``ptl render``: an MP4 of one deterministic rollout of an agent."""
    from ptl_agents.runs import render_video

    _at_least(args, "steps")
    _check_agent_on(args.agent, args.env_id)
    frames = render_video(args.agent, args.env_id, args.output, args.steps, args.seed)
    print(f"wrote {frames} frames to {args.output}")


def cmd_merge(args: argparse.Namespace) -> None:
    """``ptl merge``: one agent from several, planning with all their members, and the
    runs' data beside it where each agent has its own."""
    from ptl_agents.runs import merge_runs

    if len(args.agents) < 2:
        raise _usage_error(f"ptl merge needs two or more agents, got {len(args.agents)}")
    output = args.output if args.output.suffix else args.output.with_suffix(".zip")
    for path in args.agents:  # loading them checks that they are checkpoints
        if path.resolve() == output.resolve():
            raise _usage_error(f"--output {output} is one of the agents; write elsewhere")
    merged = merge_runs(args.agents, output, log=print)
    members = merged.model_settings.ensemble_size
    print(f"wrote {output}: {members} members from {len(args.agents)} agents, "
          f"{merged.num_timesteps} env steps in all")  # fmt: skip


def cmd_experiment(args: argparse.Namespace) -> None:
    """``ptl experiment``: run one of the paper's tables from a config."""
    from ptl_agents.experiments import run_experiment

    config = _resolve(args)
    _at_least(args, "seeds")
    _at_least(args, "workers")
    _at_least(args, "iterations")
    output = args.output or pathlib.Path(f"outputs/{args.name}")
    run_experiment(args.name, config, output, seeds=args.seeds, workers=args.workers,
                   address=args.address, cpus_per_cell=args.cpus_per_cell,
                   gpus_per_cell=args.gpus_per_cell, use_ray=False if args.no_ray else None,
                   rows=args.rows, progress=True, source=args.source,
                   iterations=args.iterations)  # fmt: skip
    from ptl_agents.experiments import table_stem

    stem = table_stem(args.name, args.iterations)
    print((output / f"{stem}.md").read_text())
    print(f"experiment folder: {output} ({stem}.md/.csv/.json, {stem}_curves.png, cells/)")


def cmd_demo(args: argparse.Namespace) -> None:
    """``ptl demo``: source, PTL and scratch transfer, evaluation, curves, video, end to end."""
    import ptl_gym  # noqa: F401  (registers the env ids)
    from ptl_agents.evaluation import (
        HOLD_POSE_LABEL,
        caption,
        evaluate_agents,
        verdict,
        write_results,
    )
    from ptl_agents.runs import buffer_file, plot_curves, render_video, train_run, transfer_run

    config = _resolve(args)
    _at_least(args, "eval-episodes")
    out = args.output
    source_env, target_env = "PTL-Baoding-Big-v0", "PTL-Baoding-Small-v0"
    start = time.perf_counter()
    iterations = DEMO_ITERATIONS
    shipped, why_not = demo_source(config)
    if shipped is not None:
        print(f"[1/5] the shipped source agent {shipped!r} (trained on {source_env}; "
              f"`ptl pretrained` says how)")  # fmt: skip
        source_agent: str | pathlib.Path = shipped
    else:
        print(f"[1/5] training a source agent on {source_env} (preset {config['preset']}, "
              f"{iterations} iterations; {why_not})")  # fmt: skip
        train_run(source_env, config, out / "source", progress_bar=True,
                  overwrite=args.overwrite, log=print, iterations=iterations)  # fmt: skip
        source_agent = out / "source" / "agent.zip"
    runs = {}
    for step, (name, method, selection) in enumerate(
        (("ptl", "ptl", "priority"), ("scratch", "scratch", "none")), start=2
    ):
        print(f"[{step}/5] {name} on {target_env}, same target budget "
              f"({iterations} iterations)")  # fmt: skip
        buffer = None  # a shipped agent's buffer comes with its name
        if shipped is None and selection != "none":
            buffer = buffer_file(out / "source")
        runs[name] = transfer_run(source_agent, target_env, config, out / name,
                                  method=method, selection=selection, source_buffer=buffer,
                                  progress_bar=True, overwrite=args.overwrite,
                                  log=print, iterations=iterations)  # fmt: skip
    print("[4/5] evaluating both beside the hold pose, the source zero-shot and the shipped "
          f"{DEMO_TARGET!r} (if any)")  # fmt: skip
    from ptl_agents.pretrained import pretrained_files, read_registry

    rows = []
    for name, agent in runs.items():
        rows += evaluate_agents([agent], target_env, args.eval_episodes, label=name,
                                include_hold_pose=name == "scratch")  # fmt: skip
    shown = {"source zero-shot": pretrained_files(shipped)["agent"] if shipped else source_agent}
    if DEMO_TARGET in read_registry():
        shown[f"shipped {DEMO_TARGET}"] = pretrained_files(DEMO_TARGET)["agent"]
    for label, path in shown.items():
        rows += evaluate_agents([path], target_env, args.eval_episodes, label=label,
                                include_hold_pose=False)  # fmt: skip
    origin = f"the shipped agent {shipped!r}" if shipped else f"trained here on {source_env}"
    details = (f"Preset {config['preset']}, {iterations} iterations per run, seed "
               f"{config['seed']}; source: {origin}.")  # fmt: skip
    write_results(rows, out, "results", caption(rows, target_env, details))
    hold = next(r for r in rows if r["label"] == HOLD_POSE_LABEL)
    plot_curves({name: out / name for name in runs}, out / "curves.png",
                references={"hold pose": hold})  # fmt: skip
    print("[5/5] rendering the transferred agent")
    video = out / "ptl.mp4"
    frames = render_video(runs["ptl"], target_env, video, steps=100)
    if frames < 101:  # the episode ended early: the balls dropped
        early = out / f"ptl-dropped-at-step-{frames - 1}.mp4"
        video.replace(early)
        video = early
    _print_table(rows)
    print()
    for line in verdict(rows):
        print(line)
    minutes = (time.perf_counter() - start) / 60
    print(f"\ndone in {minutes:.1f} min. Everything is in {out}/:")
    print(f"  results.md, results.csv   the table (reward, score, success rates, drop-free, "
          f"rotation) with its caption\n  curves.png                training-rollout reward, "
          f"score and drop-free fraction per iteration, hold pose dashed\n"
          f"  {video.name:<25} the transferred agent on {target_env}\n"
          f"  {'' if shipped else 'source/, '}ptl/, scratch/   runs (agent.zip, config.yaml, "
          f"progress.csv, "
          f"TensorBoard: tensorboard --logdir {out})")  # fmt: skip
    print(DEMO_NOTE)


#: The shipped source the demo transfers from, and the shipped transferred agent it shows.
DEMO_SOURCE, DEMO_TARGET = "baoding-big", "baoding-small"


def demo_source(config: dict) -> tuple[str | None, str]:
    """The shipped source the demo transfers from (or None) and, if None, why.

    A transfer takes the source's network whatever the preset's (the scratch
    baseline keeps the preset's), so any registered ``DEMO_SOURCE`` serves.
    """
    from ptl_agents.pretrained import read_registry

    del config
    if DEMO_SOURCE not in read_registry():
        return None, f"no shipped {DEMO_SOURCE!r} agent"
    return DEMO_SOURCE, ""


def cmd_pretrained(args: argparse.Namespace) -> None:
    """``ptl pretrained``: list the shipped source agents."""
    from ptl_agents.pretrained import describe

    del args
    print(describe())


COMMANDS = {
    "train": cmd_train,
    "transfer": cmd_transfer,
    "evaluate": cmd_evaluate,
    "render": cmd_render,
    "merge": cmd_merge,
    "experiment": cmd_experiment,
    "demo": cmd_demo,
    "pretrained": cmd_pretrained,
}


def _is_usage_error(err: BaseException) -> bool:
    """Errors a user's input causes (bad values, files, env ids), not internal faults.

    ConfigError is a ValueError. AssertionError, RuntimeError and the like are left
    to traceback: they mean a bug here, not a wrong argument.
    """
    if isinstance(err, ValueError | TypeError | FileNotFoundError | zipfile.BadZipFile):
        return True
    gymnasium = sys.modules.get("gymnasium")  # imported by now if it raised
    return gymnasium is not None and isinstance(err, gymnasium.error.Error)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ptl`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _threads(args)
        COMMANDS[args.command](args)
    except Exception as err:
        if args.debug or not _is_usage_error(err):
            raise
        message = " ".join(str(err).split())  # one line, even for multi-line messages
        print(f"ptl {args.command}: error: {message}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
