"""Usage errors and the checks a command makes before it writes anything: options, envs, agents."""

from __future__ import annotations

import argparse
import json
import pathlib
import zipfile
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import gymnasium as gym


def _usage_error(message: str) -> Exception:
    from ptl_agents.config import ConfigError

    return ConfigError(message)


def _at_least(args: argparse.Namespace, name: str, minimum: int = 1) -> None:
    """A numeric option the command would only fail on later (or silently misuse)."""
    value = getattr(args, name.replace("-", "_"), None)
    if value is not None and value < minimum:
        raise _usage_error(f"--{name} must be >= {minimum}, got {value}")


def _check_device(config: dict[str, Any]) -> None:
    """Refuse a CUDA device that is not there (torch would quietly not use it)."""
    device = str(config.get("device", "auto"))
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise _usage_error(
                f"device {device!r} requested but torch.cuda.is_available() is False; "
                f"use device=cpu or auto"
            )


def _env_spaces(env_id: str) -> tuple[gym.Space, gym.Space]:
    """Make ``env_id`` once, before anything is written: an unknown id fails here."""
    import gymnasium as gym

    import ptl_gym  # noqa: F401  (registers the env ids the commands name)

    env = gym.make(env_id)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _check_trainable(env_id: str) -> tuple[gym.Space, gym.Space]:
    """PTLAgent plans continuous actions from vector observations: say so up front."""
    from gymnasium import spaces

    observation_space, action_space = _env_spaces(env_id)
    if not isinstance(action_space, spaces.Box):
        raise _usage_error(
            f"{env_id} has a {type(action_space).__name__} action space ({action_space}); "
            f"the agent needs a continuous Box action space"
        )
    if not isinstance(observation_space, spaces.Box):
        raise _usage_error(
            f"{env_id} has a {type(observation_space).__name__} observation space; "
            f"the agent needs a Box observation space"
        )
    return observation_space, action_space


def _checkpoint_shapes(path: pathlib.Path) -> tuple[tuple | None, tuple | None]:
    """The observation and action shapes a checkpoint was trained on, without unpickling."""
    from ptl_agents.ptl import check_checkpoint

    check_checkpoint(path)  # FileNotFoundError or ValueError with a message
    if not path.exists():
        path = path.with_suffix(".zip")  # as check_checkpoint and PTLAgent.load accept
    with zipfile.ZipFile(path) as archive:
        data = json.loads(archive.read("data"))
    # SB3 writes each space's attributes beside its pickle; _shape is Box's
    return tuple(
        tuple(shape) if (shape := data.get(key, {}).get("_shape")) is not None else None
        for key in ("observation_space", "action_space")
    )  # type: ignore[return-value]


def _check_agent_on(path: pathlib.Path, env_id: str) -> None:
    """Refuse an agent whose spaces differ from ``env_id``'s, saying both shapes."""
    obs_shape, action_shape = _checkpoint_shapes(path)
    env_obs, env_action = _env_spaces(env_id)
    ours = (getattr(env_obs, "shape", None), getattr(env_action, "shape", None))
    if None not in (obs_shape, action_shape) and (obs_shape, action_shape) != ours:
        raise _usage_error(
            f"{path} was trained on observations of shape {obs_shape} and actions of shape "
            f"{action_shape}, but {env_id} has observations of shape {ours[0]} and actions "
            f"of shape {ours[1]}"
        )
