"""The layers the dynamics models are built of: the normalizer, the stacked
ensemble linear layer, and the fused products a planning step runs."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch
from torch import nn

if TYPE_CHECKING:
    from ptl_agents.models import EnsembleDynamics

# Adam's moment estimates decay into denormal floats, which slowed training and
# planning 20-30x at random moments on these CPUs; flushing them changes no result.
torch.set_flush_denormal(True)


_MIN_STD = 1e-6


#: Weight initializations of :class:`EnsembleLinear` (``"xavier"`` is PDDM's).
WEIGHT_INITS = ("torch", "xavier")


class Normalizer(nn.Module):
    """Mean/std of observations, actions and state changes, stored as buffers (so saved).

    :param obs_dim: observation size.
    :param action_dim: action size.
    """

    def __init__(self, obs_dim: int, action_dim: int) -> None:
        super().__init__()
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("action_mean", torch.zeros(action_dim))
        self.register_buffer("action_std", torch.ones(action_dim))
        self.register_buffer("delta_mean", torch.zeros(obs_dim))
        self.register_buffer("delta_std", torch.ones(obs_dim))

    @torch.no_grad()
    def fit(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor) -> None:
        """Set the statistics from a batch of transitions, each of shape (N, dim)."""
        if obs.ndim != 2 or obs.shape != next_obs.shape or actions.shape[0] != obs.shape[0]:
            raise ValueError(
                f"fit expects obs and next_obs of shape (N, {self.obs_mean.numel()}) and "
                f"actions of shape (N, {self.action_mean.numel()}); got {tuple(obs.shape)}, "
                f"{tuple(actions.shape)}, {tuple(next_obs.shape)}"
            )
        if obs.shape[0] < 2:
            raise ValueError("fit needs at least two transitions to estimate a spread")
        actions = actions.clamp(-1.0, 1.0)
        delta = next_obs - obs
        for name, value in (("obs", obs), ("action", actions), ("delta", delta)):
            getattr(self, f"{name}_mean").copy_(value.mean(0))
            getattr(self, f"{name}_std").copy_(value.std(0).clamp_min(_MIN_STD))

    def input_statistics(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of the network input ``[s, a]`` (copies)."""
        mean = torch.cat([self.obs_mean, self.action_mean])
        return mean, torch.cat([self.obs_std, self.action_std])

    def normalize_inputs(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Normalized ``[s, a]`` (actions clipped to [-1, 1] first), any leading shape."""
        norm_obs = (obs - self.obs_mean) / self.obs_std
        norm_act = (actions.clamp(-1.0, 1.0) - self.action_mean) / self.action_std
        return torch.cat([norm_obs, norm_act], dim=-1)

    def normalize_delta(self, delta: torch.Tensor) -> torch.Tensor:
        """A state change in the model's output units."""
        return (delta - self.delta_mean) / self.delta_std

    def denormalize_delta(self, norm_delta: torch.Tensor) -> torch.Tensor:
        """The model's output back in observation units."""
        return norm_delta * self.delta_std + self.delta_mean


class EnsembleLinear(nn.Module):
    """E independent linear layers applied at once: (E, B, in) -> (E, B, out).

    :param ensemble_size: number of members E.
    :param in_features: input size.
    :param out_features: output size.
    :param bias: whether the layer has a bias.
    """

    def __init__(
        self, ensemble_size: int, in_features: int, out_features: int, bias: bool = True
    ) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(ensemble_size, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(ensemble_size, 1, out_features)) if bias else None
        self.reset_parameters()

    def reset_parameters(self, weight_init: str = "torch") -> None:
        """Re-draw every member's weights: ``"torch"`` (``nn.Linear``'s default) or
        ``"xavier"`` (Glorot-uniform weights and zero biases, PDDM's TensorFlow init)."""
        fan_in, fan_out = self.weight.shape[1], self.weight.shape[2]
        if weight_init == "xavier":
            bound = math.sqrt(6.0 / (fan_in + fan_out))
            nn.init.uniform_(self.weight, -bound, bound)
            if self.bias is not None:
                nn.init.zeros_(self.bias)
            return
        if weight_init != "torch":
            raise ValueError(f"weight_init must be one of {WEIGHT_INITS}, got {weight_init!r}")
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(E, B, in) -> (E, B, out): each member's own affine map, one batched matmul."""
        if self.bias is None:
            return torch.bmm(x, self.weight)
        return torch.baddbmm(self.bias, x, self.weight)


def _folded_input_layers(
    layers: Sequence[EnsembleLinear],
    norms: Sequence[Normalizer],
    centre: torch.Tensor,
    dtype: torch.dtype,
) -> tuple[torch.Tensor, torch.Tensor]:
    """First layers of one or more columns as one product, normalizers folded in, for planning.

    Column ``i`` computes ``W_i [(s - mu_i) / sd_i, (a - mu_a,i) / sd_a,i] + b_i``. Fed the
    same input ``[s - centre, a]`` (the state centred in float32, so a bfloat16 cast
    keeps the precision of the deviation rather than of the raw value), all columns
    are one product with their folded weights concatenated along the output.
    Precomputing the action half for all H steps at once measured slower here (its
    per-step addend is as large as the layer's output, in float32 and in bfloat16)
    than this single product per step.

    :return: weight (E, obs + act, sum of widths) and bias (E, 1, sum of widths), in ``dtype``.
    """
    weights, biases = [], []
    for layer, norm in zip(layers, norms, strict=True):
        obs_dim = norm.obs_mean.numel()
        w_obs, w_act = layer.weight[:, :obs_dim], layer.weight[:, obs_dim:]
        scale = torch.cat([norm.obs_std, norm.action_std])
        weights.append(layer.weight / scale[None, :, None])
        offset_obs = (centre - norm.obs_mean) / norm.obs_std
        biases.append(
            layer.bias
            + torch.matmul(offset_obs, w_obs).unsqueeze(1)
            - torch.matmul(norm.action_mean / norm.action_std, w_act).unsqueeze(1)
        )
    return torch.cat(weights, dim=-1).to(dtype), torch.cat(biases, dim=-1).to(dtype)


class _Scratch:
    """Output buffers of one planning call, allocated at the first step and reused after.

    Planning makes the same few large tensors at every step; fresh allocations of
    that size go to the OS (mmap) and back each time, which measured 1.5x slower
    than the same products written into reused buffers here.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, torch.Tensor] = {}

    def __call__(
        self, name: str, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device
    ) -> torch.Tensor:
        """The buffer called ``name``, made with this shape and dtype at the first call."""
        buffer = self._buffers.get(name)
        if buffer is None:
            buffer = self._buffers[name] = torch.empty(shape, dtype=dtype, device=device)
        return buffer


def _next_state_into(
    out: torch.Tensor, state: torch.Tensor, bias: torch.Tensor, h: torch.Tensor,
    weight: torch.Tensor, scratch: _Scratch,
) -> torch.Tensor:  # fmt: skip
    """``out = state + bias + h @ weight``, the state kept in its own (float32) precision.

    ``bias`` and ``weight`` are in the dtype of ``h`` (see :func:`_folded_output_layer`).
    """
    if h.dtype == out.dtype:
        return torch.add(state, bias, out=out).baddbmm_(h, weight)
    # The change (bias included) in bfloat16 is as precise as the matmul that makes it;
    # only the sum with the state must be float32, so the states do not drift.
    delta = scratch("delta", (*h.shape[:-1], weight.shape[-1]), h.dtype, h.device)
    torch.baddbmm(bias, h, weight, out=delta)
    return torch.add(state, delta, out=out)  # promotes the bf16 change to float32


def _relu_(x: torch.Tensor) -> torch.Tensor:
    """In-place ReLU; for bfloat16 on the int16 view of the same bits.

    A bfloat16's sign is its top bit, so ``max(bits, 0)`` as int16 zeroes exactly the
    negative values (NaNs with the sign bit set become 0 too). The integer kernel ran
    4x faster than bfloat16's own ReLU here, which converts to float32 and back.
    """
    if x.dtype == torch.bfloat16:
        x.view(torch.int16).clamp_min_(0)
        return x
    return x.relu_()


def _folded_output_layer(
    layer: EnsembleLinear, norm: Normalizer, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """The output layer with the delta denormalization folded in: (weight, bias) in ``dtype``."""
    weight, bias = layer.weight * norm.delta_std, layer.bias * norm.delta_std + norm.delta_mean
    return weight.to(dtype), bias.to(dtype)


def _cast(layer: EnsembleLinear, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor | None]:
    bias = None if layer.bias is None else layer.bias.to(dtype)
    return layer.weight.to(dtype), bias


def _roll(
    model: EnsembleDynamics,
    obs: torch.Tensor,
    actions: torch.Tensor,
    step: Callable[[torch.Tensor, torch.Tensor, torch.Tensor, _Scratch], None],
) -> torch.Tensor:
    """The planning loop shared by the fast paths: inputs and states preallocated.

    ``step(x, state, out, scratch)`` writes the next states of all members into
    ``out`` from the first-layer input ``x = [state - obs_mean, action]`` (E, B*N,
    obs + act) in the compute dtype; the action half of every step's input is
    filled once, the state half at each step (centred in float32, then cast, so a
    bfloat16 input keeps the precision of the deviation from the mean rather than
    of the raw value).
    """
    e, dtype, obs_dim = model.ensemble_size, model.compute_dtype, model.obs_dim
    batch, n, horizon, action_dim = actions.shape
    rows = batch * n
    inputs = torch.empty(horizon, e, rows, obs_dim + action_dim, dtype=dtype, device=obs.device)
    per_step = actions.clamp(-1.0, 1.0).permute(2, 0, 1, 3).reshape(horizon, 1, rows, action_dim)
    inputs[..., obs_dim:] = per_step
    states = torch.empty(horizon + 1, e, rows, obs_dim, dtype=obs.dtype, device=obs.device)
    states[0] = obs.repeat_interleave(n, dim=0)
    centre, scratch = model.normalizer.obs_mean, _Scratch()
    for t in range(horizon):
        torch.sub(states[t], centre, out=inputs[t, ..., :obs_dim])
        step(inputs[t], states[t], states[t + 1], scratch)
    return states.view(horizon + 1, e, batch, n, obs_dim)


#: A normalizer's (input mean, input std, delta mean, delta std).
_Statistics = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def _statistics(norm: Normalizer) -> _Statistics:
    """Copies of ``norm``'s statistics, to re-express a model's layers from or to them."""
    in_mean, in_std = norm.input_statistics()
    return in_mean, in_std, norm.delta_mean.clone(), norm.delta_std.clone()
