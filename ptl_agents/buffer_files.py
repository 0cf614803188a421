"""The ``.npz`` file form of a trajectory replay buffer: plain arrays and a JSON header.

:meth:`~ptl_agents.trajectory_buffer.TrajectoryReplayBuffer.save_arrays` writes a
buffer's filled rows with :func:`write_arrays`, and ``load_arrays`` reads them back
with :func:`read_arrays`. Unlike a pickle, reading one runs no code (``allow_pickle=False``),
so a shared buffer (the pretrained agents' ``replay_buffer.npz``) is as safe to open as
a table.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Mapping
from typing import IO, Any, TypeVar

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import get_action_dim, get_obs_shape
from stable_baselines3.common.utils import get_device

#: Format tag of :meth:`TrajectoryReplayBuffer.save_arrays` files. Version 2 may store
#: the next observations as only the rows that are not the following row's observation.
BUFFER_FORMAT = "ptl_agents.TrajectoryReplayBuffer/npz-2"
#: Versions :func:`read_arrays` reads (version 1 always stores every next observation).
_READABLE_FORMATS = ("ptl_agents.TrajectoryReplayBuffer/npz-1", BUFFER_FORMAT)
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


#: Arrays stored as float16 by ``save_arrays(compact=True)``.
_COMPACT_ARRAYS = ("observations", "next_observations", "actions")

_Buffer = TypeVar("_Buffer", bound=ReplayBuffer)


def write_arrays(
    buffer: ReplayBuffer, file: str | pathlib.Path | IO[bytes], compact: bool = False
) -> None:
    """Write ``buffer`` (its ``__getstate__``: the filled rows) as an ``.npz`` of plain
    arrays and a JSON header naming its class.

    ``compact`` stores observations and actions as float16 (:func:`read_arrays` widens
    them again), keeps of the next observations only those that are not the next row's
    observation (within a trajectory each is; a third of a shipped file), and compresses
    the file.

    :raises TypeError: an attribute that is neither an array nor a JSON scalar.
    """
    arrays: dict[str, np.ndarray] = {}
    header: dict[str, Any] = {"format": BUFFER_FORMAT, "class": type(buffer).__name__}
    for key, value in buffer.__getstate__().items():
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
    if compact and "array/next_observations" in arrays and "array/observations" in arrays:
        arrays.update(_next_observations_as_exceptions(
            arrays.pop("array/next_observations"), arrays["array/observations"]))  # fmt: skip
    header["observation_shape"] = list(buffer.obs_shape)
    header["action_dim"] = int(buffer.action_dim)
    arrays["__header__"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    (np.savez_compressed if compact else np.savez)(file, **arrays)


def read_arrays(
    file: str | pathlib.Path | IO[bytes],
    classes: Mapping[str, type[_Buffer]],
    default: type[_Buffer],
    observation_space: spaces.Space,
    action_space: spaces.Space,
    device: torch.device | str = "auto",
) -> _Buffer:
    """The buffer :func:`write_arrays` wrote, for an agent with these spaces.

    :param classes: the buffer classes by name; the file's class is looked up here.
    :param default: the class of a file whose class is not in ``classes``.
    :raises ValueError: not such a file, another format version, or stored shapes that
        differ from the spaces' (the message names both).
    """
    with np.load(file, allow_pickle=False) as data:
        if "__header__" not in data.files:
            raise ValueError(f"{file} is not a replay buffer written by save_arrays")
        header = json.loads(bytes(data["__header__"]).decode())
        if header.get("format") not in _READABLE_FORMATS:
            raise ValueError(
                f"{file} holds replay-buffer format {header.get('format')!r}; this "
                f"version reads {' and '.join(map(repr, _READABLE_FORMATS))}"
            )
        buffer_class = classes.get(header.pop("class"), default)
        state: dict[str, Any] = {k: v for k, v in header.items() if k not in _HEADER_ONLY}
        exceptions: dict[str, np.ndarray] = {}  # a compact file's kept next observations
        for name in data.files:
            kind, _, key = name.partition("/")
            if kind == "array":
                state[key] = data[name]
                if state[key].dtype == np.float16:  # a compact file: widen again
                    state[key] = state[key].astype(np.float32)
            elif kind == "traj":
                state.setdefault("_traj", {})[key] = data[name].tolist()
            elif kind == "next_observations":
                exceptions[key] = data[name]
    if exceptions:
        state["next_observations"] = _next_observations_from_exceptions(
            state["observations"], exceptions["rows"], exceptions["envs"], exceptions["values"]
        )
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


def _next_observations_as_exceptions(
    next_observations: np.ndarray, observations: np.ndarray
) -> dict[str, np.ndarray]:
    """The next observations (rows, n_envs, ...) as the (row, env) cells that differ from
    the following row's observation of the same env, and their values: lossless, since
    :func:`_next_observations_from_exceptions` starts from the shifted observations."""
    follows = np.zeros(next_observations.shape[:2], dtype=bool)
    cell_axes = tuple(range(2, next_observations.ndim))
    follows[:-1] = np.all(next_observations[:-1] == observations[1:], axis=cell_axes)
    rows, envs = np.nonzero(~follows)
    return {"next_observations/rows": rows.astype(np.int64),
            "next_observations/envs": envs.astype(np.int64),
            "next_observations/values": next_observations[rows, envs]}  # fmt: skip


def _next_observations_from_exceptions(
    observations: np.ndarray, rows: np.ndarray, envs: np.ndarray, values: np.ndarray
) -> np.ndarray:
    next_observations = np.empty_like(observations)
    next_observations[:-1] = observations[1:]
    next_observations[rows, envs] = values
    return next_observations


__all__ = ["BUFFER_FORMAT", "read_arrays", "write_arrays"]
