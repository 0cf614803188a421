"""Replay of whole trajectories: SB3's ``ReplayBuffer`` plus trajectory bookkeeping.

A trajectory is the run of steps one env adds between episode starts; it ends
at ``done`` (termination, or a time limit: ``infos[i]["TimeLimit.truncated"]``).
The buffer keeps, per trajectory, its total reward, mean final score (mean of
``infos[i]["score"]`` over its last ``final_steps`` steps), length and an origin
tag (e.g. ``"target"`` or ``"source"``), and can remove whole trajectories. A
removed trajectory, or one the circular storage has begun to overwrite, is
marked invalid and ``sample`` never returns its steps.

``PriorityTrajectoryReplayBuffer`` adds the paper's prioritized selection of whole
trajectories for transfer (Sec. III-C, eq. 1-4, Algorithm 1).
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Sequence
from typing import IO, Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import get_action_dim, get_obs_shape
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import VecNormalize

from ptl_agents.metrics import FINAL_STEPS

#: Format tag of :meth:`TrajectoryReplayBuffer.save_arrays` files.
BUFFER_FORMAT = "ptl_agents.TrajectoryReplayBuffer/npz-1"
#: Attributes not stored in an array file: the loading agent supplies them.
_SUPPLIED_AT_LOAD = ("observation_space", "action_space", "device", "obs_shape")
_HEADER_ONLY = ("format", "observation_shape")
#: dtypes of the per-trajectory columns (an empty list would otherwise read as float).
_TRAJ_DTYPES = {
    "env": np.int64,
    "start": np.int64,
    "length": np.int64,
    "total_reward": np.float64,
    "final_score": np.float64,
    "origin": np.str_,
}


def _subclasses(cls: type) -> list[type]:
    found = []
    for sub in cls.__subclasses__():
        found += [sub, *_subclasses(sub)]
    return found


#: Arrays stored as float16 by ``save_arrays(compact=True)``.
_COMPACT_ARRAYS = ("observations", "next_observations", "actions")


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
        arrays: dict[str, np.ndarray] = {}
        header: dict[str, Any] = {"format": BUFFER_FORMAT, "class": type(self).__name__}
        for key, value in self.__getstate__().items():
            if key in _SUPPLIED_AT_LOAD:
                continue
            if isinstance(value, np.ndarray):
                if compact and key in _COMPACT_ARRAYS:
                    value = value.astype(np.float16)
                arrays[f"array/{key}"] = value
            elif key == "_traj":
                for column, values in value.items():
                    dtype = _TRAJ_DTYPES[column]
                    arrays[f"traj/{column}"] = np.asarray(values, dtype=dtype)
            elif value is None or isinstance(value, bool | int | float | str):
                header[key] = value
            else:
                raise TypeError(
                    f"cannot store buffer attribute {key!r} of type {type(value).__name__} "
                    "as a plain array or JSON value"
                )
        header["observation_shape"] = list(self.obs_shape)
        header["action_dim"] = int(self.action_dim)
        arrays["__header__"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        (np.savez_compressed if compact else np.savez)(file, **arrays)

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
        with np.load(file, allow_pickle=False) as data:
            if "__header__" not in data.files:
                raise ValueError(f"{file} is not a replay buffer written by save_arrays")
            header = json.loads(bytes(data["__header__"]).decode())
            if header.get("format") != BUFFER_FORMAT:
                raise ValueError(
                    f"{file} holds replay-buffer format {header.get('format')!r}; this "
                    f"version reads {BUFFER_FORMAT!r}"
                )
            classes = {c.__name__: c for c in (TrajectoryReplayBuffer, *_subclasses(cls))}
            buffer_class = classes.get(header.pop("class"), cls)
            state: dict[str, Any] = {k: v for k, v in header.items() if k not in _HEADER_ONLY}
            for name in data.files:
                kind, _, key = name.partition("/")
                if kind == "array":
                    state[key] = data[name]
                    if state[key].dtype == np.float16:  # a compact file: widen again
                        state[key] = state[key].astype(np.float32)
                elif kind == "traj":
                    state.setdefault("_traj", {})[key] = data[name].tolist()
        obs_shape = tuple(get_obs_shape(observation_space))
        action_dim = int(get_action_dim(action_space))
        stored = (tuple(header["observation_shape"]), header["action_dim"])
        if stored != (obs_shape, action_dim):
            raise ValueError(
                f"{file} holds observations of shape {stored[0]} and actions of size "
                f"{stored[1]}, but the agent has {obs_shape} and {action_dim}"
            )
        for key in ("observations", "next_observations"):
            if key in state:  # the dtype SB3 gives the arrays for this space
                state[key] = state[key].astype(observation_space.dtype, copy=False)
        state.update(observation_space=observation_space, action_space=action_space,
                     obs_shape=obs_shape, device=get_device(device))  # fmt: skip
        state.setdefault("_traj", {k: [] for k in _TRAJ_DTYPES})
        buffer = buffer_class.__new__(buffer_class)
        buffer.__setstate__(state)
        return buffer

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


HAND_OBS_DIM = 24
PRIORITY_FORMULAS = ("paper", "standardized")
SELECTIONS = ("priority", "uniform", "none")
#: Added to the shifted standardized combination so the lowest-ranked trajectory keeps a
#: positive PV: otherwise its smoothness would not count, and a buffer whose trajectories
#: all tie on reward and score would have PV = 0 everywhere and ignore smoothness entirely.
STANDARDIZED_EPS = 1e-6


class PriorityTrajectoryReplayBuffer(TrajectoryReplayBuffer):
    """``TrajectoryReplayBuffer`` with the paper's transfer-sample selection (Sec. III-C).

    Per stored trajectory ``i``: ``Reward_i`` (total reward), ``MeanScore_i`` (mean final
    score) and ``StateTD_i`` (eq. 2: the mean over its stored steps of
    ``||next_obs[hand] - obs[hand]||^2``) give a priority value ``PV_i``; trajectories above
    the median PV are drawn with probability ``(1 + rho) / N``, those at it ``1 / N``, those
    below ``(1 - rho) / N`` (eq. 3-4, normalized), without replacement (Algorithm 1).

    ``priority_formula="paper"`` is eq. 1 exactly::

        PV_i = (lambda1 * Reward_i + (1 - lambda1) * MeanScore_i) * exp(-StateTD_i)

    With the usual negative rewards, eq. 1 ranks the jerkier of two otherwise equal
    trajectories higher (``exp(-StateTD) <= 1`` shrinks a negative value towards 0), and the
    total reward (tens to thousands) swamps the mean score (hundredths), so ``lambda1``
    barely matters. ``priority_formula="standardized"`` keeps the stated intent (higher
    reward, higher score and smoother rank higher)::

        z(x)_i = (x_i - mean(x)) / std(x)      over the stored trajectories; 0 if std(x) = 0
        c_i    = lambda1 * z(Reward)_i + (1 - lambda1) * z(MeanScore)_i
        PV_i   = (c_i - min(c) + 1e-6) * exp(-StateTD_i)

    A missing (NaN) mean score, as in envs without scores, counts as 0 in ``"paper"`` and
    as an average score (``z = 0``, mean and std taken over the known scores) in
    ``"standardized"``.

    :param buffer_size: maximum number of steps stored (per env column, as SB3).
    :param observation_space: observation space (a flat ``Box``).
    :param action_space: action space.
    :param device: device of the sampled tensors.
    :param n_envs: number of parallel envs adding steps.
    :param optimize_memory_usage: not supported; must be False.
    :param handle_timeout_termination: as SB3: a time-limit end is not a termination.
    :param final_steps: steps averaged for the mean final score (paper: 5).
    :param lambda1: weight of the reward against the mean score, in [0, 1] (paper: 0.4).
    :param rho: interpolation of the selection probabilities, in [0, 1) (paper: 0.1).
    :param priority_formula: ``"paper"`` (eq. 1) or ``"standardized"`` (see above).
    :param selection: ``"priority"`` (eq. 3-4), ``"uniform"`` (equal probabilities) or
        ``"none"`` (``select`` returns no trajectory: the paper's Table IV "Scratch", a
        transfer without source experience), for ablations.
    :param hand_obs_indices: observation coordinates of the hand state used by StateTD;
        default the first 24 (all of them if the observation is shorter).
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
        *,
        lambda1: float = 0.4,
        rho: float = 0.1,
        priority_formula: str = "paper",
        selection: str = "priority",
        hand_obs_indices: Any = None,
    ) -> None:
        # Checked before the parent allocates the (possibly large) storage.
        if not 0.0 <= lambda1 <= 1.0:
            raise ValueError(f"lambda1 must be in [0, 1], got {lambda1}")
        if not 0.0 <= rho < 1.0:
            # rho = 1 would give the below-median trajectories probability 0.
            raise ValueError(f"rho must be in [0, 1), got {rho}")
        if priority_formula not in PRIORITY_FORMULAS:
            raise ValueError(
                f"priority_formula must be one of {PRIORITY_FORMULAS}, got {priority_formula!r}"
            )
        if selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}, got {selection!r}")
        obs_dim = int(np.prod(observation_space.shape))
        self.hand_obs_indices = self._check_hand_indices(hand_obs_indices, obs_dim)
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
            final_steps=final_steps,
        )
        self.lambda1 = float(lambda1)
        self.rho = float(rho)
        self.priority_formula = priority_formula
        self.selection = selection

    @staticmethod
    def _check_hand_indices(indices: Any, obs_dim: int) -> np.ndarray:
        if indices is None:
            return np.arange(min(HAND_OBS_DIM, obs_dim), dtype=np.int64)
        arr = np.asarray(indices)
        if arr.ndim != 1 or arr.size == 0 or arr.dtype.kind not in "iu":
            raise ValueError(
                f"hand_obs_indices must be a non-empty 1-D sequence of integers, got {indices!r}"
            )
        if arr.min() < 0 or arr.max() >= obs_dim:
            raise ValueError(
                f"hand_obs_indices must lie in [0, {obs_dim - 1}] (the observation has "
                f"{obs_dim} coordinates), got {arr.tolist()}"
            )
        return arr.astype(np.int64)

    # --- priorities ------------------------------------------------------------------
    def _state_td(self, ids: np.ndarray) -> np.ndarray:
        """StateTD (eq. 2) of trajectories ``ids``: mean squared hand-state change per step."""
        pos, env_index = np.nonzero(self.valid_mask())
        tids = self.step_trajectory[pos, env_index]
        flat = (self.buffer_size, self.n_envs, -1)
        hand = self.hand_obs_indices
        obs = self.observations.reshape(flat)[pos[:, None], env_index[:, None], hand]
        next_obs = self.next_observations.reshape(flat)[pos[:, None], env_index[:, None], hand]
        # float64: float32 differences of nearby states lose digits that exp(-StateTD) keeps.
        diff = next_obs.astype(np.float64) - obs.astype(np.float64)
        sq_norm = np.einsum("ij,ij->i", diff, diff)
        total = np.bincount(tids, weights=sq_norm, minlength=self.n_trajectories)
        steps = np.bincount(tids, minlength=self.n_trajectories)
        return total[ids] / np.maximum(steps[ids], 1)

    def trajectory_summaries(self) -> dict[str, np.ndarray]:
        """As ``TrajectoryReplayBuffer.trajectory_summaries``, plus ``state_td`` (eq. 2)."""
        summaries = super().trajectory_summaries()
        summaries["state_td"] = self._state_td(summaries["id"])
        return summaries

    def priority_values(self) -> np.ndarray:
        """Priority value of each stored trajectory, in ``trajectory_summaries`` order."""
        return self._priority_values(self.trajectory_summaries())

    def _priority_values(self, summaries: dict[str, np.ndarray]) -> np.ndarray:
        reward = summaries["total_reward"]
        score = summaries["mean_final_score"]
        smoothness = np.exp(-summaries["state_td"])
        if self.priority_formula == "paper":
            score = np.nan_to_num(score, nan=0.0)
            return (self.lambda1 * reward + (1.0 - self.lambda1) * score) * smoothness
        combined = self.lambda1 * _zscore(reward) + (1.0 - self.lambda1) * _zscore(score)
        if combined.size == 0:
            return combined
        return (combined - combined.min() + STANDARDIZED_EPS) * smoothness

    def selection_probabilities(self) -> np.ndarray:
        """Single-draw probability of each stored trajectory, in ``trajectory_summaries`` order.

        ``"priority"``: eq. 3-4 around the median PV; ``"uniform"`` and ``"none"``: ``1 / N``.
        """
        return self._probabilities(self.priority_values())

    def _probabilities(self, pv: np.ndarray) -> np.ndarray:
        n = pv.size
        if n == 0:
            return np.zeros(0, dtype=np.float64)
        if self.selection != "priority":
            return np.full(n, 1.0 / n)
        median = np.median(pv)
        p = np.where(pv > median, 1.0 + self.rho, np.where(pv < median, 1.0 - self.rho, 1.0))
        return p / p.sum()

    def select(
        self, sample_ratio: float = 0.1, rng: np.random.Generator | int | None = None
    ) -> np.ndarray:
        """Draw trajectory ids without replacement (Algorithm 1), in draw order.

        Draws ``k = max(1, round_half_up(sample_ratio * N))`` of the ``N`` stored
        trajectories, each draw with ``selection_probabilities`` renormalized over those
        not yet drawn. With ``selection="none"`` returns no id (no source experience).

        :param sample_ratio: fraction of the stored trajectories to draw, in (0, 1].
        :param rng: numpy ``Generator``, seed, or None for fresh entropy.
        :return: the selected trajectory ids (int64).
        """
        if not 0.0 < sample_ratio <= 1.0:
            raise ValueError(f"sample_ratio must be in (0, 1], got {sample_ratio}")
        summaries = self.trajectory_summaries()
        ids = summaries["id"]
        if ids.size == 0:
            raise ValueError("the buffer holds no trajectories to select from")
        if self.selection == "none":
            return np.zeros(0, dtype=np.int64)
        k = min(ids.size, max(1, int(np.floor(sample_ratio * ids.size + 0.5))))
        p = self._probabilities(self._priority_values(summaries))
        rng = np.random.default_rng(rng)
        # Gumbel-top-k: the k largest log p_i + Gumbel_i, in order, have exactly the law of k
        # successive draws without replacement, each renormalized over what is left
        # (Kool et al., ICML 2019), without a python loop over the draws.
        keys = np.log(p) + rng.gumbel(size=p.size)
        return ids[np.argsort(-keys, kind="stable")[:k]]


def _zscore(x: np.ndarray) -> np.ndarray:
    """Standard scores over the finite entries (population std); 0 where NaN or if std is 0."""
    z = np.zeros_like(x, dtype=np.float64)
    known = np.isfinite(x)
    if known.any():
        values = x[known]
        std = values.std()
        if std > 0:
            z[known] = (values - values.mean()) / std
    return z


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
