"""What every settings group shares: the :class:`Settings` base class.

A group (:class:`~ptl_agents.settings.ModelSettings`, ...) is a frozen dataclass
deriving from :class:`Settings`, which gives it construction from a mapping of its
fields (:meth:`~Settings.from_dict`, naming an unknown key and, for an old flat key,
where it is now), :meth:`~Settings.to_dict` (plain YAML/JSON values), partial overlays
(:meth:`~Settings.overlay`) and their inverse (:meth:`~Settings.changes_from`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from ptl_agents.legacy_settings import moved_hint
from ptl_agents.settings_checks import SettingsError

#: Keys of a group that are mappings: a partial overlay merges them key by key.
_MAPPING_FIELDS = ("kwargs", "exploration_kwargs")


def _plain(value: Any) -> Any:
    """A YAML/JSON value: tuples become lists, mappings plain dicts, groups their dicts."""
    if isinstance(value, Settings):
        return value.to_dict()
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


class Settings:
    """What every group shares: construction from a dict, ``to_dict``, overlays."""

    #: The group's name: its keyword of :class:`~ptl_agents.PTLAgent` and its config key.
    group: ClassVar[str] = ""

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]):
        """The group from a mapping of its fields (missing ones take their defaults)."""
        if not isinstance(data, Mapping):
            raise SettingsError(
                f"{cls.group} must be a mapping of its settings or a {cls.__name__}, got {data!r}",
                cls.group,
            )
        unknown = [k for k in data if k not in cls.field_names()]
        if unknown:
            key = unknown[0]
            raise SettingsError(
                f"unknown setting {cls.group}.{key}{moved_hint(key, cls.group)}; "
                f"{cls.group} has: {', '.join(cls.field_names())}",
                f"{cls.group}.{key}",
            )
        try:
            return cls(**data)
        except SettingsError as err:
            raise _prefixed(err, cls.group) from None

    @classmethod
    def coerce(cls, value: Any):
        """``value`` as this group: an instance, a mapping of fields, or None (defaults)."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        return cls.from_dict(value)

    def to_dict(self) -> dict[str, Any]:
        """Every field as a plain value (lists for tuples), in definition order."""
        return {name: _plain(getattr(self, name)) for name in self.field_names()}

    def overlay(self, changes: Mapping[str, Any] | None):
        """A copy with ``changes`` (a mapping of fields) applied and checked; the mapping
        fields (a planner's ``kwargs``, ``exploration_kwargs``) merge key by key."""
        if not changes:
            return self
        if isinstance(changes, Settings):
            raise TypeError("overlay() takes a mapping of fields; use the instance itself")
        merged = self.to_dict()
        for key, value in changes.items():
            if key in _MAPPING_FIELDS and isinstance(value, Mapping) and key in merged:
                merged[key] = {**merged[key], **value}
            else:
                merged[key] = value
        return type(self).from_dict(merged)

    def changes_from(self, base: Settings) -> dict[str, Any]:
        """The fields where this group differs from ``base`` (for a mapping field, the
        keys whose values differ): what :meth:`overlay` on ``base`` needs to give it."""
        ours, theirs = self.to_dict(), base.to_dict()
        changes: dict[str, Any] = {}
        for key, value in ours.items():
            if key in _MAPPING_FIELDS and isinstance(value, dict):
                diff = {k: v for k, v in value.items() if theirs[key].get(k, _MISSING) != v}
                if diff:
                    changes[key] = diff
            elif value != theirs[key]:
                changes[key] = value
        return changes

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)  # frozen dataclasses normalize in __post_init__


_MISSING = object()


def _prefixed(err: SettingsError, group: str) -> SettingsError:
    """``err`` of a group's field, its key and message given the group's dotted path."""
    key = err.key
    if key is None:
        return SettingsError(f"{group}: {err}", group)
    if key.startswith(f"{group}."):
        return err
    message = str(err)
    head = key.split(".")[0]
    message = f"{group}.{message}" if message.startswith(head) else f"{group}: {message}"
    return SettingsError(message, f"{group}.{key}")


__all__ = ["Settings"]
