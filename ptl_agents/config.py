"""Run configuration: a named preset, then a YAML file, then ``key=value`` overrides.

A resolved configuration is a flat dict of :class:`~ptl_agents.PTLAgent` keywords
plus run settings (``total_timesteps``, ``seed``, ...). Nested planner settings are
addressed with a dot: ``planner_kwargs.kappa=10``. Unknown keys and bad values
raise :class:`ConfigError` saying what is allowed.
"""

from __future__ import annotations

import inspect
import math
import pathlib
from collections.abc import Callable, Sequence
from typing import Any

import yaml

from ptl_agents.models import MEMBER_BATCHES, NORMALIZER_UPDATES, WEIGHT_INITS
from ptl_agents.planners import PLANNERS
from ptl_agents.policies import PLANNING_KEYS, check_planning
from ptl_agents.precision import PRECISIONS
from ptl_agents.presets import PRESETS, TOTAL_TIMESTEPS, get_preset


class ConfigError(ValueError):
    """A configuration key or value that is not allowed."""


def _whole(minimum: int) -> Callable[[Any], bool]:
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= minimum


def _optional(check: Callable[[Any], bool]) -> Callable[[Any], bool]:
    return lambda v: v is None or check(v)


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


#: key -> (check, what is allowed)
SCHEMA: dict[str, tuple[Callable[[Any], bool], str]] = {
    "planner": (lambda v: v in PLANNERS, f"one of {sorted(PLANNERS)}"),
    "horizon": (_whole(1), "a whole number >= 1"),
    "n_samples": (_whole(1), "a whole number >= 1"),
    "planner_kwargs": (lambda v: isinstance(v, dict), "a mapping of planner settings"),
    "ensemble_size": (_whole(1), "a whole number >= 1"),
    "net_arch": (
        lambda v: isinstance(v, list) and len(v) > 0 and all(_whole(1)(h) for h in v),
        "a list of layer widths >= 1",
    ),
    "learning_rate": (lambda v: _number(v) and v > 0, "a number > 0"),
    "batch_size": (_whole(1), "a whole number >= 1"),
    "n_epochs": (_whole(1), "a whole number >= 1"),
    "n_initial_epochs": (_optional(_whole(1)), "a whole number >= 1 or null"),
    "max_gradient_steps": (_optional(_whole(1)), "a whole number >= 1 or null"),
    "reinitialize_model": (lambda v: isinstance(v, bool), "true or false"),
    "refit_every": (_whole(0), "a whole number >= 0 (0: never)"),
    "refit_epochs": (_whole(1), "a whole number >= 1"),
    "shrink_perturb_every": (_whole(0), "a whole number >= 0 (0: never)"),
    "shrink_perturb_mix": (lambda v: _number(v) and 0 < v <= 1, "a number in (0, 1]"),
    "n_random_rollouts": (_whole(0), "a whole number >= 0"),
    "random_rollout_length": (_whole(1), "a whole number >= 1"),
    "rollouts_per_iteration": (_whole(1), "a whole number >= 1"),
    "random_phase_in_steps": (lambda v: isinstance(v, bool), "true or false"),
    "random_steps_per_iteration": (_whole(0), "a whole number >= 0"),
    "pre_drop_restarts": (_whole(0), "a whole number >= 0 (0: none)"),
    "pre_drop_lookback": (
        lambda v: (
            isinstance(v, list | tuple)
            and len(v) == 2
            and all(_whole(1)(k) for k in v)
            and v[0] <= v[1]
        ),
        "two whole numbers [nearest, farthest] of steps before a drop, 1 <= nearest <= farthest",
    ),
    "pre_drop_restart_steps": (_whole(1), "a whole number >= 1"),
    "pre_drop_restart_noise": (
        _optional(lambda v: _number(v) and math.isfinite(v) and v >= 0),
        "null (the training noise) or a finite number >= 0",
    ),
    "symmetry_augmentation": (lambda v: isinstance(v, bool), "true or false"),
    "train_noise": (lambda v: _number(v) and 0 <= v < 1, "a number in [0, 1)"),
    "loss_horizon": (_whole(1), "a whole number >= 1"),
    "member_batches": (lambda v: v in MEMBER_BATCHES, f"one of {list(MEMBER_BATCHES)}"),
    "pre_drop_weight": (
        lambda v: _number(v) and math.isfinite(v) and v > 0,
        "a finite number > 0 (1: every transition weighs the same)",
    ),
    "weight_init": (lambda v: v in WEIGHT_INITS, f"one of {list(WEIGHT_INITS)}"),
    "normalizer_update": (
        _optional(lambda v: v in NORMALIZER_UPDATES),
        f"null or one of {list(NORMALIZER_UPDATES)}",
    ),
    "known_targets": (lambda v: isinstance(v, bool), "true or false"),
    "risk_aversion": (lambda v: _number(v) and v >= 0, "a number >= 0"),
    "drop_risk_weight": (lambda v: _number(v) and v >= 0, "a number >= 0"),
    "drop_risk_lookahead": (_whole(1), "a whole number >= 1"),
    "drop_risk_classifier": (_optional(lambda v: isinstance(v, bool)), "true, false or null"),
    "drop_margin": (lambda v: _number(v) and v >= 0, "a number >= 0 (metres)"),
    "target_lead": (
        _optional(lambda v: _number(v) and math.isfinite(v) and v >= 0),
        "null (the task's targets) or a finite number >= 0 (rad)",
    ),
    "deterministic_planning": (
        _optional(lambda v: isinstance(v, dict) and set(v) <= set(PLANNING_KEYS)),
        f"null or a mapping with keys among {list(PLANNING_KEYS)}",
    ),
    "exploration_kwargs": (lambda v: isinstance(v, dict), "a mapping"),
    "action_noise": (
        _optional(lambda v: _number(v) and v >= 0),
        "null or a number >= 0 (std of Gaussian noise on the training rollouts' actions)",
    ),
    "action_noise_correlation": (
        lambda v: _number(v) and 0 <= v < 1,
        "a number in [0, 1) (the action noise's step-to-step correlation)",
    ),
    "termination_penalty": (_optional(_number), "a number or null"),
    "buffer_size": (_whole(1), "a whole number >= 1"),
    "device": (lambda v: isinstance(v, str), "a torch device name"),
    "precision": (lambda v: v in PRECISIONS, f"one of {list(PRECISIONS)}"),
    # run settings
    "total_timesteps": (_optional(_whole(1)), "a whole number >= 1 or null (preset's)"),
    "seed": (_whole(0), "a whole number >= 0"),
    "eval_episodes": (_whole(1), "a whole number >= 1"),
    "minutes": (_optional(lambda v: _number(v) and v > 0), "a number of minutes > 0 or null"),
    "snapshot_minutes": (
        _optional(lambda v: _number(v) and v > 0),
        "null (no snapshots) or minutes > 0 between kept copies of the agent",
    ),
}
RUN_KEYS = ("total_timesteps", "seed", "eval_episodes", "minutes", "snapshot_minutes")
RUN_DEFAULTS: dict[str, Any] = {
    "total_timesteps": None,
    "seed": 0,
    "eval_episodes": 10,
    "minutes": None,
    "snapshot_minutes": None,
}


def planner_keys(planner: str) -> list[str]:
    """The ``planner_kwargs`` a planner accepts."""
    params = inspect.signature(PLANNERS[planner].__init__).parameters
    return [p for p in params if p not in ("self", "action_dim", "horizon", "n_samples", "seed")]


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b=value"`` -> (["a", "b"], value), the value read as YAML (``10``, ``[1, 2]``)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"an override must look like key=value, got {text!r}")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as err:
        raise ConfigError(f"cannot read the value of {text!r}: {err}") from err
    return key.strip().split("."), value


def _set(config: dict[str, Any], path: list[str], value: Any) -> None:
    if path == ["deterministic_planning"] and isinstance(value, dict) and config.get(path[0]):
        for key, item in value.items():  # its planner_kwargs merge too, as the top level's
            _set(config, [path[0], key], item)
    elif len(path) == 1 and isinstance(value, dict) and isinstance(config.get(path[0]), dict):
        config[path[0]] = {**config[path[0]], **value}  # a mapping updates, not replaces
    elif len(path) == 1:
        config[path[0]] = value
    elif len(path) == 2 and path[0] in ("planner_kwargs", "exploration_kwargs"):
        config.setdefault(path[0], {})
        config[path[0]] = {**config[path[0]], path[1]: value}
    elif path[0] == "deterministic_planning" and len(path) in (2, 3):
        overlay = dict(config.get("deterministic_planning") or {})
        if len(path) == 3 and path[1] != "planner_kwargs":
            raise ConfigError(
                f"unknown key {'.'.join(path)!r}: only "
                f"deterministic_planning.planner_kwargs.<name> nests further"
            )
        if len(path) == 3:
            overlay["planner_kwargs"] = {**overlay.get("planner_kwargs", {}), path[2]: value}
        elif path[1] == "planner_kwargs" and isinstance(value, dict):
            overlay["planner_kwargs"] = {**overlay.get("planner_kwargs", {}), **value}
        else:
            overlay[path[1]] = value
        config["deterministic_planning"] = overlay
    else:
        raise ConfigError(
            f"unknown key {'.'.join(path)!r}: only planner_kwargs.<name>, "
            f"exploration_kwargs.<name> and deterministic_planning.<key> may be nested"
        )


def validate(config: dict[str, Any]) -> dict[str, Any]:
    """Check every key and value; returns the config."""
    unknown = sorted(set(config) - set(SCHEMA))
    if unknown:
        raise ConfigError(f"unknown keys {unknown}; allowed keys: {sorted(SCHEMA)}")
    for key, value in config.items():
        check, allowed = SCHEMA[key]
        if not check(value):
            raise ConfigError(f"bad value for {key}: {value!r} (allowed: {allowed})")
    for key in ("refit_every", "shrink_perturb_every"):
        if config.get(key) and config.get("reinitialize_model"):
            raise ConfigError(f"{key} > 0 needs reinitialize_model: false (a model "
                              "re-initialized at every training is always fresh)")  # fmt: skip
    if config.get("action_noise_correlation") and not config.get("action_noise"):
        raise ConfigError("action_noise_correlation > 0 needs action_noise > 0 (the std of "
                          "the correlated noise)")  # fmt: skip
    allowed_planner = planner_keys(config["planner"])
    bad = sorted(set(config.get("planner_kwargs", {})) - set(allowed_planner))
    if bad:
        raise ConfigError(
            f"unknown planner_kwargs {bad} for planner {config['planner']!r}; "
            f"allowed: {allowed_planner}"
        )
    overlay = config.get("deterministic_planning") or {}
    try:
        check_planning(overlay)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"bad deterministic_planning: {err}") from err
    classifier = config.get("drop_risk_classifier")
    if classifier is None:
        classifier = config.get("drop_risk_weight", 0) > 0
    for where, weight in (("drop_risk_weight", config.get("drop_risk_weight", 0)),
                          ("deterministic_planning.drop_risk_weight",
                           overlay.get("drop_risk_weight", 0))):  # fmt: skip
        if weight > 0 and not classifier:
            raise ConfigError(f"{where}={weight} needs a drop-risk classifier, and "
                              "drop_risk_classifier is false")  # fmt: skip
    bad = sorted(set(overlay.get("planner_kwargs") or {}) - set(allowed_planner))
    if bad:
        raise ConfigError(
            f"unknown deterministic_planning.planner_kwargs {bad} for planner "
            f"{config['planner']!r}; allowed: {allowed_planner}"
        )
    bad = sorted(set(config.get("exploration_kwargs", {})) - {"vel_min", "vel_max", "hold"})
    if bad:
        raise ConfigError(f"unknown exploration_kwargs {bad}; allowed: hold, vel_max, vel_min")
    return config


def resolve(
    preset: str | None = None,
    config_file: str | pathlib.Path | None = None,
    overrides: Sequence[str] = (),
    default_preset: str = "quick",
) -> dict[str, Any]:
    """The preset, updated by the YAML file's keys, then by each ``key=value``.

    The preset is ``preset`` if given, else the file's ``preset:`` key, else
    ``default_preset``.
    """
    from_file: dict[str, Any] = {}
    if config_file is not None:
        try:
            from_file = yaml.safe_load(pathlib.Path(config_file).read_text()) or {}
        except (OSError, yaml.YAMLError) as err:
            raise ConfigError(f"cannot read the config file {config_file}: {err}") from err
        if not isinstance(from_file, dict):
            raise ConfigError(f"the config file {config_file} must hold a mapping of keys")
        file_preset = from_file.pop("preset", None)
        preset = preset or file_preset
    preset = preset or default_preset
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    config = {"preset": preset, **get_preset(preset), "device": "auto", **RUN_DEFAULTS}
    for key, value in from_file.items():
        _set(config, key.split("."), value)
    for text in overrides:
        _set(config, *parse_override(text))
    name = config.pop("preset")
    validate(config)
    if config["total_timesteps"] is None:
        config["total_timesteps"] = TOTAL_TIMESTEPS[name]
    return {"preset": name, **config}


def agent_kwargs(config: dict[str, Any]) -> dict[str, Any]:
    """The :class:`~ptl_agents.PTLAgent` keywords of a resolved config."""
    return {k: v for k, v in config.items() if k not in (*RUN_KEYS, "preset")}


def save(config: dict[str, Any], folder: str | pathlib.Path, **extra: Any) -> pathlib.Path:
    """Write the resolved config (plus e.g. the command and env id) as ``config.yaml``."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "config.yaml"
    path.write_text(yaml.safe_dump({**extra, **config}, sort_keys=False))
    return path
