"""The ceiling of a task: MPPI with the true simulator as its model, beside the hold pose.

Before hours of learning, check that the planner can do the task at all: this
evaluates :class:`~ptl_agents.GroundTruthPolicy` (no training; every candidate is
simulated exactly from the env's state) over distinct deterministic episodes and
prints it in the results-table format beside the hold-pose row. It is slow: about
1-3 s per step at N=200, H=7 on 2 cores.

    python examples/ground_truth.py --env PTL-Baoding-Big-v0 --episodes 3 --n-samples 200

``--preset cpu`` plans with that preset's training planner settings (N, H, kappa,
sigma, beta), so the oracle is measured as the agents plan; add
``--evaluation-planner`` for the settings they are evaluated with
(``evaluation_planner``, its ``target_lead`` included; ``--target-lead L``
sets one, ``null`` none). With ``--output FILE.jsonl``
each finished episode is appended to the file, and a rerun with the same settings
goes on from the first missing episode (the same episodes as one uninterrupted
run), so a long calibration survives being stopped. Two cores can share one:
``--first-episode K`` runs episodes K to ``--episodes`` - 1 into a file of its own
(e.g. one process ``--episodes 10``, another ``--first-episode 10 --episodes 20``),
and ``--join A.jsonl B.jsonl`` prints the table of the parts together. ``--plan
NAME=VALUE`` sets any other MPPI keyword (e.g. ``low_noise_fraction=0.5``).

``--return-noise EPS`` degrades the oracle: it ranks the candidates by their exact
returns plus noise of EPS times the spread of the returns of the candidates that keep the balls (see
:class:`GroundTruthPolicy`), and each episode records how well it still ranked them
(Spearman against the exact returns over all candidates and among those that keep
the balls, and the top-tenth overlap), as ``benchmarks/refit_probe.py
--ranking-states`` measures learned models: a few EPS values show what ranking the
task needs. ``--return-noise-bias P`` makes the share P of that noise a bias
along a direction of the action sequences, as a model's errors are, rather than
fresh luck per candidate; ``--return-noise-memory RHO`` is how much of that
direction carries over to the next step (1, the default: all episode).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import math
import os
import pathlib
import time
from typing import Any

import gymnasium as gym
import yaml

import ptl_gym  # noqa: F401  (registers the env ids)
from ptl_agents.config import PRESETS
from ptl_agents.evaluation import (
    EVAL_SEED,
    HOLD_POSE_LABEL,
    HoldPosePolicy,
    aggregate_rows,
    format_table,
    policy_episodes,
    row_from_episodes,
)
from ptl_agents.ground_truth import RANKING_MEASURES, GroundTruthPolicy, mean_ranking
from ptl_agents.metrics import EpisodeMetrics
from ptl_agents.planners import MPPIPlanner
from ptl_agents.policies import check_target_lead
from ptl_agents.presets import evaluation_planner

#: The MPPI keywords ``--plan`` may set (see :class:`ptl_agents.planners.MPPIPlanner`).
MPPI_KEYWORDS = tuple(
    name for name in inspect.signature(MPPIPlanner.__init__).parameters
    if name not in ("self", "action_dim", "horizon", "n_samples", "seed")
)  # fmt: skip


def planner_settings(args: argparse.Namespace) -> dict[str, Any]:
    """N, H and the MPPI keywords: the preset's (if given), then the explicit options."""
    preset = dict(PRESETS[args.preset]) if args.preset else {}
    planner = dict(preset.get("planner") or {})
    planner["planner_kwargs"] = planner.pop("kwargs", {})
    if args.evaluation_planner and preset:  # a one-member model has no risk term
        # the evaluation lead replaces the training one, none where it has none
        planner.update({"target_lead": None, **evaluation_planner(preset)})
    mppi = {"kappa": 20.0, "sigma": 0.9, "beta": 0.6, **planner["planner_kwargs"]}
    for name in ("kappa", "sigma", "beta"):
        if getattr(args, name) is not None:
            mppi[name] = getattr(args, name)
    for item in args.plan:  # any other MPPI keyword, e.g. low_noise_fraction=0.5
        name, _, text = item.partition("=")
        if name not in MPPI_KEYWORDS or not text:
            raise SystemExit(f"--plan takes NAME=VALUE with NAME one of {MPPI_KEYWORDS}, "
                             f"got {item!r}")  # fmt: skip
        mppi[name] = yaml.safe_load(text)
    n_samples = args.n_samples or planner.get("n_samples", 200)
    horizon = args.horizon or planner.get("horizon", 7)
    settings = {"n_samples": int(n_samples), "horizon": int(horizon), "planner_kwargs": mppi}
    lead = planner.get("target_lead")  # the training planner's, or the evaluation one's
    if getattr(args, "target_lead", None) is not None:
        lead = yaml.safe_load(args.target_lead)  # a number, or null for the task's targets
    if lead is not None:  # absent without a lead, so the files of such oracles keep their header
        try:
            settings["target_lead"] = check_target_lead(lead)
        except ValueError as error:
            raise SystemExit(f"--target-lead: {error}") from None
    return_noise = float(getattr(args, "return_noise", 0.0))
    if return_noise:  # absent at 0, so the files of exact oracles keep their header
        settings["return_noise"] = return_noise
    bias = float(getattr(args, "return_noise_bias", 0.0))
    if bias:  # absent at 0, so the files of independent noise keep their header
        settings["return_noise_bias"] = bias
        memory = float(getattr(args, "return_noise_memory", 1.0))
        if memory != 1.0:  # absent at 1, the bias fixed for the episode
            settings["return_noise_memory"] = memory
    return settings


def read_lines(path: pathlib.Path) -> list[dict[str, Any]]:
    """The JSON lines of an ``--output`` file, up to a torn last line."""
    lines = []
    for text in path.read_text().splitlines():
        try:
            lines.append(json.loads(text))
        except json.JSONDecodeError:  # the last line of a run killed mid-write
            break
    return lines


def read_episodes(path: pathlib.Path, header: dict[str, Any]) -> list[EpisodeMetrics]:
    """The episodes already in ``path`` (refused if it was written with other settings)."""
    if not path.exists() or not path.read_text().strip():
        return []
    lines = read_lines(path)
    if not lines or lines[0] != {"settings": header}:
        raise SystemExit(f"{path} holds episodes of other settings ({lines[:1]}); this run: "
                         f"{header}. Give another --output.")  # fmt: skip
    return [episode_from_line(line) for line in lines[1:]]


def episode_from_line(line: dict[str, Any]) -> EpisodeMetrics:
    """An episode of an ``--output`` file (its ranking measures, if any, left aside)."""
    return EpisodeMetrics(**{k: v for k, v in line.items() if k not in RANKING_MEASURES})


def ranking_text(ranking: dict[str, float]) -> str:
    """``"rank correlation 0.61, kept 0.35, top tenth 0.30, step error 0.90, persistence
    0.05"`` (the measures present)."""
    names = {"rank_correlation": "rank correlation", "kept_rank_correlation": "kept",
             "top_tenth_overlap": "top tenth", "step_error": "step error",
             "step_error_persistence": "persistence"}  # fmt: skip
    return ", ".join(f"{names[k]} {ranking[k]:.2f}" for k in names if k in ranking)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="PTL-Baoding-Big-v0")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None,
                        help="plan with this preset's N, H and MPPI settings")  # fmt: skip
    parser.add_argument("--evaluation-planner", action="store_true",
                        help="with --preset: its evaluation (evaluation_planner) settings, "
                             "not its training ones")  # fmt: skip
    parser.add_argument("--n-samples", type=int, default=None, help="default 200 or the preset's")
    parser.add_argument("--horizon", type=int, default=None, help="default 7 or the preset's")
    parser.add_argument("--kappa", type=float, default=None, help="default 20 or the preset's")
    parser.add_argument("--sigma", type=float, default=None, help="default 0.9 or the preset's")
    parser.add_argument("--beta", type=float, default=None, help="default 0.6 or the preset's")
    parser.add_argument("--plan", action="append", default=[], metavar="NAME=VALUE",
                        help="another MPPI keyword (repeatable), e.g. "
                             "low_noise_fraction=0.5")  # fmt: skip
    parser.add_argument(
        "--return-noise",
        type=float,
        default=0.0,
        metavar="EPS",
        help="noise on the exact returns, in units of their spread (0: exact)",
    )
    parser.add_argument(
        "--return-noise-bias",
        type=float,
        default=0.0,
        metavar="P",
        help="share of that noise that is a bias along an action-space direction (0: independent)",
    )
    parser.add_argument(
        "--return-noise-memory",
        type=float,
        default=1.0,
        metavar="RHO",
        help="step-to-step correlation of the bias's direction (1: fixed all episode)",
    )
    parser.add_argument("--target-lead", default=None, metavar="L",
                        help="score against targets at most L rad ahead of the balls, as the "
                             "agents' target_lead (null: the task's; default: none, or the "
                             "preset's with --evaluation-planner)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=EVAL_SEED, help="seed of the evaluation env")
    parser.add_argument("--threads", type=int, default=None, help="simulation threads")
    parser.add_argument("--output", type=pathlib.Path, default=None,
                        help="a .jsonl of finished episodes, resumed if it exists")  # fmt: skip
    parser.add_argument(
        "--first-episode",
        type=int,
        default=0,
        help="start at this episode of the sequence (a part of a calibration)",
    )
    parser.add_argument(
        "--join",
        type=pathlib.Path,
        nargs="+",
        default=None,
        help="print the table of these --output parts together, run nothing",
    )
    args = parser.parse_args()
    if args.join:
        join_parts(args.join)
        return
    if not math.isfinite(args.return_noise) or args.return_noise < 0:
        parser.error(f"--return-noise must be a finite number >= 0, got {args.return_noise}")
    if not 0.0 <= args.return_noise_bias <= 1.0 or (
        args.return_noise_bias and not args.return_noise
    ):
        parser.error(f"--return-noise-bias must be in [0, 1], with --return-noise > 0; "
                     f"got {args.return_noise_bias}")  # fmt: skip
    if not 0.0 <= args.return_noise_memory <= 1.0:
        parser.error(f"--return-noise-memory must be in [0, 1], got {args.return_noise_memory}")
    if not 0 <= args.first_episode < args.episodes:
        parser.error(f"--first-episode must be in [0, --episodes), got {args.first_episode}")
    settings = planner_settings(args)
    header = {"env": args.env, "seed": args.seed, **settings}
    if args.first_episode:  # absent at 0, so the files of whole runs keep their header
        header["first_episode"] = args.first_episode
    episodes = read_episodes(args.output, header) if args.output else []
    # the episodes' lines as written, with their ranking measures
    lines = read_lines(args.output)[1 : 1 + len(episodes)] if episodes else []
    if args.output:  # rewritten whole (atomically), so a torn last line is dropped
        args.output.parent.mkdir(parents=True, exist_ok=True)
        partial = args.output.with_suffix(".partial")
        partial.write_text("".join(json.dumps(line) + "\n"
                                   for line in [{"settings": header}, *lines]))  # fmt: skip
        os.replace(partial, args.output)
    start = time.perf_counter()

    def build(env: Any) -> GroundTruthPolicy:
        return GroundTruthPolicy(env, n_threads=args.threads, **settings)

    thresholds = None
    for k in range(args.first_episode + len(episodes), args.episodes):
        new, thresholds, policy = policy_episodes(build, args.env, 1, args.seed,
                                                  first_episode=k)  # fmt: skip
        episodes.extend(new)
        line = {**dataclasses.asdict(new[0]), **mean_ranking(policy.ranking, policy.step_errors)}
        lines.append(line)
        if args.output:
            with open(args.output, "a") as handle:
                handle.write(json.dumps(line) + "\n")
        ranking = ranking_text(mean_ranking([line]))
        print(f"episode {k}: {new[0]}" + (f", {ranking}" if ranking else ""), flush=True)
    minutes = (time.perf_counter() - start) / 60
    episodes = episodes[: args.episodes - args.first_episode]
    print(f"{minutes:.1f} min this run")
    print_table(header, episodes, thresholds, mean_ranking(lines[: len(episodes)]))


def print_table(
    header: dict[str, Any],
    episodes: list[EpisodeMetrics],
    thresholds: tuple | None = None,
    ranking: dict[str, float] | None = None,
) -> None:
    """The oracle's row over ``episodes`` beside the hold pose's over the same episodes
    (``ranking``: the noisy oracle's mean ranking measures, in its label)."""
    label = "ground truth (simulator as model)"
    if header.get("return_noise"):
        label = f"ground truth, return noise {header['return_noise']:g}"
        if header.get("return_noise_bias"):
            label += f", {header['return_noise_bias']:g} of it a bias"
            label += f" (memory {header.get('return_noise_memory', 1.0):g})"
        if ranking:
            label += f" ({ranking_text(ranking)})"
    # (RT, ST) from the runs above, or from a fresh env when every episode was in the file
    thresholds = thresholds or _thresholds(header["env"])
    oracle = aggregate_rows([row_from_episodes(episodes, label, *thresholds)], label)
    first = header.get("first_episode", 0)
    hold_policy = HoldPosePolicy(gym.make(header["env"]).action_space.shape[0])
    hold_episodes, _, _ = policy_episodes(hold_policy, header["env"], len(episodes),
                                          header["seed"], first_episode=first)  # fmt: skip
    hold = row_from_episodes(hold_episodes, HOLD_POSE_LABEL, *thresholds)
    mppi = header["planner_kwargs"]
    # every MPPI keyword, so a --plan option (a mix of noise scales) shows in the header
    planning = " ".join(f"{k}={v}" for k, v in mppi.items())
    if header.get("target_lead") is not None:
        planning += f", target_lead={header['target_lead']}"
    print(f"{header['env']}, episodes {first}-{first + len(episodes) - 1}, MPPI "
          f"N={header['n_samples']} H={header['horizon']} {planning}")  # fmt: skip
    print(format_table([oracle, aggregate_rows([hold], hold["label"])]))


def join_parts(paths: list[pathlib.Path]) -> None:
    """Print the table of part files that together hold consecutive episodes from 0."""
    parts = []
    for path in paths:
        lines = read_lines(path)
        if not lines or "settings" not in lines[0]:
            raise SystemExit(f"{path} is not a ground_truth.py --output file")
        header = dict(lines[0]["settings"])
        parts.append((header.pop("first_episode", 0), header, lines[1:], path))
    parts.sort(key=lambda part: part[0])
    episodes: list[EpisodeMetrics] = []
    every_line: list[dict[str, Any]] = []
    for first, header, lines, path in parts:
        if header != parts[0][1]:
            raise SystemExit(f"{path} was run with other settings: {header} vs {parts[0][1]}")
        if first != len(episodes):
            raise SystemExit(f"{path} starts at episode {first}, but the parts before it end "
                             f"at {len(episodes)}: the episodes must follow on")  # fmt: skip
        episodes.extend(episode_from_line(line) for line in lines)
        every_line.extend(lines)
    print_table(parts[0][1], episodes, ranking=mean_ranking(every_line))


def _thresholds(env_id: str) -> tuple[float | None, float | None]:
    from stable_baselines3.common.env_util import make_vec_env

    from ptl_agents.metrics import success_thresholds

    env = make_vec_env(env_id, n_envs=1)
    try:
        return success_thresholds(env)
    finally:
        env.close()


if __name__ == "__main__":
    main()
