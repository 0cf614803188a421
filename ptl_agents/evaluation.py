"""Evaluation in the paper's table format, beside the hold-pose reference.

One agent per training seed; each runs ``n_episodes`` rollouts with deterministic
planning. A table row gives the mean ± std over the agents of the paper's
columns (reward, mean final score, SR_reward, SR_score, training time, number of
target datapoints) plus the rotation progress and the drop-free fraction, which
the paper lacks and without which holding cannot be told from rotating.
"""

from __future__ import annotations

import contextlib
import csv
import json
import pathlib
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.env_util import make_vec_env

from ptl_agents.metrics import EpisodeMetrics, evaluate_episodes, success_thresholds, summarize

COLUMNS = (
    "reward",
    "mean_final_score",
    "success_rate_reward",
    "success_rate_score",
    "drop_free_fraction",
    "rotation_progress",
    "training_time_min",
    "datapoints",
)
_SUMMARY_KEY = {"reward": "total_reward_mean"}
#: Reset noise of evaluation envs (``reset_noise_scale``: hand joints +-0.02 rad, Baoding
#: balls +-2 % of their radius in xy): small, so the task is unchanged, but every
#: episode starts elsewhere; a noise-free reset with deterministic planning repeats
#: one episode for the hold pose and the ground-truth planner.
EVAL_RESET_NOISE = 0.02
#: Seed of the evaluation envs: every table and benchmark evaluates on its episodes.
EVAL_SEED = 1000


class HoldPosePolicy:
    """The zero action: the hand holds its rest pose (the reference every agent must beat)."""

    def __init__(self, action_dim: int) -> None:
        self.action_dim = action_dim

    def predict(self, obs: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:  # fmt: skip
        """Zeros of shape (n_envs, action_dim)."""
        return np.zeros((len(obs), self.action_dim), dtype=np.float32), None


def evaluate_policy_row(
    policy: Any,
    env_id: str,
    n_episodes: int,
    seed: int,
    label: str,
    reset_noise: float = EVAL_RESET_NOISE,
    first_episode: int = 0,
    on_episode: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Metrics of one policy (anything with SB3's ``predict``) over ``n_episodes``.

    ``policy`` may also be a function of the evaluation VecEnv that returns one (for
    a policy that plans in the env, as :func:`ground_truth_row` uses). The env
    resets with ``reset_noise_scale=reset_noise`` (0: the noise-free rest state).
    ``reward_episode_std`` is the spread of the rollout rewards over episodes.
    """
    episodes, thresholds, policy = policy_episodes(
        policy, env_id, n_episodes, seed, reset_noise, first_episode, on_episode
    )
    return row_from_episodes(episodes, label, *thresholds, policy=policy)


def policy_episodes(
    policy: Any,
    env_id: str,
    n_episodes: int,
    seed: int,
    reset_noise: float = EVAL_RESET_NOISE,
    first_episode: int = 0,
    on_episode: Callable[[], None] | None = None,
) -> tuple[list[EpisodeMetrics], tuple[float | None, float | None], Any]:
    """The episodes of :func:`evaluate_policy_row`, the env's (RT, ST) and the policy.

    ``first_episode`` starts later in the same sequence of episodes (see
    :func:`~ptl_agents.metrics.evaluate_episodes`), so that a long evaluation can be
    run in parts and joined with :func:`row_from_episodes`.
    """
    env_kwargs = {"reset_noise_scale": reset_noise} if reset_noise else None
    env = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=env_kwargs)
    try:
        if not hasattr(policy, "predict") and callable(policy):
            policy = policy(env)
        episodes = evaluate_episodes(
            policy, env, n_episodes, True, first_episode=first_episode, on_episode=on_episode
        )
        return episodes, success_thresholds(env), policy
    finally:
        env.close()


def row_from_episodes(
    episodes: Sequence[EpisodeMetrics],
    label: str,
    reward_threshold: float | None,
    score_threshold: float | None,
    policy: Any = None,
) -> dict[str, Any]:
    """One seed's table row from its episodes (``policy`` gives the training time and steps)."""
    summary = summarize(list(episodes), reward_threshold, score_threshold)
    if not summary:
        raise ValueError("a row needs at least one episode")
    row: dict[str, Any] = {"label": label}
    for column in COLUMNS:
        row[column] = summary.get(_SUMMARY_KEY.get(column, column), float("nan"))
    row["training_time_min"] = getattr(policy, "training_seconds", 0.0) / 60.0
    row["datapoints"] = float(getattr(policy, "num_timesteps", 0))
    row["episodes"] = summary["episodes"]
    row["length_mean"] = summary["length_mean"]
    row["reward_episode_std"] = summary["total_reward_std"]
    return row


def evaluate_agents(
    agents: Sequence[Any],
    env_id: str,
    n_episodes: int = 10,
    seed: int = EVAL_SEED,
    label: str = "agent",
    include_hold_pose: bool = True,
    reset_noise: float = EVAL_RESET_NOISE,
    planning: dict[str, Any] | None = None,
    progress_bar: bool = False,
) -> list[dict[str, Any]]:
    """Table rows: the agents (one per training seed) aggregated, and the hold pose.

    :param agents: :class:`~ptl_agents.PTLAgent` objects or checkpoint paths.
    :param env_id: the evaluation env.
    :param n_episodes: rollouts per agent (K).
    :param seed: seed of the evaluation envs (the same start states for every agent).
    :param label: name of the agents' row.
    :param include_hold_pose: add the zero-action reference row.
    :param reset_noise: the evaluation envs' ``reset_noise_scale``.
    :param planning: evaluate with these settings instead of the agents' own (see
        :func:`apply_planning`; agent objects passed in keep them afterwards).
    :param progress_bar: show a progress bar over the episodes (rich), as
        ``learn(progress_bar=True)`` does over the steps.
    :return: rows with ``<column>`` (mean) and ``<column>_std`` (over agents) entries.
    """
    from ptl_agents.ptl import PTLAgent

    per_agent = []
    total = n_episodes * (len(agents) + include_hold_pose)
    with episode_progress(total, f"evaluating {label} on {env_id}", progress_bar) as advance:
        for agent in agents:
            if not hasattr(agent, "predict"):
                agent = PTLAgent.load(agent, env=gym.make(env_id))
            apply_planning(agent, planning)
            per_agent.append(evaluate_policy_row(agent, env_id, n_episodes, seed, label,
                                                 reset_noise, on_episode=advance))  # fmt: skip
        rows = [aggregate_rows(per_agent, label)]
        if include_hold_pose:
            rows.append(hold_pose_row(env_id, n_episodes, seed, reset_noise, on_episode=advance))
    return rows


@contextlib.contextmanager
def episode_progress(total: int, description: str, show: bool) -> Iterator[Callable[[], None]]:
    """A rich progress bar of ``total`` steps while the block runs (nothing unless
    ``show``); yields the function that advances it by one."""
    if not show:
        yield lambda: None
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TimeRemainingColumn())  # fmt: skip
    with Progress(*columns, transient=True) as progress:
        task = progress.add_task(description, total=total)
        yield lambda: progress.advance(task)


def apply_planning(agent: Any, planning: dict[str, Any] | None) -> None:
    """Evaluate with ``planning`` from now on (``ptl evaluate --plan``'s settings, as
    :func:`ptl_agents.cli.planning_overrides` gives them): ``as_trained`` drops the
    agent's evaluation planner first (plan as training does), then
    ``evaluation_planner`` (fields of :class:`~ptl_agents.settings.PlannerSettings`)
    overlays it and ``experimental`` sets its drop terms (see
    :meth:`~ptl_agents.PTLAgent.set_planning`)."""
    if not planning:
        return
    if planning.get("as_trained"):
        agent.set_planning(evaluation_planner=None)
    if planning.get("evaluation_planner"):
        agent.set_planning(evaluation_planner=dict(planning["evaluation_planner"]))
    if planning.get("experimental"):
        agent.set_planning(experimental=dict(planning["experimental"]))


def hold_pose_row(
    env_id: str,
    n_episodes: int = 10,
    seed: int = EVAL_SEED,
    reset_noise: float = EVAL_RESET_NOISE,
    on_episode: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """The reference row of the zero action (the hand holds its rest pose)."""
    action_dim = gym.make(env_id).action_space.shape[0]
    hold = HoldPosePolicy(action_dim)
    row = evaluate_policy_row(hold, env_id, n_episodes, seed, "", reset_noise,
                              on_episode=on_episode)  # fmt: skip
    return aggregate_rows([row], HOLD_POSE_LABEL)


def ground_truth_row(
    env_id: str,
    n_episodes: int = 10,
    seed: int = EVAL_SEED,
    label: str = "ground truth (simulator as model)",
    reset_noise: float = EVAL_RESET_NOISE,
    first_episode: int = 0,
    **planner_settings: Any,
) -> dict[str, Any]:
    """The oracle row: :class:`~ptl_agents.GroundTruthPolicy` evaluated as the agents are.

    :param first_episode: start at this episode of the sequence (to split or resume).
    :param planner_settings: :class:`~ptl_agents.GroundTruthPolicy` keywords
        (``horizon``, ``n_samples``, ``planner_kwargs``, ``n_threads``, ...).
    """
    from ptl_agents.ground_truth import GroundTruthPolicy

    def build(env: Any) -> GroundTruthPolicy:
        return GroundTruthPolicy(env, **planner_settings)

    row = evaluate_policy_row(build, env_id, n_episodes, seed, label, reset_noise, first_episode)
    return aggregate_rows([row], label)


def aggregate_rows(rows: list[dict[str, Any]], label: str) -> dict[str, Any]:
    """One table row from per-seed rows: each column's mean and its std over seeds."""
    out: dict[str, Any] = {"label": label, "seeds": len(rows)}
    for column in COLUMNS:
        values = np.array([r[column] for r in rows], dtype=float)
        out[column] = float(np.mean(values))
        out[f"{column}_std"] = float(np.std(values))
    out["episodes"] = float(np.sum([r.get("episodes", np.nan) for r in rows]))
    out["reward_episode_std"] = float(np.mean([r.get("reward_episode_std", np.nan) for r in rows]))
    return out


def format_table(rows: list[dict[str, Any]]) -> str:
    """A Markdown table: per column the mean, ``± std over seeds`` where there are several.

    ``reward sd (episodes)`` is the spread of the rollout rewards over episodes.
    """
    header = ["row", "seeds", "episodes", *COLUMNS, "reward sd (episodes)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        episodes = row.get("episodes", float("nan"))
        count = "n/a" if np.isnan(episodes) else f"{episodes:.0f}"
        cells = [row["label"], str(row["seeds"]), count]
        for column in COLUMNS:
            mean, std = row[column], row[f"{column}_std"]
            digits = 3 if "score" in column or "rate" in column or "fraction" in column else 1
            digits = 2 if column == "rotation_progress" else digits
            spread = f" ± {std:.{digits}f}" if row["seeds"] > 1 else ""
            cells.append("n/a" if np.isnan(mean) else f"{mean:.{digits}f}{spread}")
        episode_sd = row.get("reward_episode_std", float("nan"))
        cells.append("n/a" if np.isnan(episode_sd) else f"{episode_sd:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


HOLD_POSE_LABEL = "hold pose (zero action)"
#: What each column means and which way is better, for the caption of a table.
COLUMN_NOTES = (
    "reward: total reward of a rollout of up to 100 steps (higher is better; a drop "
    "costs about -500 on Baoding); mean_final_score: the paper's score over the last 5 "
    "steps (higher is better; Baoding ST = -0.02); success_rate_reward / _score: share "
    "of rollouts reaching the paper's RT / ST; drop_free_fraction: share of rollouts "
    "without a drop (higher is better); rotation_progress: how far the balls turned "
    "relative to the targets (1 = kept pace, 0 = no rotation, negative = the wrong way); "
    "training_time_min: minutes in learn(); datapoints: env steps trained on."
)


def verdict(rows: list[dict[str, Any]]) -> list[str]:
    """One plain sentence per learned row: does it beat the hold pose (mean reward)?"""
    hold = next((r for r in rows if r["label"] == HOLD_POSE_LABEL), None)
    if hold is None:
        return []
    lines = []
    for row in rows:
        if row is hold or row["label"].startswith("ground truth"):
            continue
        beats = row["reward"] > hold["reward"]
        lines.append(
            f"{row['label']}: {'beats' if beats else 'does not beat'} the hold pose "
            f"(reward {row['reward']:.1f} vs {hold['reward']:.1f}; drop-free "
            f"{row['drop_free_fraction']:.2f} vs {hold['drop_free_fraction']:.2f}; rotation "
            f"progress {row['rotation_progress']:.2f} vs {hold['rotation_progress']:.2f})"
        )
    return lines


def caption(rows: list[dict[str, Any]], env_id: str, details: str = "") -> str:
    """A table's caption: what was evaluated how, the verdicts and the column notes."""
    episodes = max((r.get("episodes", 0) / max(r["seeds"], 1) for r in rows), default=0)
    seeds = max((r["seeds"] for r in rows), default=1)
    spread = "mean ± std over seeds" if seeds > 1 else "one seed: no spread over seeds"
    lines = [
        f"Evaluation on {env_id}: {episodes:.0f} deterministic episodes per agent from "
        f"noisy resets (reset_noise_scale {EVAL_RESET_NOISE}); {spread}. {details}".strip(),
        "",
        *(f"- {line}" for line in verdict(rows)),
        "",
        f"Columns: {COLUMN_NOTES}",
    ]
    return "\n".join(lines)


def write_results(
    rows: list[dict[str, Any]], folder: str | pathlib.Path, name: str, caption_text: str = ""
) -> None:
    """Write ``name.md`` (``caption_text`` above the table), ``name.csv`` and ``name.json``."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    heading = f"{caption_text}\n\n" if caption_text else ""
    (folder / f"{name}.md").write_text(heading + format_table(rows) + "\n")
    (folder / f"{name}.json").write_text(json.dumps(rows, indent=2) + "\n")
    with open(folder / f"{name}.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
