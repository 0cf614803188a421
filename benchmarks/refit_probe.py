"""The model on the same data: fresh fits of a finished run's buffer beside its own model.

A run's model is warm-started through hundreds of capped trainings. Is a better model
in the data it collected? This probe keeps the data fixed and changes only the fit: it
loads a run folder (``agent.zip``, ``replay_buffer.npz``, ``config.yaml``, as
``learning_speed.py`` and ``ptl train`` write them), builds a new agent from the run's
config with ``--members`` ensemble members (one row per value), fits it afresh on the
whole buffer for ``--steps`` gradient steps (:meth:`~ptl_agents.PTLAgent.refit_model`)
and evaluates every model, the run's own first, on the same ``--episodes`` distinct
episodes (evaluation seed, reset noise) with the run's evaluation planner, beside the
hold pose.

Each row also gets the one-step validation loss (eq. 7 per member, on the buffer's
held-out trajectories, every tenth: the rows the fits never train on), the fit's
gradient steps and its wall seconds, so a lower loss can be read against what the
planner does with it (2026-12-19: lower loss did not mean fewer drops).

``--ranking-states K`` (0: off) adds how well each model ranks the planner's
candidates, the quantity MPPI acts on: at ``K`` states, every ``--ranking-every``-th
step of episodes that the run's own model plans (deterministically, with its evaluation
planner, from the evaluation seed: the states that planner visits),
``--ranking-candidates`` sequences are drawn around the plan as the evaluation planner
draws them, scored by every model
(the evaluation planner's risk aversion) and by the simulator from the env's exact
state (:class:`~ptl_agents.GroundTruthPolicy`'s returns), and per state the Spearman
correlation of the two and the share of the model's top tenth that is in the true top
tenth are averaged (``rank_correlation``, ``top_tenth_overlap``; 1 is perfect, 0 is
chance for the correlation and 0.1 for the overlap), with the share of the model's top
tenth that truly drops a ball within the horizon (``top_tenth_drops``: what a planner
that trusts the model's best candidates risks), how far MPPI's first action under the
model's scores lands from the one under the true returns, relative to the true
update (``step_error``), and the mean cosine of those action errors at consecutive
ranked states (``step_error_persistence``: near 0 for fresh luck, near 1 for a bias
that pushes the plan the same way; rank at every step, ``--ranking-every 1``, to read
it beside the noisy oracle's, which is per step). ``--ranking-plan NAME=VALUE`` draws the
candidates with other MPPI settings (e.g. ``sigma=0.9``, PDDM's, to compare with the
noisy oracle of ``examples/ground_truth.py --return-noise``).

``--fit KEY=VALUE`` (repeatable) changes a setting of the fresh fits by its dotted
path, as ``ptl train``'s overrides do (e.g. ``model.net_arch=[500,500]``,
``experimental.loss_horizon=4``, ``fitting.train_noise=0.01``): a model lever screened
at fixed data, by its loss, its ranking and its planning, in minutes instead of a
120-minute run.

    python benchmarks/refit_probe.py RUN_FOLDER [--env PTL-Baoding-Big-v0]
        [--steps 20000] [--members 3,5] [--fit KEY=VALUE ...] [--episodes 20 (0: none)]
        [--eval-seed 1000]
        [--reset-noise 0.02] [--seed 0] [--threads 1] [--ranking-states 0
        [--ranking-candidates 200] [--ranking-every 5] [--ranking-plan sigma=0.9]]
        [--reuse-fits DIR] [--output DIR]

Outputs in ``--output`` (default ``RUN_FOLDER/refit_probe``): ``results.md``,
``results.csv``, ``results.json`` and one ``members<E>/`` per fit (``agent.zip`` and
``fit.json``; with ``--fit`` the folder name carries the overrides, e.g.
``members3_net_arch-500-500``); ``--reuse-fits DIR`` loads those of an earlier probe's
output instead of fitting again (e.g. to add ``--ranking-states`` to it with
``--episodes 0``).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import pathlib
import re
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import yaml

import ptl_gym  # noqa: F401  (registers the env ids)
from ptl_agents import PTLAgent
from ptl_agents import config as cfg
from ptl_agents.evaluation import (
    EVAL_RESET_NOISE,
    EVAL_SEED,
    evaluate_policy_row,
    hold_pose_row,
)
from ptl_agents.fitting import held_out_rows
from ptl_agents.ground_truth import (
    RANKING_MEASURES,
    GroundTruthPolicy,
    mean_ranking,
    planned_step_error,
    ranking_quality,
)
from ptl_agents.planners import make_planner
from ptl_agents.policies import warm_start_means
from ptl_agents.run_folders import AGENT_FILE, BUFFER_FILE

#: Keys a run's ``config.yaml`` holds beside the agent's keywords (``cfg.save``'s extras).
RUN_EXTRAS = ("command", "env", "preset")
#: Columns of the table, after the row's name.
FIT_COLUMNS = ("members", "gradient_steps", "fit_seconds", "validation_loss")
RANKING_COLUMNS = RANKING_MEASURES
#: Beside each saved fit: its gradient steps, wall seconds and seed (``--reuse-fits``).
FIT_FILE = "fit.json"
EVAL_COLUMNS = (
    "reward",
    "mean_final_score",
    "drop_free_fraction",
    "rotation_progress",
    "success_rate_reward",
    "success_rate_score",
    "reward_episode_std",
)


def run_config(folder: pathlib.Path) -> dict[str, Any]:
    """The run's resolved config (``config.yaml``; one of before the settings groups is
    read grouped), checked by :func:`cfg.validate`."""
    path = folder / "config.yaml"
    if not path.exists():
        raise FileNotFoundError(f"{folder} has no config.yaml: not a run folder of "
                                "learning_speed.py or `ptl train`")  # fmt: skip
    config = yaml.safe_load(path.read_text()) or {}
    for key in RUN_EXTRAS:
        config.pop(key, None)
    try:
        config = cfg.normalized(config)
    except cfg.ConfigError:
        pass  # validate says what is wrong with it
    return cfg.validate(config)


def validation_loss(agent: PTLAgent) -> float:
    """Eq. 7 per member on the buffer's held-out trajectories (every tenth), as the
    agent's own trainings log it (``train/model_val_loss``)."""
    data = agent.replay_buffer.transitions()
    held_out = held_out_rows(data["trajectory"])
    if not held_out.any():
        return float("nan")
    obs, action, next_obs = (
        torch.as_tensor(data[k][held_out], dtype=torch.float32, device=agent.device)
        for k in ("obs", "action", "next_obs")
    )
    return agent._validation_loss(obs, action, next_obs)


def fit_config(folder: pathlib.Path, members: int, overrides: list[str] = ()) -> dict[str, Any]:
    """The run's config with ``members`` members and the ``--fit KEY=VALUE`` overrides
    (dotted paths, e.g. ``model.net_arch=[500,500]``), checked by :func:`cfg.validate`."""
    config = run_config(folder)
    config["model"] = {**config["model"], "ensemble_size": int(members)}
    for text in overrides:
        cfg.set_path(config, *cfg.parse_override(text))
    return cfg.normalized(cfg.validate(config))


def fit_name(members: int, overrides: list[str] = ()) -> str:
    """The folder of a fit: ``members3``, or ``members3_net_arch-500-500`` with overrides."""
    slug = "_".join(re.sub(r"[^A-Za-z0-9_.]+", "-", text).strip("-") for text in overrides)
    return f"members{members}" + (f"_{slug}" if slug else "")


def fresh_fit(
    folder: pathlib.Path,
    env_id: str,
    members: int,
    steps: int,
    seed: int,
    env_steps: int = 0,
    overrides: list[str] = (),
) -> tuple[PTLAgent, float]:
    """A new agent from the run's config with ``members`` members (and ``overrides``,
    :func:`fit_config`), fitted on its buffer.

    ``env_steps`` becomes the agent's ``num_timesteps``: the run collected its data, so
    its tables (``ptl evaluate``) count the run's steps. Returns the agent and the fit's
    wall seconds.
    """
    config = fit_config(folder, members, overrides)
    agent = PTLAgent("MPCPolicy", env_id, seed=seed, **cfg.agent_kwargs(config))
    agent.load_replay_buffer(folder / BUFFER_FILE)
    agent.num_timesteps = int(env_steps)
    start = time.perf_counter()
    agent.refit_model(steps)
    return agent, time.perf_counter() - start


def probe_row(agent: PTLAgent, label: str, args: argparse.Namespace, **fit: Any) -> dict:
    """One table row: the fit's columns, the validation loss and the evaluation."""
    row: dict[str, Any] = {"label": label}
    if args.episodes:
        row = evaluate_policy_row(agent, args.env, args.episodes, args.eval_seed, label,
                                  args.reset_noise)  # fmt: skip
    row.update(fit)
    row["members"] = agent.policy.dynamics.ensemble_size
    row["validation_loss"] = validation_loss(agent)
    return row


def ranking_scores(
    driver: PTLAgent,
    agents: list[Any],
    env: gym.Env,
    n_states: int,
    n_candidates: int,
    seed: int,
    threads: int,
    every: int = 1,
    candidate_kwargs: dict[str, Any] | None = None,
) -> list[dict[str, float]]:
    """Per agent the means over states of :func:`~ptl_agents.ground_truth.ranking_quality`
    against the simulator's returns: rank correlation (all candidates, and among those
    that keep the balls), top-tenth overlap, and the share of its top tenth that truly
    drops within the horizon; with MPPI candidates, how far MPPI's first action lands
    from the true returns' (``step_error``) and how alike those errors are from one
    ranked state to the next (``step_error_persistence``, ``every`` steps apart).

    ``driver`` (the run's model) plans episodes of ``env`` deterministically; at every
    ``every``-th of its steps, ``n_states`` in all, the same candidates are scored by every
    agent (its ``policy.predicted_returns``) and by the simulator from the env's exact
    state. ``candidate_kwargs`` (MPPI keywords, e.g. ``{"sigma": 0.9}``) change how the
    candidates are drawn, not how the driver plans.
    """
    policy = driver.policy
    kwargs = {**policy.evaluation_planner_kwargs(), **(candidate_kwargs or {})}
    scoring = policy.evaluation_scoring()
    # each model keeps its own drop-risk weight (predicted_returns' default), as before
    risk, margin = scoring["risk_aversion"], scoring["drop_margin"]
    sampler = make_planner(policy.planner_name, policy.action_dim, policy.horizon, n_candidates,
                           seed, **kwargs)  # fmt: skip
    oracle = GroundTruthPolicy(env, horizon=policy.horizon, n_samples=n_candidates,
                               n_threads=threads)  # fmt: skip
    generator = torch.Generator().manual_seed(seed)
    measured: list[list[dict[str, float]]] = [[] for _ in agents]
    kappa = getattr(sampler, "kappa", None)  # MPPI's: the step errors need its weights
    step_errors: list[list[torch.Tensor | None]] = [[] for _ in agents]
    obs, _ = env.reset(seed=seed)
    state, start = None, True
    for step in range(n_states * every):
        if step % every == 0:
            obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32)[None])
            mean = warm_start_means(state, np.array([start]), 1, policy.horizon,
                                    policy.action_dim)  # fmt: skip
            candidates, _ = sampler.sample(torch.as_tensor(mean), generator)
            true, drops = oracle.returns_and_drops(obs_t, candidates)
            for agent, records, errors in zip(agents, measured, step_errors, strict=True):
                predicted = agent.policy.predicted_returns(
                    obs_t, candidates, risk_aversion=risk, drop_margin=margin
                )[0]
                error = None
                if kappa is not None:
                    error = planned_step_error(predicted, true[0], candidates[0], kappa)
                    errors.append(error)
                records.append(ranking_quality(predicted, true[0], drops[0], error))
        action, state = driver.predict(obs, state, episode_start=np.array([start]),
                                       deterministic=True)  # fmt: skip
        obs, _, terminated, truncated, _ = env.step(action)
        start = terminated or truncated
        if start:
            obs, _ = env.reset()
            for errors in step_errors:
                errors.append(None)  # the next state does not follow this one
    return [mean_ranking(records, errors)
            for records, errors in zip(measured, step_errors, strict=True)]  # fmt: skip


def write_atomically(path: pathlib.Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file, so no half file is left."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text)
    partial.replace(path)


def table_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows cut to the table's columns (``row`` first; empty where a row has none)."""
    columns = (*FIT_COLUMNS, *RANKING_COLUMNS, *EVAL_COLUMNS)
    return [{"row": r["label"], **{c: r.get(c, "") for c in columns}} for r in rows]


def markdown(rows: list[dict[str, Any]]) -> str:
    """A Markdown table of :func:`table_rows`: losses to 4 digits, fractions to 3."""

    def cell(column: str, value: Any) -> str:
        if isinstance(value, str):
            return value
        if column in ("members", "gradient_steps"):
            return f"{value:,.0f}"
        digits = {"validation_loss": 4, "fit_seconds": 0, "reward": 1, "rank_correlation": 3,
                  "reward_episode_std": 1, "rotation_progress": 2}.get(column, 3)  # fmt: skip
        return f"{value:.{digits}f}"

    table = table_rows(rows)
    columns = list(table[0])
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(c, r[c]) for c in columns) + " |" for r in table]
    return "\n".join(lines)


def write_results(rows: list[dict[str, Any]], output: pathlib.Path, header: str) -> None:
    """``results.md`` (the table under ``header``), ``results.csv`` and ``results.json``."""
    output.mkdir(parents=True, exist_ok=True)
    table = table_rows(rows)
    write_atomically(output / "results.json", json.dumps(table, indent=1, default=float))
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(table[0]))
    writer.writeheader()
    writer.writerows(table)
    write_atomically(output / "results.csv", text.getvalue())
    write_atomically(output / "results.md", f"{header}\n\n{markdown(rows)}\n")


def parse_members(text: str) -> list[int]:
    """``"3,5"`` -> ``[3, 5]``; every entry a whole number >= 1."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(
            f"--members takes whole numbers >= 1 separated by commas, got {text!r}"
        )
    return values


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=pathlib.Path, help="a finished run's folder")
    parser.add_argument("--env", default="PTL-Baoding-Big-v0")
    parser.add_argument("--steps", type=int, default=20_000, help="gradient steps per fit")
    parser.add_argument("--members", type=parse_members, default=[3],
                        help="ensemble sizes of the fresh fits, e.g. 3,5")  # fmt: skip
    parser.add_argument("--fit", action="append", default=[], metavar="KEY=VALUE",
                        help="a setting of the fresh fits by its dotted path, e.g. "
                             "model.net_arch=[500,500] "
                             "(repeatable; the run's own value otherwise)")  # fmt: skip
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--reset-noise", type=float, default=EVAL_RESET_NOISE)
    parser.add_argument("--seed", type=int, default=0, help="seed of the fresh fits")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--ranking-states",
        type=int,
        default=0,
        help="states at which the models rank candidates (0: off)",
    )
    parser.add_argument("--ranking-candidates", type=int, default=200)
    parser.add_argument("--ranking-every", type=int, default=5,
                        help="rank at every k-th step (spreads the states)")  # fmt: skip
    parser.add_argument("--ranking-plan", action="append", default=[], metavar="NAME=VALUE",
                        help="an MPPI keyword of the ranked candidates, e.g. sigma=0.9 "
                             "(default: the evaluation planner's)")  # fmt: skip
    parser.add_argument("--reuse-fits", type=pathlib.Path, default=None, metavar="DIR",
                        help="load the fits an earlier probe saved in DIR instead")  # fmt: skip
    parser.add_argument("--output", type=pathlib.Path, default=None)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.episodes < 0:
        parser.error(f"--steps must be >= 1 and --episodes >= 0 (0: no evaluation), got "
                     f"{args.steps}, {args.episodes}")  # fmt: skip
    if args.ranking_states < 0 or args.ranking_candidates < 10 or args.ranking_every < 1:
        parser.error(f"--ranking-states must be >= 0, --ranking-candidates >= 10 and "
                     f"--ranking-every >= 1, got {args.ranking_states}, "
                     f"{args.ranking_candidates}, {args.ranking_every}")  # fmt: skip
    for name in (AGENT_FILE, BUFFER_FILE):
        if not (args.run / name).exists():
            parser.error(f"{args.run} has no {name}: not a finished run folder")
    candidate_kwargs = {}
    for item in args.ranking_plan:
        name, _, text = item.partition("=")
        allowed = cfg.planner_keys(run_config(args.run)["planner"]["kind"])
        if name not in allowed or not text:
            parser.error(f"--ranking-plan takes NAME=VALUE with NAME one of {allowed}, "
                         f"got {item!r}")  # fmt: skip
        candidate_kwargs[name] = yaml.safe_load(text)
    try:
        for members in args.members:
            fit_config(args.run, members, args.fit)
    except (cfg.ConfigError, ValueError) as err:
        parser.error(f"--fit: {err}")
    torch.set_num_threads(args.threads)
    output = args.output or args.run / "refit_probe"
    settings = "".join(f", {text}" for text in args.fit)

    run_agent = PTLAgent.load(args.run / AGENT_FILE, env=gym.make(args.env))
    run_agent.load_replay_buffer(args.run / BUFFER_FILE)
    steps_seen = run_agent.num_timesteps
    rows, agents = [probe_row(run_agent, "the run's model", args)], [run_agent]
    for members in args.members:
        name = fit_name(members, args.fit)
        saved = None if args.reuse_fits is None else args.reuse_fits / name
        if saved is not None and (saved / AGENT_FILE).exists():
            folder = saved
            agent = PTLAgent.load(folder / AGENT_FILE, env=gym.make(args.env))
            agent.load_replay_buffer(args.run / BUFFER_FILE)
            if agent.policy.dynamics.ensemble_size != members:
                raise ValueError(f"{folder / AGENT_FILE} has {agent.policy.dynamics.ensemble_size}"
                                 f" members, not {members}: not this probe's fit")  # fmt: skip
            fit_file = folder / FIT_FILE
            fit = json.loads(fit_file.read_text()) if fit_file.exists() else {}
            if fit.get("overrides", []) != args.fit:
                raise ValueError(f"{fit_file} was fitted with --fit {fit.get('overrides', [])}, "
                                 f"not {args.fit}: not this probe's fit")  # fmt: skip
        else:
            agent, seconds = fresh_fit(args.run, args.env, members, args.steps, args.seed,
                                       steps_seen, args.fit)  # fmt: skip
            fit = {"gradient_steps": args.steps, "fit_seconds": seconds, "fit_seed": args.seed,
                   "overrides": args.fit}  # fmt: skip
            folder = output / name
            agent.save(folder / AGENT_FILE)
            write_atomically(folder / FIT_FILE, json.dumps(fit))
        rows.append(probe_row(agent, f"fresh fit, {members} members{settings}", args,
                              gradient_steps=fit.get("gradient_steps", ""),
                              fit_seconds=fit.get("fit_seconds", "")))  # fmt: skip
        agents.append(agent)
        print(markdown(rows[-1:]), flush=True)
    if args.ranking_states:
        env = gym.make(args.env, reset_noise_scale=args.reset_noise)
        scores = ranking_scores(run_agent, agents, env, args.ranking_states,
                                args.ranking_candidates, args.eval_seed, args.threads,
                                args.ranking_every, candidate_kwargs)  # fmt: skip
        for row, score in zip(rows, scores, strict=True):
            row.update(score)
    if args.episodes:
        rows.append(hold_pose_row(args.env, args.episodes, args.eval_seed, args.reset_noise))
    ranking = ""
    if args.ranking_states:
        ranking = (f"ranking: {args.ranking_candidates} candidates at {args.ranking_states} "
                   f"states, every {args.ranking_every}th step of the run's model's "
                   "episodes" + "".join(f", {item}" for item in args.ranking_plan)
                   + "; ")  # fmt: skip
    fits = f"{args.steps:,} gradient steps each (fit seed {args.seed}{settings})"
    if args.reuse_fits is not None:  # the saved fits' own steps are in the table
        fits = f"fits loaded from `{args.reuse_fits}` where saved, else {fits}"
    header = (f"Fresh fits of `{args.run}` ({steps_seen:,} env steps), {fits}; "
              f"{args.episodes} episodes, "
              f"evaluation seed {args.eval_seed}, reset noise {args.reset_noise}; {ranking}"
              f"torch {torch.__version__}, {args.threads} thread(s).")  # fmt: skip
    write_results(rows, output, header)
    print(markdown(rows))
    print(f"written: {output}/results.md, results.csv, results.json")
    return rows


if __name__ == "__main__":
    main()
