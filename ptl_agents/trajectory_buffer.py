"""Replay of whole trajectories: SB3's ``ReplayBuffer`` plus trajectory bookkeeping.

A trajectory is the run of steps one env adds between episode starts; it ends
at ``done`` (termination, or a time limit: ``infos[i]["TimeLimit.truncated"]``).
The buffer keeps, per trajectory, its total reward, mean final score (mean of
``infos[i]["score"]`` over its last ``final_steps`` steps), length and an origin
tag (e.g. ``"target"`` or ``"source"``), and can remove whole trajectories. A
removed trajectory, or one the circular storage has begun to overwrite, is
marked invalid and ``sample`` never returns its steps. ``save_arrays`` and
``load_arrays`` write and read it as plain arrays (:mod:`ptl_agents.buffer_files`).

:class:`~ptl_agents.priority_buffer.PriorityTrajectoryReplayBuffer` adds the paper's
prioritized selection of whole trajectories for transfer; import both from
:mod:`ptl_agents.buffers`, which loads them together.
"""

from __future__ import annotations

import pathlib
from collections.abc import Sequence
from typing import IO, Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from ptl_agents.buffer_files import read_arrays, write_arrays
from ptl_agents.metrics import FINAL_STEPS


def _subclasses(cls: type) -> list[type]:
    found = []
    for sub in cls.__subclasses__():
        found += [sub, *_subclasses(sub)]
    return found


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

    # --- pickling: only the filled rows ---------------------------------------------
    #: Per-step arrays and the value of their unfilled rows.
    _STEP_ARRAYS = {"observations": 0, "next_observations": 0, "actions": 0, "rewards": 0,
                    "dones": 0, "timeouts": 0, "step_trajectory": -1, "scores": np.nan}  # fmt: skip

    def __getstate__(self) -> dict[str, Any]:
        """The buffer's state with the unfilled rows of its per-step arrays left out.

        A buffer is preallocated to ``buffer_size`` steps; pickling it whole wrote
        the full capacity (150 MB at 200,000 steps) at every checkpoint however
        little it held. Until it wraps, only ``pos`` rows are filled.
        """
        state = self.__dict__.copy()
        if not self.full:
            for name in self._STEP_ARRAYS:
                if isinstance(state.get(name), np.ndarray):
                    state[name] = state[name][: self.pos].copy()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        if not state.get("full", True):
            for name, fill in self._STEP_ARRAYS.items():
                rows = state.get(name)
                if isinstance(rows, np.ndarray) and rows.shape[0] < state["buffer_size"]:
                    full = np.full((state["buffer_size"], *rows.shape[1:]), fill, rows.dtype)
                    full[: rows.shape[0]] = rows
                    state[name] = full
        self.__dict__.update(state)

    # --- plain-array files: no pickle ----------------------------------------------
    def save_arrays(self, file: str | pathlib.Path | IO[bytes], compact: bool = False) -> None:
        """Write the buffer as an ``.npz`` of plain arrays (its filled rows) and a JSON header.

        Unlike a pickle, loading it runs no code (:meth:`load_arrays` reads it with
        ``allow_pickle=False``), so a shared buffer is as safe to open as a table.
        ``compact`` stores observations and actions as float16 (about 3 significant
        digits, below the 1 % training noise; :meth:`load_arrays` widens them again) and
        compresses the file: for buffers that are shipped, not for checkpoints.
        """
        write_arrays(self, file, compact)

    @classmethod
    def load_arrays(
        cls,
        file: str | pathlib.Path | IO[bytes],
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: torch.device | str = "auto",
    ) -> TrajectoryReplayBuffer:
        """Read a buffer :meth:`save_arrays` wrote, for an agent with these spaces.

        The file's class (plain or priority buffer) is kept; spaces whose shapes differ
        from the stored data are refused with a message naming both.
        """
        # By name among the subclasses imported: ptl_agents.buffers imports them all.
        classes = {c.__name__: c for c in (TrajectoryReplayBuffer, *_subclasses(cls))}
        return read_arrays(file, classes, cls, observation_space, action_space, device)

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

    def trajectory_steps(self, tid: int) -> dict[str, np.ndarray]:
        """One stored trajectory's steps in order: obs, next_obs, action, reward, done,
        timeout and score arrays (for copying it into another buffer)."""
        if not 0 <= tid < self.n_trajectories or not self._traj_valid[tid]:
            raise ValueError(f"trajectory {tid} is not stored in this buffer")
        rows = (self._traj["start"][tid] + np.arange(self._traj["length"][tid])) % self.buffer_size
        col = self._traj["env"][tid]
        return {
            "obs": self.observations[rows, col].copy(),
            "next_obs": self.next_observations[rows, col].copy(),
            "action": self.actions[rows, col].copy(),
            "reward": self.rewards[rows, col].copy(),
            "done": self.dones[rows, col].copy(),
            "timeout": self.timeouts[rows, col].copy(),
            "score": self.scores[rows, col].copy(),
        }

    def insert_trajectory(self, steps: dict[str, np.ndarray]) -> int:
        """Store a whole trajectory (as from :meth:`trajectory_steps`) in env column 0.

        The other columns' rows of those steps stay empty. Only allowed while no env has
        a trajectory in progress (e.g. before training starts). Returns the new id.
        """
        if (self._open >= 0).any():
            raise RuntimeError("cannot insert a trajectory while an env's trajectory is open")
        length = len(steps["obs"])
        if not 1 <= length <= self.buffer_size:
            raise ValueError(f"a trajectory of {length} steps does not fit {self.buffer_size}")
        rows = (self.pos + np.arange(length)) % self.buffer_size
        overwritten = self.step_trajectory[rows]
        self._traj_valid[overwritten[overwritten >= 0]] = False
        tid = self._start_trajectory(0)
        self.step_trajectory[rows] = -1
        self.step_trajectory[rows, 0] = tid
        self.observations[rows, 0] = steps["obs"].reshape(length, *self.obs_shape)
        self.next_observations[rows, 0] = steps["next_obs"].reshape(length, *self.obs_shape)
        self.actions[rows, 0] = steps["action"].reshape(length, self.action_dim)
        self.rewards[rows, 0] = steps["reward"]
        self.dones[rows, 0] = steps["done"]
        self.timeouts[rows, 0] = steps["timeout"]
        self.scores[rows, 0] = steps["score"]
        self._traj["length"][tid] = length
        self._traj["total_reward"][tid] = float(np.sum(steps["reward"], dtype=np.float64))
        self.full = self.full or self.pos + length >= self.buffer_size
        self.pos = int((self.pos + length) % self.buffer_size)
        self._close(tid, int(rows[-1]))
        return tid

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
    def latest_trajectories(self, max_steps: int) -> TrajectoryReplayBuffer:
        """A new plain buffer holding the most recent whole trajectories, at most
        ``max_steps`` steps in all (for shipping the later, more competent part).

        Trajectories keep their order, rewards, scores and origin tags.
        """
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        ids = self._whole_trajectory_ids()
        lengths = np.array([self._traj["length"][t] for t in ids], dtype=np.int64)
        # newest first: keep the longest suffix of trajectories that fits
        n_kept = int((np.cumsum(lengths[::-1]) <= max_steps).sum())
        if n_kept == 0:
            raise ValueError(f"no whole trajectory fits in {max_steps} steps")
        return _copy_of(self, [(self, tid) for tid in ids[len(ids) - n_kept :]])

    def _whole_trajectory_ids(self) -> list[int]:
        return [int(t) for t in self.valid_trajectory_ids() if self._traj_complete[t]]

    @classmethod
    def concatenate(cls, buffers: Sequence[TrajectoryReplayBuffer]) -> TrajectoryReplayBuffer:
        """A new plain buffer with every whole trajectory of ``buffers``, in their order.

        The data behind a merged agent (:func:`~ptl_agents.merge_agents`): each run's
        trajectories keep their rewards, scores and origin tags, so a transfer from the
        merged agent selects among all of them.
        """
        if not buffers:
            raise ValueError("concatenate needs at least one buffer")
        first = buffers[0]
        for other in buffers[1:]:
            if (other.obs_shape, other.action_dim) != (first.obs_shape, first.action_dim):
                raise ValueError(
                    f"cannot concatenate buffers of observation shape {other.obs_shape} and "
                    f"action size {other.action_dim} with {first.obs_shape} and "
                    f"{first.action_dim}: they hold different tasks' data"
                )
        picks = [(b, tid) for b in buffers for tid in b._whole_trajectory_ids()]
        if not picks:
            raise ValueError("the buffers hold no whole trajectory to concatenate")
        return _copy_of(first, picks)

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
        """Every valid step as flat arrays: obs, action, next_obs, reward, done, trajectory
        and step (the step's index within its trajectory)."""
        pos, env_index = np.nonzero(self.valid_mask())
        tids = self.step_trajectory[pos, env_index]
        starts = np.asarray(self._traj["start"], dtype=np.int64)[tids]
        return {
            "obs": self.observations[pos, env_index],
            "action": self.actions[pos, env_index],
            "next_obs": self.next_observations[pos, env_index],
            "reward": self.rewards[pos, env_index],
            "done": self.dones[pos, env_index] * (1 - self.timeouts[pos, env_index]),
            "trajectory": tids,
            "step": (pos - starts) % self.buffer_size,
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


def _copy_of(
    like: TrajectoryReplayBuffer, picks: Sequence[tuple[TrajectoryReplayBuffer, int]]
) -> TrajectoryReplayBuffer:
    """A new plain buffer of ``like``'s spaces holding exactly the ``(buffer, id)``
    trajectories, in order, each keeping its rewards, scores and origin tag."""
    size = sum(int(buffer._traj["length"][tid]) for buffer, tid in picks)
    copy = TrajectoryReplayBuffer(size, like.observation_space, like.action_space, like.device,
                                  final_steps=like.final_steps)  # fmt: skip
    for buffer, tid in picks:
        copy.origin = buffer._traj["origin"][tid]
        copy.insert_trajectory(buffer.trajectory_steps(tid))
    copy.origin = "target"
    return copy


__all__ = ["TrajectoryReplayBuffer"]
