"""Run configuration: a named preset, then a YAML file, then ``key=value`` overrides.

A resolved configuration is a dict of :class:`~ptl_agents.PTLAgent` keywords, nested
as the agent's settings groups are (:mod:`ptl_agents.settings`), plus run settings
(``total_timesteps``, ``seed``, ...) at the top level. Every field is reached by its
dotted path: ``planner.n_samples=300``, ``planner.kwargs.kappa=10``,
``evaluation_planner.kwargs.kappa=15``, ``model.ensemble_size=6``; a mapping given for
a group updates its fields. The allowed keys, their types and the error messages
come from the settings' dataclasses, which check every value; unknown keys and bad
values raise :class:`ConfigError` saying what is allowed, and a flat key of before the
groups (``n_samples=300``) names its dotted path now.
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Callable, Sequence
from typing import Any

import yaml

from ptl_agents.presets import PRESETS, TOTAL_TIMESTEPS, get_preset
from ptl_agents.settings import (
    TOP_LEVEL_KEYS,
    AgentSettings,
    PlannerSettings,
    Settings,
    SettingsError,
    flat_key_error,
    group_classes,
    regroup,
)


class ConfigError(ValueError):
    """A configuration key or value that is not allowed."""


def _whole(minimum: int) -> Callable[[Any], bool]:
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= minimum


def _positive_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0


#: The run's own settings (not the agent's): key -> (check, what is allowed).
RUN_SCHEMA: dict[str, tuple[Callable[[Any], bool], str]] = {
    "total_timesteps": (lambda v: v is None or _whole(1)(v), "a whole number >= 1 or null"),
    "seed": (_whole(0), "a whole number >= 0"),
    "eval_episodes": (_whole(1), "a whole number >= 1"),
    "minutes": (lambda v: v is None or _positive_number(v), "a number of minutes > 0 or null"),
    "snapshot_minutes": (
        lambda v: v is None or _positive_number(v),
        "null (no snapshots) or minutes > 0 between kept copies of the agent",
    ),
    "n_envs": (_whole(1), "a whole number >= 1 of envs collecting together (SB3's n_envs)"),
    "device": (lambda v: isinstance(v, str), "a torch device name"),
}
RUN_KEYS = ("total_timesteps", "seed", "eval_episodes", "minutes", "snapshot_minutes", "n_envs")
RUN_DEFAULTS: dict[str, Any] = {
    "total_timesteps": None,
    "seed": 0,
    "eval_episodes": 10,
    "minutes": None,
    "snapshot_minutes": None,
    "n_envs": 1,
}
#: The agent's groups, each a mapping of its fields in a config.
GROUP_KEYS = tuple(group_classes())
#: Every top-level key of a config.
TOP_KEYS = (*TOP_LEVEL_KEYS, *GROUP_KEYS, *RUN_SCHEMA)


def planner_keys(kind: str) -> list[str]:
    """The ``planner.kwargs`` a planner kind accepts."""
    return PlannerSettings.allowed_kwargs(kind)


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


def _unknown_top(key: str) -> ConfigError:
    moved = flat_key_error(key)
    if moved is not None:
        return ConfigError(f"unknown key {key!r}: {moved}")
    return ConfigError(f"unknown key {key!r}; allowed keys: {', '.join(TOP_KEYS)} (a group's "
                       f"fields by their dotted path, e.g. planner.n_samples)")  # fmt: skip


def _group_field(group: str, name: str) -> None:
    """Refuse a field that ``group`` does not have, naming the ones it has."""
    cls = group_classes()[group]
    if name not in cls.field_names():
        moved = flat_key_error(name)
        hint = f" ({moved})" if moved and not moved.startswith(f"{name} is now {group}.") else ""
        raise ConfigError(f"unknown key {group}.{name}{hint}; {group} has: "
                          f"{', '.join(cls.field_names())}")  # fmt: skip


def set_path(config: dict[str, Any], path: Sequence[str], value: Any) -> None:
    """Set ``value`` at the dotted ``path`` of ``config``: a top-level key, a group's
    field, or a key of a mapping field (``planner.kwargs.kappa``). A mapping given for a
    group (or a mapping field) updates it key by key; ``evaluation_planner=null`` plans
    evaluation as training does."""
    path = list(path)
    head = path[0]
    if head not in TOP_KEYS:
        raise _unknown_top(head)
    if head not in GROUP_KEYS:
        if len(path) > 1:
            raise ConfigError(f"unknown key {'.'.join(path)!r}: {head} has no fields")
        config[head] = value
        return
    if len(path) == 1:
        if value is None and head == "evaluation_planner":
            config[head] = None
            return
        if not isinstance(value, dict):
            hint = ""
            if head == "planner" and isinstance(value, str):
                hint = f" (the planner's kind is planner.kind={value})"
            raise ConfigError(f"{head} is a group of settings: give a mapping of its fields "
                              f"or set one by its dotted path, e.g. {head}.<field>=...{hint}; "
                              f"got {value!r}")  # fmt: skip
        for name, item in value.items():
            set_path(config, [head, name], item)
        return
    name = path[1]
    _group_field(head, name)
    group = config.get(head)
    group = {} if group is None else dict(group)
    if len(path) == 2:
        if isinstance(value, dict) and isinstance(group.get(name), dict):
            group[name] = {**group[name], **value}  # a mapping updates, not replaces
        else:
            group[name] = value
    elif len(path) == 3 and isinstance(getattr(group_classes()[head](), name), dict):
        group[name] = {**(group.get(name) or {}), path[2]: value}
    else:
        raise ConfigError(f"unknown key {'.'.join(path)!r}: only a mapping field (such as "
                          f"planner.kwargs.<name>) nests below a group's field")  # fmt: skip
    config[head] = group


def agent_settings(config: dict[str, Any]) -> AgentSettings:
    """The checked :class:`AgentSettings` of a config's agent keys."""
    given = {k: config[k] for k in (*TOP_LEVEL_KEYS, *GROUP_KEYS) if k in config}
    try:
        return AgentSettings.from_dict(given)
    except SettingsError as err:
        raise ConfigError(f"bad value for {err.key or 'the settings'}: {err}") from None


def validate(config: dict[str, Any]) -> dict[str, Any]:
    """Check every key and value (the agent's through its settings); returns the config."""
    for key in config:
        if key not in TOP_KEYS and key != "preset":
            raise _unknown_top(key)
    for key, (check, allowed) in RUN_SCHEMA.items():
        if key in config and not check(config[key]):
            raise ConfigError(f"bad value for {key}: {config[key]!r} (allowed: {allowed})")
    agent_settings(config)
    return config


def normalized(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` with every group complete (the defaults filled in), values as plain
    YAML; ``evaluation_planner`` stays the overlay it was given as. A flat config of
    before the groups (a saved ``config.yaml``) is regrouped first; keys that are not
    settings (``command``, ``env``, ...) pass through."""
    config = regroup(config)
    settings = agent_settings(config)
    out = dict(config)
    for name in GROUP_KEYS:
        if name != "evaluation_planner":
            out[name] = getattr(settings, name).to_dict()
    overlay = config.get("evaluation_planner")
    out["evaluation_planner"] = None if not overlay else dict(overlay)
    for name in TOP_LEVEL_KEYS:
        value = getattr(settings, name)
        out[name] = value if not isinstance(value, Settings) else value.to_dict()
    return out


def resolve(
    preset: str | None = None,
    config_file: str | pathlib.Path | None = None,
    overrides: Sequence[str] = (),
    default_preset: str = "quick",
) -> dict[str, Any]:
    """The preset, updated by the YAML file's keys, then by each ``key=value``.

    The preset is ``preset`` if given, else the file's ``preset:`` key, else
    ``default_preset``. A key of the file may be a group's mapping or a dotted path.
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
    config = {**get_preset(preset), "device": "auto", **RUN_DEFAULTS}
    for key, value in from_file.items():
        set_path(config, str(key).split("."), value)
    for text in overrides:
        set_path(config, *parse_override(text))
    validate(config)
    config = normalized(config)
    if config["total_timesteps"] is None:
        config["total_timesteps"] = TOTAL_TIMESTEPS[preset]
    return {"preset": preset, **config}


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
