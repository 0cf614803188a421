"""The checks every settings field goes through, and the error they raise.

Each settings group (:mod:`ptl_agents.settings`) normalizes its fields in
``__post_init__`` with these: :func:`whole`, :func:`number`, :func:`choice`,
:func:`flag` and :func:`mapping` return the value as the field keeps it, or raise
:class:`SettingsError` naming the field and what it allows. :func:`keywords_of` lists
the keywords a class (a planner, the exploration) takes, for the groups that hold them.
"""

from __future__ import annotations

import inspect
import math
import numbers
from collections.abc import Mapping
from typing import Any

import numpy as np


class SettingsError(ValueError):
    """A setting that is not allowed; ``key`` is its dotted path where known."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def whole(name: str, value: Any, minimum: int = 1, optional: bool = False) -> int | None:
    """``value`` as an int >= ``minimum`` (None allowed if ``optional``)."""
    if optional and value is None:
        return None
    if not _is_number(value) or not math.isfinite(value) or int(value) != value:
        raise SettingsError(
            f"{name} must be a whole number >= {minimum}{' or None' if optional else ''}, "
            f"got {value!r}",
            name,
        )
    if value < minimum:
        raise SettingsError(f"{name} must be a whole number >= {minimum}, got {value!r}", name)
    return int(value)


def number(
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    optional: bool = False,
    what: str = "",
) -> float | None:
    """``value`` as a finite float in the given range (None allowed if ``optional``)."""
    if optional and value is None:
        return None
    ok = _is_number(value) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        if low is not None and high is not None:
            bounds = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
            allowed = f"number in {bounds}"
        elif low is not None:
            allowed = f"finite number {'>' if low_open else '>='} {low:g}"
        else:
            allowed = "finite number"
        none = " or None" if optional else ""
        raise SettingsError(f"{name} must be a {allowed}{none}{what}, got {value!r}", name)
    return float(value)


def choice(name: str, value: Any, choices: tuple, optional: bool = False) -> Any:
    """``value`` if it is one of ``choices`` (or None if ``optional``)."""
    if optional and value is None:
        return None
    if not isinstance(value, str) or value not in choices:
        none = " or None" if optional else ""
        raise SettingsError(f"{name} must be one of {list(choices)}{none}, got {value!r}", name)
    return value


def flag(name: str, value: Any, optional: bool = False) -> bool | None:
    """``value`` if it is a bool (or None if ``optional``)."""
    if optional and value is None:
        return None
    if not isinstance(value, (bool, np.bool_)):
        none = ", false or None" if optional else " or false"
        raise SettingsError(f"{name} must be true{none}, got {value!r}", name)
    return bool(value)


def mapping(name: str, value: Any) -> dict[str, Any]:
    """A copy of ``value`` if it is a mapping with string keys (None: empty)."""
    if value is None:
        return {}
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise SettingsError(f"{name} must be a mapping of names to values, got {value!r}", name)
    return dict(value)


def keywords_of(cls: type, skip: tuple[str, ...]) -> list[str]:
    """The keyword parameters of ``cls.__init__`` other than ``skip``."""
    parameters = inspect.signature(cls.__init__).parameters
    return [p for p in parameters if p not in ("self", *skip)]


__all__ = ["SettingsError", "choice", "flag", "keywords_of", "mapping", "number", "whole"]
