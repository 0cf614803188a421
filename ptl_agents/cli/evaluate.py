"""``ptl evaluate``: agents beside the hold pose, its ``--plan`` settings and the results table."""

from __future__ import annotations

import argparse
import pathlib
import re
from typing import Any

from ptl_agents.cli.checks import _at_least, _check_agent_on, _usage_error
from ptl_agents.cli.options import _threads


def add_command(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``ptl evaluate`` and its options to ``sub``, with ``common``'s (``--debug``)."""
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


def _print_table(rows: list[dict]) -> None:
    from ptl_agents.evaluation import format_table

    print(format_table(rows))


def default_evaluate_output(agent_path: pathlib.Path) -> pathlib.Path:
    """Where ``ptl evaluate`` writes without ``--output``: the agent's folder, except for
    an agent shipped inside the package (``ptl_agents/pretrained``), whose results go to
    ``outputs/evaluate/<its folder name>`` rather than into the installed package."""
    folder = pathlib.Path(agent_path).parent
    package = pathlib.Path(__file__).resolve().parents[1]  # ptl_agents/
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
                           label=label, planning=planning, progress_bar=True)  # fmt: skip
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
