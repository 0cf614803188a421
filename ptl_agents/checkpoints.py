"""Checkpoints: atomic saves of the agent and its buffer, loads that refuse files of
another kind, the run state that lets a killed run resume as if never stopped, and
merged agents (one agent from several runs' ensembles).

A part of :class:`~ptl_agents.PTLAgent` (its mixin); read together with ``ptl.py``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import pathlib
import pickle
import random
import warnings
import zipfile
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.type_aliases import GymEnv

from ptl_agents.buffers import TrajectoryReplayBuffer
from ptl_agents.precision import check_precision

if TYPE_CHECKING:
    from ptl_agents.models import EnsembleDynamics
    from ptl_agents.ptl import PTLAgent

CHECKPOINT_FORMAT = "ptl_agents.PTLAgent/1"
RUN_STATE_FORMAT = "ptl_agents.run_state/1"

#: What a checkpoint leaves out (it must load on any env) but the next step of a
#: running ``learn()`` reads: the envs mid-episode, the rollout's planner warm start,
#: the episode bookkeeping, the recorded pre-drop states and every random generator;
#: and what is sized by the envs' number (the random exploration), which a load on
#: another number of envs would have made anew.
_RUN_ATTRIBUTES = ("env", "_last_obs", "_last_episode_starts", "_last_original_obs",
                   "_mpc_state", "_tracker", "_iteration_episodes", "_pre_drop_states",
                   "_restart_noise_rng", "action_noise", "ep_info_buffer",
                   "ep_success_buffer", "_episode_num", "_exploration")  # fmt: skip


class RunStateError(TypeError):
    """The run state cannot be saved: a part of it (usually the envs) does not pickle."""


class CheckpointIO:
    """Checkpoints (mixed into :class:`~ptl_agents.PTLAgent`)."""

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Any = None,
        include: Any = None,
    ) -> None:
        """SB3's ``save``, written atomically: a crash mid-write keeps the previous file.

        The settings groups are saved as plain values (``grouped_settings`` in the zip's
        ``data``, readable JSON), not as pickles of the dataclasses.
        """
        settings = self.settings().to_dict()
        kept_by_sb3 = ("learning_rate", "batch_size", "buffer_size", "precision")
        grouped = {k: v for k, v in settings.items() if k not in kept_by_sb3}
        self.__dict__["grouped_settings"] = grouped  # read back by _restore_settings
        try:
            if isinstance(path, io.BufferedIOBase):
                return super().save(path, exclude=exclude, include=include)
            with _atomic_file(path, ".zip") as handle:
                super().save(handle, exclude=exclude, include=include)
        finally:
            self.__dict__.pop("grouped_settings", None)
        return None

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Save the replay buffer, written atomically.

        A path ending in ``.npz`` gets plain arrays (:meth:`TrajectoryReplayBuffer.
        save_arrays`: safe to load, as it holds no pickle); any other path SB3's pickle.
        """
        if isinstance(path, io.BufferedIOBase):
            return super().save_replay_buffer(path)
        if pathlib.Path(path).suffix == ".npz":
            with _atomic_file(path, ".npz") as handle:
                self.replay_buffer.save_arrays(handle)
            return None
        with _atomic_file(path, ".pkl") as handle:
            super().save_replay_buffer(handle)
        return None

    def load_replay_buffer(
        self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True
    ) -> None:
        """Load a replay buffer: ``.npz`` plain arrays (no code runs), or SB3's pickle.

        A pickle runs code when loaded, so it is read with a warning: load only pickles
        you trust, and re-save them with a ``.npz`` path.
        """
        if not isinstance(path, io.BufferedIOBase) and pathlib.Path(path).suffix == ".npz":
            self.replay_buffer = TrajectoryReplayBuffer.load_arrays(
                path, self.observation_space, self.action_space, self.device
            )
            return
        _warn_pickle(path)
        super().load_replay_buffer(path, truncate_last_traj)

    def save_run_state(self, path: str | pathlib.Path) -> None:
        """Save what a checkpoint leaves out of a running ``learn()`` (atomically).

        With it, :meth:`restore_run_state` after a load continues a run killed at this
        point exactly as the run would have gone on: the same rollouts and the same
        model from the same seed. It is a pickle of the envs and the generators, for
        this run on this machine only; load only run states you wrote.

        :raises RunStateError: a part of the state does not pickle (e.g. the envs of a
            ``SubprocVecEnv``); the previous file at ``path`` is left as it was.
        """
        state = {name: getattr(self, name, None) for name in _RUN_ATTRIBUTES}
        state.update(
            format=RUN_STATE_FORMAT,
            stamp=self._run_stamp(),
            torch_rng=torch.get_rng_state(),
            numpy_rng=np.random.get_state(),
            python_rng=random.getstate(),
        )
        try:
            with _atomic_file(path, ".pkl") as handle:
                pickle.dump(state, handle, protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, TypeError, AttributeError) as error:
            culprit = next((name for name, value in state.items() if not _pickles(value)), "?")
            raise RunStateError(
                f"the run state does not pickle: {culprit} ({type(error).__name__}: {error}); "
                f"it needs envs that pickle with their state, as a DummyVecEnv of the ptl_gym "
                f"envs does (a SubprocVecEnv's envs live in other processes)"
            ) from error

    def restore_run_state(self, path: str | pathlib.Path) -> str | None:
        """Continue from the run state :meth:`save_run_state` wrote beside this checkpoint.

        Call it after :meth:`load` and :meth:`load_replay_buffer` and before ``learn(...,
        reset_num_timesteps=False)``.

        :return: None when restored; otherwise why not (no file, another format, or a
            state saved at another step than the checkpoint and buffer, as after a kill
            between their writes), and the run continues from fresh env resets.
        """
        path = pathlib.Path(path)
        if not path.exists():
            return f"no run state {path.name}"
        try:
            with open(path, "rb") as handle:
                state = pickle.load(handle)
        except Exception as error:  # a state of another version or machine: start afresh
            return f"the run state {path.name} does not load ({type(error).__name__}: {error})"
        if not isinstance(state, dict) or state.get("format") != RUN_STATE_FORMAT:
            return f"{path.name} is not a run state of format {RUN_STATE_FORMAT!r}"
        if state["stamp"] != self._run_stamp():
            return (f"the run state {path.name} was saved at {state['stamp']}, the checkpoint "
                    f"and buffer are at {self._run_stamp()}")  # fmt: skip
        for name in _RUN_ATTRIBUTES:
            setattr(self, name, state[name])
        self.n_envs = self.env.num_envs
        torch.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])
        random.setstate(state["python_rng"])
        self._continues_run_state = True  # learn() keeps the action noise's state
        return None

    def _run_stamp(self) -> dict[str, int]:
        """Where the run is: a run state fits only the checkpoint and buffer of its step."""
        buffer = self.replay_buffer
        rows = 0 if buffer is None else int(buffer.buffer_size if buffer.full else buffer.pos)
        return {"num_timesteps": int(self.num_timesteps), "n_trainings": int(self.n_trainings),
                "buffer_rows": rows}  # fmt: skip

    @classmethod
    def load(  # type: ignore[override]
        cls,
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: torch.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        precision: str | None = None,
        **kwargs: Any,
    ) -> PTLAgent:
        """SB3's ``load``, after checking that ``path`` is a PTLAgent checkpoint.

        :param precision: plan and train in this precision instead of the saved one.
        """
        check_checkpoint(path)
        if precision is not None:
            check_precision(precision)
        agent = super().load(
            path, env=env, device=device, custom_objects=custom_objects,
            print_system_info=print_system_info, force_reset=force_reset, **kwargs,
        )  # fmt: skip
        if precision is not None:
            agent.set_precision(precision)
        return agent


def merge_agents(
    agents: Sequence[PTLAgent | str | pathlib.Path], device: torch.device | str = "auto"
) -> PTLAgent:
    """One agent that plans with the pooled ensembles of several trained agents.

    Two runs trained side by side (``ptl train --seeds 2``, one core each) give two
    ensembles of E members; the merged agent plans with all 2E, each member computing
    exactly what it computed in its own agent (:func:`~ptl_agents.models.pool_ensembles`),
    so its risk aversion sees the runs disagree. Planning is about E_total / E times
    as costly per step. Everything but the model (planner and evaluation settings,
    task, seed) is the first agent's; its env steps are the sum of the agents' (the
    data behind the model) and its training time the longest run's (the wall time of
    runs that trained side by side). The replay buffer is empty, as after any load.

    Progressive targets (``ptl``, ``pnn``, ``pnn_v1``: two seeds of one transfer) merge
    too: each target member keeps its link to its own source member, so the merged
    model carries both runs' source columns (one source's members twice when both
    runs transferred from it) and plans with about twice one target's work.

    :param agents: two or more :class:`PTLAgent` (or checkpoint paths) with the same
        spaces and network layout, models of one kind (all plain, or all progressive
        of one method) and no learned drop risk. The inputs are not changed.
    :param device: where a loaded agent lives (as :meth:`PTLAgent.load`).
    :return: a new agent; :meth:`PTLAgent.save` writes it as a usual checkpoint.
    """
    from ptl_agents.models import pool_ensembles
    from ptl_agents.ptl import PTLAgent  # the agent class mixes this module in

    if isinstance(agents, str | pathlib.Path) or len(agents) < 2:
        raise ValueError("merge_agents needs a sequence of at least two agents or paths")
    loaded = [a if isinstance(a, PTLAgent) else PTLAgent.load(a, device=device) for a in agents]
    names = [a if not isinstance(a, PTLAgent) else f"agent {k}" for k, a in enumerate(agents)]
    first = loaded[0]
    for name, agent in zip(names, loaded, strict=True):
        for space in ("observation_space", "action_space"):
            ours, theirs = getattr(first, space), getattr(agent, space)
            if ours.shape != theirs.shape:
                raise ValueError(
                    f"{name} has the {space} shape {theirs.shape}, {names[0]} has "
                    f"{ours.shape}: only agents of one task layout can be merged"
                )
        ours, theirs = _model_kind(first), _model_kind(agent)
        if theirs != ours:
            raise ValueError(
                f"{name} has a {theirs} model, {names[0]} a {ours} one: merge_agents pools "
                f"models of one kind (plain ensembles, or progressive targets of one method)"
            )
        if agent.policy.drop_risk is not None:
            raise ValueError(
                f"{name} has a learned drop-risk classifier, which merge_agents cannot "
                f"pool; merge agents trained with drop_risk_weight=0"
            )
    pooled = pool_ensembles([agent.policy.dynamics for agent in loaded])
    # a copy of a caller's agent, so that it keeps its model
    merged = with_dynamics(first, pooled, copy=isinstance(agents[0], PTLAgent))
    merged.num_timesteps = sum(int(agent.num_timesteps) for agent in loaded)
    merged.training_seconds = max(float(agent.training_seconds) for agent in loaded)
    return merged


def with_dynamics(agent: PTLAgent, dynamics: EnsembleDynamics, copy: bool) -> PTLAgent:
    """``agent`` (``copy``: a copy of it, the original untouched) planning with
    ``dynamics``, its recorded ensemble size and optimizer made to match; everything
    else (settings, counters, buffer) is the agent's."""
    from ptl_agents.ptl import PTLAgent  # the agent class mixes this module in

    if copy:
        buffer = io.BytesIO()
        agent.save(buffer)
        buffer.seek(0)
        agent = PTLAgent.load(buffer, device=agent.device)
    agent.policy.dynamics = dynamics.to(agent.device)
    agent.policy.set_ensemble_size(dynamics.ensemble_size)
    agent._use_settings(dataclasses.replace(agent.settings(), model=agent.policy.model_settings))
    agent.policy.reset_optimizer(agent.lr_schedule(1.0))
    return agent


def _model_kind(agent: PTLAgent) -> str:
    from ptl_agents.progressive import ProgressiveDynamics

    dynamics = agent.policy.dynamics
    if isinstance(dynamics, ProgressiveDynamics):
        return f"progressive {dynamics.method!r}"
    return "plain"


@contextlib.contextmanager
def _atomic_file(path: str | pathlib.Path, suffix: str) -> Iterator[io.BufferedWriter]:
    """A temporary file beside ``path`` that replaces it only once fully written."""
    final = pathlib.Path(path)
    if final.suffix == "":
        final = final.with_suffix(suffix)  # as SB3 names it
    final.parent.mkdir(parents=True, exist_ok=True)
    temporary = final.with_name(f".{final.name}.{os.getpid()}.tmp")
    try:
        with open(temporary, "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, final)
    finally:
        temporary.unlink(missing_ok=True)


def _pickles(value: Any) -> bool:
    """Whether ``value`` pickles (written nowhere: only to find what does not)."""

    class _Discard:
        def write(self, data: bytes) -> int:
            return len(data)

    try:
        pickle.Pickler(_Discard(), protocol=pickle.HIGHEST_PROTOCOL).dump(value)
    except (pickle.PicklingError, TypeError, AttributeError):
        return False
    return True


def _warn_pickle(path: Any) -> None:
    warnings.warn(
        f"reading the replay buffer {path} from a pickle, which runs code when loaded: "
        "load only pickles you trust, and re-save buffers with a .npz path "
        "(PTLAgent.save_replay_buffer('buffer.npz')), which hold plain arrays",
        UserWarning,
        stacklevel=3,
    )


def read_replay_buffer(
    path: str | pathlib.Path | io.BufferedIOBase,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    device: torch.device | str = "auto",
) -> TrajectoryReplayBuffer:
    """A replay buffer from a ``.npz`` file (plain arrays) or, with a warning, a pickle."""
    if not isinstance(path, io.BufferedIOBase) and pathlib.Path(path).suffix == ".npz":
        return TrajectoryReplayBuffer.load_arrays(path, observation_space, action_space, device)
    _warn_pickle(path)
    return load_from_pkl(path)


def _check_same_spaces(source: PTLAgent, target: PTLAgent) -> None:
    for name in ("observation_space", "action_space"):
        src, tgt = getattr(source, name), getattr(target, name)
        same = src.shape == tgt.shape and np.array_equal(src.low, tgt.low)
        if not (same and np.array_equal(src.high, tgt.high)):
            raise ValueError(
                f"the source agent's {name} {src} does not match the target env's {tgt}: a "
                f"transfer needs the same observation and action layout"
            )


def check_checkpoint(path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """Raise ``ValueError`` unless ``path`` is a zip written by :meth:`PTLAgent.save`."""
    if isinstance(path, str | pathlib.Path):
        path = pathlib.Path(path)
        if not path.exists() and path.with_suffix(".zip").exists():
            path = path.with_suffix(".zip")
        if not path.exists():
            raise FileNotFoundError(f"no checkpoint at {path}")
    position = path.tell() if isinstance(path, io.BufferedIOBase) else None
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data")) if "data" in archive.namelist() else {}
    except (zipfile.BadZipFile, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not a PTLAgent checkpoint (not an SB3 zip: {err})") from err
    finally:
        if position is not None:
            path.seek(position)
    found = data.get("checkpoint_format")
    if found != CHECKPOINT_FORMAT:
        kind = data.get("policy_class", {}).get(":type:", "unknown") if data else "no SB3 data"
        raise ValueError(
            f"{path} is not a PTLAgent checkpoint: expected the marker "
            f"checkpoint_format={CHECKPOINT_FORMAT!r}, found {found!r} (policy: {kind}). "
            f"Load other SB3 models with their own class."
        )
