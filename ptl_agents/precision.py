"""Numeric precision of planning and training: float32, or bfloat16 where matmuls run natively.

``"bfloat16"`` runs the dynamics model's matmuls in bfloat16 while the predicted
states, the normalizer arithmetic, rewards, returns and MPPI weights stay float32,
and trains with bfloat16 autocast over float32 master weights and optimizer state.
Saved weights are float32 either way. ``"auto"`` picks bfloat16 only where the
hardware multiplies bfloat16 natively (Intel AMX or AVX512-BF16 on a CPU, a CUDA
device that supports it): emulated bfloat16 is slower than float32.
"""

from __future__ import annotations

import functools

import torch

PRECISIONS = ("auto", "float32", "bfloat16")


def check_precision(precision: str) -> str:
    """``precision`` itself, or a ``ValueError`` naming the allowed values."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return precision


@functools.cache
def native_bfloat16(device_type: str = "cpu") -> tuple[bool, str]:
    """Whether ``device_type`` ("cpu", "cuda", ...) multiplies bfloat16 natively, and why."""
    if device_type == "cuda":
        if torch.cuda.is_available() and torch.cuda.is_bf16_supported():
            return True, f"{torch.cuda.get_device_name()} supports bfloat16"
        return False, "this CUDA device lacks native bfloat16"
    if device_type != "cpu":
        return False, f"no bfloat16 check for device type {device_type!r}"
    if not torch.backends.mkldnn.is_available():
        return False, "this torch build has no oneDNN (mkldnn) for bfloat16 matmuls"
    cpu = getattr(torch, "cpu", None)
    if getattr(cpu, "_is_amx_tile_supported", lambda: False)():
        return True, "this CPU has AMX"
    if getattr(cpu, "_is_avx512_bf16_supported", lambda: False)():
        return True, "this CPU has AVX512-BF16"
    return False, "this CPU has neither AMX nor AVX512-BF16"


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> torch.dtype:
    """The compute dtype of ``precision`` on ``device`` (``"auto"`` decided by the hardware)."""
    check_precision(precision)
    if precision == "float32":
        return torch.float32
    if precision == "bfloat16":
        return torch.bfloat16
    native, _ = native_bfloat16(torch.device(device).type)
    return torch.bfloat16 if native else torch.float32


def describe_precision(precision: str, device: torch.device | str = "cpu") -> str:
    """One line for the log: which dtype ``precision`` gives on ``device``, and why."""
    dtype = resolve_precision(precision, device)
    name = "bfloat16" if dtype == torch.bfloat16 else "float32"
    if precision != "auto":
        return f"precision {name} (as requested)"
    _, why = native_bfloat16(torch.device(device).type)
    return f"precision {name} (auto: {why})"


__all__ = [
    "PRECISIONS",
    "check_precision",
    "describe_precision",
    "native_bfloat16",
    "resolve_precision",
]
