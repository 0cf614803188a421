"""Small helpers that work the same on numpy arrays and torch tensors."""

from __future__ import annotations

from typing import Any


def euclidean_distance(a: Any, b: Any) -> Any:
    """Euclidean norm of ``a - b`` over the last axis (numpy or torch)."""
    diff = a - b
    return (diff * diff).sum(-1) ** 0.5


def as_float(flag: Any) -> Any:
    """A boolean array as 0/1 floats of the library's default float type."""
    return flag * 1.0
