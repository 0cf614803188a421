"""Replay of whole trajectories: SB3's ``ReplayBuffer`` plus trajectory bookkeeping.

A trajectory is the run of steps one env adds between episode starts; it ends
at ``done`` (termination, or a time limit: ``infos[i]["TimeLimit.truncated"]``).
The buffer keeps, per trajectory, its total reward, mean final score (mean of
``infos[i]["score"]`` over its last ``final_steps`` steps), length and an origin
tag (e.g. ``"target"`` or ``"source"``), and can remove whole trajectories. A
removed trajectory, or one the circular storage has begun to overwrite, is
marked invalid and ``sample`` never returns its steps.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

FINAL_STEPS = 5


class TrajectoryReplayBuffer(ReplayBuffer):
    """SB3 ``ReplayBuffer`` that knows trajectory boundaries and per-trajectory summaries.

    :param buffer_size: maximum number of steps stored (per env column, as SB3).
    :param observation_space: observation space (a flat ``Box``).
    :param action_space: action space.
    :param device: device of the sampled tensors.
    :param n_envs: number of parallel envs adding steps.
    :param optimize_memory_usage: not supported (trajectory removal needs explicit
        ``next_observations``); must be False.
    :param handle_timeout_termination: as SB3: a time-limit end is not a termination.
    :param final_steps: steps averaged for the mean final score (paper: 5).
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: torch.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        final_steps: int = FINAL_STEPS,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError(
                "TrajectoryReplayBuffer does not support optimize_memory_usage=True: removing "
                "a trajectory needs each step's own next observation"
            )
        if final_steps < 1:
            raise ValueError(f"final_steps must be >= 1, got {final_steps}")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.final_steps = int(final_steps)
        #: Tag given to trajectories started from now on.
        self.origin = "target"
        self.step_trajectory = np.full((self.buffer_size, self.n_envs), -1, dtype=np.int64)
        self.scores = np.full((self.buffer_size, self.n_envs), np.nan, dtype=np.float32)
        self._open = np.full(self.n_envs, -1, dtype=np.int64)
        self._traj: dict[str, list[Any]] = {
            key: [] for key in ("env", "start", "length", "total_reward", "final_score", "origin")
        }
        self._traj_valid = np.zeros(0, dtype=bool)
        self._traj_complete = np.zeros(0, dtype=bool)

    # --- adding ----------------------------------------------------------------------
    @property
    def n_trajectories(self) -> int:
        """Trajectories ever started (removed ones included); ids are 0..n-1."""
        return len(self._traj["env"])

    def _start_trajectory(self, env_index: int) -> int:
        tid = self.n_trajectories
        for key, value in zip(
            self._traj, (env_index, self.pos, 0, 0.0, np.nan, self.origin), strict=True
        ):
            self._traj[key].append(value)
        self._traj_valid = np.append(self._traj_valid, True)
        self._traj_complete = np.append(self._traj_complete, False)
        self._open[env_index] = tid
        return tid

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SB3's ``add``; also files the step under its env's current trajectory."""
        overwritten = self.step_trajectory[self.pos]
        self._traj_valid[overwritten[overwritten >= 0]] = False
        reward = np.asarray(reward, dtype=np.float64).reshape(self.n_envs)
        done = np.asarray(done, dtype=bool).reshape(self.n_envs)
        for env_index in range(self.n_envs):
            tid = self._open[env_index]
            if tid < 0:
                tid = self._start_trajectory(env_index)
            self.step_trajectory[self.pos, env_index] = tid
            self.scores[self.pos, env_index] = infos[env_index].get("score", np.nan)
            self._traj["length"][tid] += 1
            self._traj["total_reward"][tid] += float(reward[env_index])
        ended_pos = self.pos
        super().add(obs, next_obs, action, reward, done, infos)
        for env_index in np.flatnonzero(done):
            self._close(int(self._open[env_index]), ended_pos)

    def _close(self, tid: int, last_pos: int) -> None:
        self._traj["final_score"][tid] = self._final_score(tid, last_pos)
        self._traj_complete[tid] = True
        self._open[self._traj["env"][tid]] = -1

    def _final_score(self, tid: int, last_pos: int) -> float:
        n = min(self.final_steps, self._traj["length"][tid])
        rows = (last_pos - np.arange(n)) % self.buffer_size
        scores = self.scores[rows, self._traj["env"][tid]]
        return float(np.mean(scores)) if np.isfinite(scores).all() else float("nan")

    def end_open_trajectories(self) -> None:
        """Close every env's unfinished trajectory (call when the envs are reset early)."""
        for env_index in range(self.n_envs):
            tid = int(self._open[env_index])
            if tid >= 0:
                self._close(tid, (self.pos - 1) % self.buffer_size)

    def reset(self) -> None:
        """Empty the buffer, trajectory records included."""
        super().reset()
        if hasattr(self, "step_trajectory"):
            self.step_trajectory.fill(-1)
            self.scores.fill(np.nan)
            self._open.fill(-1)
            for values in self._traj.values():
                values.clear()
            self._traj_valid = np.zeros(0, dtype=bool)
            self._traj_complete = np.zeros(0, dtype=bool)

    # --- trajectories ----------------------------------------------------------------
    def valid_trajectory_ids(self) -> np.ndarray:
        """Ids of the trajectories still stored whole, in insertion order."""
        return np.flatnonzero(self._traj_valid)

    def trajectory_summaries(self) -> dict[str, np.ndarray]:
        """One entry per stored trajectory, in insertion order.

        Keys: ``id``, ``total_reward``, ``mean_final_score`` (NaN without scores),
        ``length``, ``origin``, ``env_index``, ``complete``.
        """
        ids = self.valid_trajectory_ids()
        final = np.array(self._traj["final_score"], dtype=np.float64)
        for tid in ids[~self._traj_complete[ids]]:
            last = (self._traj["start"][tid] + self._traj["length"][tid] - 1) % self.buffer_size
            final[tid] = self._final_score(int(tid), last)
        return {
            "id": ids,
            "total_reward": np.array(self._traj["total_reward"], dtype=np.float64)[ids],
            "mean_final_score": final[ids],
            "length": np.array(self._traj["length"], dtype=np.int64)[ids],
            "origin": np.array(self._traj["origin"], dtype=object)[ids].astype(str),
            "env_index": np.array(self._traj["env"], dtype=np.int64)[ids],
            "complete": self._traj_complete[ids].copy(),
        }

    def remove_trajectories(self, ids: Any) -> None:
        """Remove whole trajectories by id; their steps are never sampled again."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        bad = ids[(ids < 0) | (ids >= self.n_trajectories)]
        if bad.size:
            raise ValueError(
                f"unknown trajectory ids {bad.tolist()}; "
                f"ids run from 0 to {self.n_trajectories - 1}"
            )
        self._traj_valid[ids] = False
        for tid in ids:
            env_index = self._traj["env"][tid]
            if self._open[env_index] == tid:
                # The env's next steps start a new trajectory rather than joining a removed one.
                self._open[env_index] = -1

    def valid_mask(self) -> np.ndarray:
        """(steps stored, n_envs) mask of the steps that may be sampled."""
        upper = self.buffer_size if self.full else self.pos
        tids = self.step_trajectory[:upper]
        mask = tids >= 0
        mask[mask] = self._traj_valid[tids[mask]]
        return mask

    def n_valid_steps(self) -> int:
        """Number of steps that may be sampled."""
        return int(self.valid_mask().sum())

    def transitions(self) -> dict[str, np.ndarray]:
        """Every valid step as flat arrays: obs, action, next_obs, reward, done, trajectory."""
        pos, env_index = np.nonzero(self.valid_mask())
        return {
            "obs": self.observations[pos, env_index],
            "action": self.actions[pos, env_index],
            "next_obs": self.next_observations[pos, env_index],
            "reward": self.rewards[pos, env_index],
            "done": self.dones[pos, env_index] * (1 - self.timeouts[pos, env_index]),
            "trajectory": self.step_trajectory[pos, env_index],
        }

    # --- sampling --------------------------------------------------------------------
    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """Uniform minibatch over the valid steps (never a removed trajectory's)."""
        flat = np.flatnonzero(self.valid_mask())
        if flat.size == 0:
            raise ValueError("the buffer holds no valid steps to sample")
        chosen = flat[np.random.randint(0, flat.size, size=batch_size)]
        pos, env_index = np.divmod(chosen, self.n_envs)
        data = (
            self._normalize_obs(self.observations[pos, env_index], env),
            self.actions[pos, env_index],
            self._normalize_obs(self.next_observations[pos, env_index], env),
            (self.dones[pos, env_index] * (1 - self.timeouts[pos, env_index])).reshape(-1, 1),
            self._normalize_reward(self.rewards[pos, env_index].reshape(-1, 1), env),
        )
        return ReplayBufferSamples(*tuple(map(self.to_torch, data)))
