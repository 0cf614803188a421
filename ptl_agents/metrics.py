"""Rollout metrics: total reward, mean final score, success rates (paper eq. 12-13), drops.

The paper's reward and score cannot tell rotating the Baoding balls from merely
holding them, so the drop-free fraction and, where the env reports ``rotation``
and ``target_rotation`` in ``info``, the rotation progress are reported too.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Steps averaged for the paper's mean final score.
FINAL_STEPS = 5


def first_env_attr(env: Any, name: str) -> Any:
    """``env.get_attr(name)`` of a VecEnv's first env, or None if it has no such attribute."""
    try:
        return env.get_attr(name, indices=[0])[0]
    except AttributeError:
        return None


def success_thresholds(env: Any) -> tuple[float | None, float | None]:
    """RT (``spec.reward_threshold``, else the task's) and ST (``task.score_threshold``)."""
    task = first_env_attr(env, "task")
    spec = first_env_attr(env, "spec")
    rt = getattr(spec, "reward_threshold", None) if spec is not None else None
    if rt is None:
        rt = getattr(task, "reward_threshold", None)
    return rt, getattr(task, "score_threshold", None)


@dataclass(frozen=True)
class EpisodeMetrics:
    """What one finished rollout scored."""

    total_reward: float
    #: Mean of ``info["score"]`` over the last 5 steps; NaN if the env reports no score.
    mean_final_score: float
    length: int
    #: ``info["is_drop"]`` at some step, or (without it) a termination before the time limit.
    dropped: bool
    #: ``info["rotation"] / info["target_rotation"]`` at the last step; NaN if not reported.
    #: Noisy for rollouts that drop within a few steps: the targets have barely turned and
    #: a falling ball swings the ball line; read it beside ``dropped``.
    rotation_progress: float


class EpisodeTracker:
    """Accumulates per-env step results into :class:`EpisodeMetrics` as episodes end.

    :param n_envs: number of envs stepped together.
    :param final_steps: steps averaged for the mean final score.
    """

    def __init__(self, n_envs: int, final_steps: int = FINAL_STEPS) -> None:
        self.n_envs, self.final_steps = int(n_envs), int(final_steps)
        self.reset()

    def reset(self) -> None:
        """Forget the episodes in progress."""
        self._reward = np.zeros(self.n_envs)
        self._length = np.zeros(self.n_envs, dtype=np.int64)
        self._dropped = np.zeros(self.n_envs, dtype=bool)
        self._scores = [deque(maxlen=self.final_steps) for _ in range(self.n_envs)]

    def update(
        self, rewards: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]
    ) -> list[EpisodeMetrics]:
        """Add one vectorized step; returns the episodes that ended with it."""
        finished = []
        for i in range(self.n_envs):
            info = infos[i]
            self._reward[i] += float(rewards[i])
            self._length[i] += 1
            self._scores[i].append(float(info.get("score", np.nan)))
            truncated = bool(info.get("TimeLimit.truncated", False))
            self._dropped[i] |= bool(info.get("is_drop", dones[i] and not truncated))
            if dones[i]:
                finished.append(self._finish(i, info))
        return finished

    def _finish(self, i: int, info: dict[str, Any]) -> EpisodeMetrics:
        target = info.get("target_rotation")
        progress = float(info["rotation"]) / target if target and "rotation" in info else np.nan
        metrics = EpisodeMetrics(
            total_reward=float(self._reward[i]),
            mean_final_score=float(np.mean(self._scores[i])),
            length=int(self._length[i]),
            dropped=bool(self._dropped[i]),
            rotation_progress=progress,
        )
        self._reward[i], self._length[i], self._dropped[i] = 0.0, 0, False
        self._scores[i].clear()
        return metrics


class EpisodeTotals:
    """Running sums over finished rollouts, cheap to keep for a whole run.

    An agent keeps one over its training rollouts, so a benchmark can say how its
    training rollouts went between two evaluations (:meth:`since`) without keeping
    every episode. Plain floats: it pickles with the agent.
    """

    def __init__(self) -> None:
        self.episodes = 0
        self.drops = 0
        self.length = 0
        self.reward = 0.0
        #: Episodes that report a rotation progress, and the sum of their progress.
        self.rotation_episodes = 0
        self.rotation_progress = 0.0

    def add(self, episodes: list[EpisodeMetrics]) -> None:
        """Count these finished rollouts."""
        for episode in episodes:
            self.episodes += 1
            self.drops += int(episode.dropped)
            self.length += int(episode.length)
            self.reward += float(episode.total_reward)
            if math.isfinite(episode.rotation_progress):
                self.rotation_episodes += 1
                self.rotation_progress += float(episode.rotation_progress)

    def as_dict(self) -> dict[str, float]:
        """The sums, as plain numbers (for a JSON file)."""
        return dict(vars(self))

    def since(self, earlier: dict[str, float] | None = None) -> dict[str, float]:
        """Means over the rollouts counted after ``earlier`` (an :meth:`as_dict`; None:
        all): ``episodes``, ``drop_free_fraction``, ``length_mean``,
        ``total_reward_mean``, ``rotation_progress``; NaN where no rollout counts."""
        now = self.as_dict()
        earlier = earlier or {}
        delta = {key: value - earlier.get(key, 0) for key, value in now.items()}
        n, turned = delta["episodes"], delta["rotation_episodes"]
        return {
            "episodes": float(n),
            "drop_free_fraction": 1.0 - delta["drops"] / n if n else math.nan,
            "length_mean": delta["length"] / n if n else math.nan,
            "total_reward_mean": delta["reward"] / n if n else math.nan,
            "rotation_progress": delta["rotation_progress"] / turned if turned else math.nan,
        }


def summarize(
    episodes: list[EpisodeMetrics],
    reward_threshold: float | None = None,
    score_threshold: float | None = None,
) -> dict[str, float]:
    """Means over rollouts; the success rates are eq. 12 (reward >= RT) and 13 (score >= ST).

    Metrics the env does not provide (scores, rotation, thresholds) are left out.
    """
    if not episodes:
        return {}
    reward = np.array([e.total_reward for e in episodes])
    score = np.array([e.mean_final_score for e in episodes])
    progress = np.array([e.rotation_progress for e in episodes])
    out = {
        "episodes": float(len(episodes)),
        "total_reward_mean": float(reward.mean()),
        "total_reward_std": float(reward.std()),
        "length_mean": float(np.mean([e.length for e in episodes])),
        "drop_free_fraction": float(1.0 - np.mean([e.dropped for e in episodes])),
    }
    if reward_threshold is not None:
        out["success_rate_reward"] = float(np.mean(reward >= reward_threshold))
    if np.isfinite(score).all():
        out["mean_final_score"] = float(score.mean())
        if score_threshold is not None:
            out["success_rate_score"] = float(np.mean(score >= score_threshold))
    if np.isfinite(progress).all():
        out["rotation_progress"] = float(progress.mean())
    return out


def evaluate_episodes(
    model: Any,
    env: Any,
    n_episodes: int = 10,
    deterministic: bool = True,
    first_episode: int = 0,
    on_episode: Callable[[], None] | None = None,
) -> list[EpisodeMetrics]:
    """Run ``model.predict`` (an SB3 model or policy) on a VecEnv for ``n_episodes`` rollouts.

    For a planning model (one with a ``planner``, as :class:`~ptl_agents.PTLAgent` and
    :class:`~ptl_agents.MPCPolicy`), deterministic episodes each draw their own fixed
    planner noise (``planner.deterministic_episode`` is the number of episodes
    finished so far): the same start state would otherwise repeat one episode
    ``n_episodes`` times. The run is reproducible, and its first episode is the one
    plain ``predict(..., deterministic=True)`` calls give.

    :param first_episode: start at this episode of the sequence (its start state and
        planner noise), so that a long evaluation can be split into parts or resumed:
        episodes ``k..k+n-1`` equal those of one run of ``k + n`` episodes (with
        ``deterministic=True``: stochastic planning draws from a running generator). Needs an
        env whose start states depend only on the reset count (the ptl_gym envs: the
        steps draw no randomness) and a single env.
    :param on_episode: called once per finished episode (a progress bar's advance).
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if first_episode < 0 or int(first_episode) != first_episode:
        raise ValueError(f"first_episode must be a whole number >= 0, got {first_episode}")
    if first_episode and env.num_envs != 1:
        raise ValueError(f"first_episode needs a single-env VecEnv, got {env.num_envs} envs")
    planner = getattr(getattr(model, "policy", model), "planner", None)
    previous = getattr(planner, "deterministic_episode", 0)
    tracker = EpisodeTracker(env.num_envs)
    obs = env.reset()
    for _ in range(int(first_episode)):
        obs = env.reset()
    state, starts = None, np.ones(env.num_envs, dtype=bool)
    episodes: list[EpisodeMetrics] = []
    try:
        while len(episodes) < n_episodes:
            if planner is not None:
                planner.deterministic_episode = int(first_episode) + len(episodes)
            actions, state = model.predict(
                obs, state=state, episode_start=starts, deterministic=deterministic
            )
            obs, rewards, dones, infos = env.step(actions)
            before = len(episodes)
            episodes.extend(tracker.update(rewards, dones, infos))
            if on_episode is not None:
                for _ in range(min(len(episodes), n_episodes) - before):
                    on_episode()
            starts = dones
    finally:
        if planner is not None:
            planner.deterministic_episode = previous
    return episodes[:n_episodes]
