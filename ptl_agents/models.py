"""Dynamics models: a normalizer and an ensemble of MLPs evaluated as one batched computation.

As PDDM (Nagabandi et al. 2019), each member predicts the normalized state change
``(s' - s - mean_delta) / std_delta`` from the normalized ``(s, a)``; actions are
clipped to [-1, 1] at the input; the loss is the MSE of eq. 7 of the PTL paper.
The E members' weights are stacked, so a forward pass over all members is a few
``baddbmm`` calls with no Python loop over members or samples.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import torch
from torch import nn

# Adam's moment estimates decay into denormal floats, which slowed training and
# planning 20-30x at random moments on these CPUs; flushing them changes no result.
torch.set_flush_denormal(True)

_MIN_STD = 1e-6
#: Weight initializations of :class:`EnsembleLinear` (``"xavier"`` is PDDM's).
WEIGHT_INITS = ("torch", "xavier")
#: What :meth:`EnsembleDynamics.refit_normalizer` does with the statistics.
NORMALIZER_UPDATES = ("refit", "preserve", "freeze")
#: How :func:`fit_dynamics` deals minibatches to the members: one for all (PDDM) or
#: one shuffle per member (PETS-like: the members see the data in different orders).
MEMBER_BATCHES = ("shared", "independent")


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


class EnsembleDynamics(nn.Module):
    """An ensemble of MLPs predicting the normalized state change (PDDM's model).

    :param obs_dim: observation size.
    :param action_dim: action size.
    :param ensemble_size: number of members E (paper: 3).
    :param net_arch: hidden layer sizes (paper: [250, 250]), ReLU between them.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        ensemble_size: int = 3,
        net_arch: Sequence[int] = (250, 250),
        weight_init: str = "torch",
    ) -> None:
        super().__init__()
        if weight_init not in WEIGHT_INITS:
            raise ValueError(f"weight_init must be one of {WEIGHT_INITS}, got {weight_init!r}")
        if ensemble_size < 1 or any(int(h) < 1 for h in net_arch):
            raise ValueError(
                f"ensemble_size must be >= 1 and every net_arch entry >= 1, got "
                f"ensemble_size={ensemble_size}, net_arch={list(net_arch)}"
            )
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.ensemble_size = int(ensemble_size)
        self.net_arch = [int(h) for h in net_arch]
        sizes = [self.obs_dim + self.action_dim, *self.net_arch, self.obs_dim]
        self.layers = nn.ModuleList(
            EnsembleLinear(self.ensemble_size, a, b)
            for a, b in zip(sizes[:-1], sizes[1:], strict=True)
        )
        self.weight_init = weight_init
        if weight_init != "torch":
            for layer in self.layers:
                layer.reset_parameters(weight_init)
        self.normalizer = Normalizer(self.obs_dim, self.action_dim)
        #: dtype of the matmuls in :meth:`rollout` (see :mod:`ptl_agents.precision`); the
        #: weights themselves stay float32.
        self.compute_dtype = torch.float32

    def reset_parameters(self) -> None:
        """Re-initialize every member's weights (the normalizer is kept)."""
        for layer in self.layers:
            layer.reset_parameters(self.weight_init)

    @torch.no_grad()
    def shrink_perturb(self, mix: float) -> None:
        """Move the weights a share ``mix`` of the way to a fresh initialization.

        ``w <- (1 - mix) * w + mix * w_fresh`` for every parameter that
        :meth:`reset_parameters` re-draws (Ash & Adams 2020's shrink and perturb, in
        its interpolation form): a warm-started model keeps most of what it computes
        and regains some of a fresh one's ability to fit new data. Parameters that
        :meth:`reset_parameters` leaves alone (a progressive model's source column)
        stay as they are. The normalizer is kept.

        :param mix: share of the fresh weights, in (0, 1]; 1 is :meth:`reset_parameters`.
        """
        if isinstance(mix, bool) or not (isinstance(mix, int | float) and 0 < mix <= 1):
            raise ValueError(f"mix must be a number in (0, 1], got {mix!r}")
        kept = [p.detach().clone() for p in self.parameters()]
        self.reset_parameters()
        for fresh, old in zip(self.parameters(), kept, strict=True):
            fresh.mul_(mix).add_(old, alpha=1.0 - mix)

    def _output_layers(self) -> list[EnsembleLinear]:
        # Every product that adds into the output (the normalized delta).
        return [self.layers[-1]]

    @torch.no_grad()
    def refit_normalizer(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        next_obs: torch.Tensor,
        update: str = "refit",
    ) -> None:
        """Update the normalizer from training data (N, dim).

        ``"refit"`` takes the new statistics (PDDM, which re-initializes the weights
        each iteration); ``"preserve"`` takes them and re-expresses the first and last
        layers in the new units, so a warm-started model computes exactly the same
        function of raw inputs as before; ``"freeze"`` keeps the first fit's.
        """
        if update not in NORMALIZER_UPDATES:
            raise ValueError(
                f"normalizer update must be one of {NORMALIZER_UPDATES}, got {update!r}"
            )
        norm = self.normalizer
        fitted = bool((norm.obs_std != 1).any() or (norm.obs_mean != 0).any())
        if update == "freeze" and fitted:
            return
        old = _statistics(norm)
        norm.fit(obs, actions, next_obs)
        if update == "preserve" and fitted:
            self._reexpress_(old, _statistics(norm))

    @torch.no_grad()
    def _reexpress_(self, old: _Statistics, new: _Statistics) -> None:
        """Rewrite the first and output layers so the model computes the same function
        of raw inputs once its normalizer's statistics change from ``old`` to ``new``."""
        old_in_mean, old_in_std, old_delta_mean, old_delta_std = old
        new_in_mean, new_in_std, new_delta_mean, new_delta_std = new
        # x_old = (s1 x_new + m1 - m0) / s0, so W x_old + b = (W s1/s0) x_new + b + W (m1-m0)/s0
        first = self.layers[0]
        shift = ((new_in_mean - old_in_mean) / old_in_std) @ first.weight  # (E, out)
        first.bias += shift.unsqueeze(1)
        first.weight *= (new_in_std / old_in_std)[None, :, None]
        # out_new = (out_old * d0 + m0 - m1) / d1 for every product adding into the output
        scale = old_delta_std / new_delta_std
        for layer in self._output_layers():
            layer.weight *= scale
        last = self.layers[-1]
        last.bias.mul_(scale).add_((old_delta_mean - new_delta_mean) / new_delta_std)

    def _members_input(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
        # (E, *batch, in) or (*batch, in) shared by all members -> (E, B, in)
        if x.ndim >= 3 and x.shape[0] == self.ensemble_size:
            batch = x.shape[1:-1]
            return x.reshape(self.ensemble_size, -1, x.shape[-1]), batch
        batch = x.shape[:-1]
        flat = x.reshape(1, -1, x.shape[-1])
        return flat.expand(self.ensemble_size, -1, -1), batch

    def forward_normalized(self, norm_inputs: torch.Tensor) -> torch.Tensor:
        """Raw network output (normalized delta) for normalized inputs; shape (E, *batch, obs)."""
        h, batch = self._members_input(norm_inputs)
        for layer in self.layers[:-1]:
            h = torch.relu_(layer(h))  # in place: one allocation less per layer
        out = self.layers[-1](h)
        return out.reshape(self.ensemble_size, *batch, self.obs_dim)

    def normalized_delta(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The network's output (normalized state change) for raw inputs, (E, *batch, obs)."""
        return self.forward_normalized(self.normalizer.normalize_inputs(obs, actions))

    def trainable_parameters(self) -> list[nn.Parameter]:
        """The parameters an optimizer should update."""
        return [p for p in self.parameters() if p.requires_grad]

    @torch.no_grad()
    def rollout(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Predicted states of every member along candidate sequences, for planning.

        ``obs`` (B, obs_dim) are the start states, ``actions`` (B, N, H, A) the
        sequences (clipped to [-1, 1]). Returns the states (H + 1, E, B, N, obs_dim),
        the start state first, in the dtype of ``obs``. Same result as calling
        :meth:`forward` step by step, but the normalizations are folded into the
        first and last layers, so a step is one product per layer, written into
        buffers reused across steps. The products run in :attr:`compute_dtype`
        (weights cast once per call); the states never leave float32.
        """
        dtype = self.compute_dtype
        w_in, b_in = _folded_input_layers([self.layers[0]], [self.normalizer],
                                          self.normalizer.obs_mean, dtype)  # fmt: skip
        hidden = [_cast(layer, dtype) for layer in self.layers[1:-1]]
        w_out, b_out = _folded_output_layer(self.layers[-1], self.normalizer, dtype)

        def step(x: torch.Tensor, state: torch.Tensor, out: torch.Tensor, scratch: _Scratch):
            rows = (*x.shape[:-1],)
            buffer = scratch("h0", (*rows, w_in.shape[-1]), dtype, x.device)
            h = _relu_(torch.baddbmm(b_in, x, w_in, out=buffer))
            for k, (weight, bias) in enumerate(hidden, start=1):
                buffer = scratch(f"h{k}", (*rows, weight.shape[-1]), dtype, x.device)
                h = _relu_(torch.baddbmm(bias, h, weight, out=buffer))
            _next_state_into(out, state, b_out, h, w_out, scratch)

        return _roll(self, obs, actions, step)

    def imagine(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """:meth:`rollout` step by step: ``(state, action, next_state)``, each (E, B, N, dim)."""
        states = self.rollout(obs, actions)
        clipped = actions.clamp(-1.0, 1.0)
        for t in range(actions.shape[2]):
            action_t = clipped[:, :, t].unsqueeze(0).expand(self.ensemble_size, -1, -1, -1)
            yield states[t], action_t, states[t + 1]

    @torch.no_grad()
    def imagine_stepwise(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """:meth:`imagine` by plain :meth:`forward` calls (the reference, and any subclass)."""
        e = self.ensemble_size
        batch, n, horizon, _ = actions.shape
        state = obs[None, :, None, :].expand(e, batch, n, self.obs_dim)
        for t in range(horizon):
            action_t = actions[:, :, t].unsqueeze(0).expand(e, -1, -1, -1)
            next_state = self(state, action_t)
            yield state, action_t.clamp(-1.0, 1.0), next_state
            state = next_state

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Predicted next observations of every member, shape (E, *batch, obs_dim).

        ``obs`` and ``actions`` have a common leading batch shape, or a leading
        ensemble axis of size E (each member then sees its own rows, as in planning).
        """
        self._check(obs, actions)
        norm_delta = self.normalized_delta(obs, actions)
        if obs.ndim >= 3 and obs.shape[0] == self.ensemble_size:
            base = obs
        else:
            base = obs.unsqueeze(0)
        return base + self.normalizer.denormalize_delta(norm_delta)

    def loss(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        next_obs: torch.Tensor,
        row_weight: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Eq. 7: MSE between predicted and true normalized state changes, summed over members.

        Inputs of shape (E, B, dim) give each member its own minibatch; inputs of shape
        (B, dim) are shared by all members (PDDM's scheme). ``row_weight`` (the inputs'
        leading shape) makes each member's mean over rows a weighted mean.
        """
        self._check(obs, actions)
        target = self.normalizer.normalize_delta(next_obs - obs)
        pred = self.normalized_delta(obs, actions)
        if target.ndim == pred.ndim - 1:
            target = target.unsqueeze(0)
        if row_weight is None:
            per_member = ((pred.float() - target) ** 2).mean(dim=tuple(range(1, pred.ndim)))
            return per_member.sum()
        per_row = ((pred.float() - target) ** 2).mean(dim=-1)  # (E, B)
        weight = row_weight.expand_as(per_row)
        return ((per_row * weight).sum(dim=1) / weight.sum(dim=1)).sum()

    def multistep_loss(
        self,
        start_obs: torch.Tensor,
        actions: torch.Tensor,
        next_obs: torch.Tensor,
        valid: torch.Tensor,
        row_weight: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Eq. 7 along open-loop predictions of windows of consecutive transitions.

        ``start_obs`` (B, obs) are the windows' true first states, ``actions`` (H, B, A)
        and ``next_obs`` (H, B, obs) their recorded actions and true next states, and
        ``valid`` (H, B) marks the steps inside each window (with a member axis after
        H, shapes (E, B, ...), each member has windows of its own) (one cut short by its
        trajectory's end counts only its own steps; see :func:`transition_windows`).
        Each member rolls its own prediction forward; step t's error is the normalized
        state change it would need from its predicted state to reach the true one, so
        every step weighs the same and with H = 1 this is :meth:`loss`. ``row_weight``
        (the shape of ``valid``) weighs each step's error instead.
        """
        self._check(start_obs, actions[0])
        norm = self.normalizer
        state = start_obs
        total = start_obs.new_zeros(self.ensemble_size)
        if row_weight is not None:
            valid_weight = torch.where(valid, row_weight, 0.0)
        for t in range(actions.shape[0]):
            action = actions[t]
            if state.ndim == 3 and action.ndim == 2:
                action = action.unsqueeze(0).expand(self.ensemble_size, -1, -1)
            pred = self.normalized_delta(state, action).float()
            target = norm.normalize_delta(next_obs[t] - state)
            per_row = ((pred - target) ** 2).mean(dim=-1)  # (E, B)
            # where, not a product: a step past a window's end may hold any value
            masked = torch.where(valid[t], per_row, 0.0)
            if row_weight is not None:
                masked = masked * valid_weight[t]
            total = total + masked.sum(dim=1)
            state = state + norm.denormalize_delta(pred)
        counted = valid if row_weight is None else valid_weight
        # windows of their own per member (E, B rows) count per member
        count = counted.sum(dim=(0, 2)) if counted.ndim == 3 else counted.sum()
        return (total / count).sum()

    def _check(self, obs: torch.Tensor, actions: torch.Tensor) -> None:
        if obs.shape[-1] != self.obs_dim or actions.shape[-1] != self.action_dim:
            raise ValueError(
                f"expected observations (..., {self.obs_dim}) and actions "
                f"(..., {self.action_dim}); got {tuple(obs.shape)} and {tuple(actions.shape)}"
            )
        if obs.shape[:-1] != actions.shape[:-1]:
            raise ValueError(
                f"observations and actions need the same leading shape; got "
                f"{tuple(obs.shape[:-1])} and {tuple(actions.shape[:-1])}"
            )


def successor_index(trajectory: np.ndarray, step: np.ndarray) -> np.ndarray:
    """For each transition the index of the next one in its trajectory, or -1.

    ``trajectory`` and ``step`` (N,) are each transition's trajectory id and its index
    within that trajectory (as in :meth:`TrajectoryReplayBuffer.transitions`), in any
    order; a missing step (a gap) also ends the chain.
    """
    trajectory, step = np.asarray(trajectory), np.asarray(step)
    order = np.lexsort((step, trajectory))
    follows = (trajectory[order][1:] == trajectory[order][:-1]) & (
        step[order][1:] == step[order][:-1] + 1
    )
    successor = np.full(trajectory.shape[0], -1, dtype=np.int64)
    successor[order[:-1][follows]] = order[1:][follows]
    return successor


def transition_windows(
    successor: torch.Tensor, start: torch.Tensor, horizon: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows (horizon, B) of the windows that begin at rows ``start``, and their validity.

    Row t of window b is the t-th successor of ``start[b]``; past its trajectory's end
    the row is 0 and marked invalid.
    """
    rows, valid = [start], [torch.ones_like(start, dtype=torch.bool)]
    for _ in range(horizon - 1):
        nxt = torch.where(valid[-1], successor[rows[-1]], -1)
        valid.append(nxt >= 0)
        rows.append(nxt.clamp(min=0))
    return torch.stack(rows), torch.stack(valid)


def fit_dynamics(
    model: EnsembleDynamics,
    optimizer: torch.optim.Optimizer,
    obs: torch.Tensor,
    actions: torch.Tensor,
    next_obs: torch.Tensor,
    epochs: int,
    batch_size: int,
    rng: np.random.Generator,
    max_steps: int | None = None,
    compute_dtype: torch.dtype = torch.float32,
    noise_to_signal: float = 0.0,
    horizon: int = 1,
    successor: torch.Tensor | None = None,
    member_batches: str = "shared",
    row_weight: torch.Tensor | None = None,
) -> tuple[int, int, list[float]]:
    """PDDM's training loop: per epoch one shuffle, minibatches shared by all members
    (or each member's own, ``member_batches``).

    ``floor(N / batch_size)`` minibatches per epoch (at least one), eq. 7 summed over
    members, one optimizer step each; stops early after ``max_steps`` steps. With
    ``compute_dtype=torch.bfloat16`` the forward and backward matmuls run under
    bfloat16 autocast; the weights, their gradients and the optimizer stay float32.

    With ``noise_to_signal > 0`` (PDDM: 0.01) every minibatch gets fresh Gaussian noise
    of that fraction of each dimension's std (the normalizer's) on the observations,
    the actions and the state changes it is trained to predict.

    With ``horizon > 1`` every minibatch row starts a window of up to ``horizon``
    consecutive transitions (``successor``: :func:`successor_index`) and the loss is
    :meth:`EnsembleDynamics.multistep_loss`, which trains the model on its own
    predictions as planning uses them. The noise then goes on the window's start
    state, its actions and its true next states.

    With ``member_batches="independent"`` each member shuffles the data on its own
    each epoch and trains on its own minibatches (same count and size), so the
    members differ by more than their initial weights.

    ``row_weight`` (N,), positive, weighs each transition's error in the loss (each
    minibatch's mean becomes a weighted mean; a window's steps carry their own rows'
    weights); None weighs all alike.

    :return: gradient steps taken, epochs begun, and the last epoch's per-member losses.
    """
    if member_batches not in MEMBER_BATCHES:
        raise ValueError(f"member_batches must be one of {MEMBER_BATCHES}, got {member_batches!r}")
    if not math.isfinite(noise_to_signal) or noise_to_signal < 0:
        raise ValueError(f"noise_to_signal must be a finite number >= 0, got {noise_to_signal}")
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be a whole number >= 1, got {horizon}")
    if horizon > 1 and (successor is None or successor.shape != obs.shape[:1]):
        raise ValueError(
            f"horizon {horizon} needs successor, one index per transition ({obs.shape[0]}), "
            f"got {None if successor is None else tuple(successor.shape)}"
        )
    if row_weight is not None and (
        row_weight.shape != obs.shape[:1]
        or not bool(torch.isfinite(row_weight).all())
        or bool((row_weight <= 0).any())
    ):
        raise ValueError(f"row_weight must hold one finite weight > 0 per transition "
                         f"({obs.shape[0]}), got shape {tuple(row_weight.shape)}")  # fmt: skip
    size = obs.shape[0]
    norm = model.normalizer
    noise_gen = torch.Generator(device=obs.device)
    if noise_to_signal > 0:  # drawn only then, so noise-free training shuffles as before
        noise_gen.manual_seed(int(rng.integers(2**63 - 1)))

    def noisy(x: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        noise = torch.randn(x.shape, generator=noise_gen, device=x.device, dtype=x.dtype)
        return x + noise_to_signal * std * noise

    batch = min(batch_size, size)
    n_batches = max(1, size // batch)
    model.train(True)
    autocast = torch.autocast(
        obs.device.type, dtype=torch.bfloat16, enabled=compute_dtype == torch.bfloat16
    )
    steps, epochs_done, epoch_losses = 0, 0, []
    for _ in range(epochs):
        if member_batches == "shared":
            order = torch.as_tensor(rng.permutation(size), device=obs.device)
        else:
            rows = np.tile(np.arange(size), (model.ensemble_size, 1))
            order = torch.as_tensor(rng.permuted(rows, axis=1), device=obs.device)
        epoch_losses = []
        epochs_done += 1
        for b in range(n_batches):
            idx = order[..., b * batch : (b + 1) * batch]  # (B,) or (E, B)
            if horizon > 1:
                with autocast:
                    loss = _window_loss(model, obs, actions, next_obs, successor, idx,
                                        horizon, noise_to_signal, noisy, row_weight)  # fmt: skip
            else:
                batch_obs, batch_act, batch_next = obs[idx], actions[idx], next_obs[idx]
                if noise_to_signal > 0:
                    delta = noisy(batch_next - batch_obs, norm.delta_std)
                    batch_obs = noisy(batch_obs, norm.obs_std)
                    batch_act = noisy(batch_act, norm.action_std)
                    batch_next = batch_obs + delta
                batch_weight = None if row_weight is None else row_weight[idx]
                with autocast:
                    loss = model.loss(batch_obs, batch_act, batch_next, batch_weight)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            epoch_losses.append(loss.item() / model.ensemble_size)
            steps += 1
            if max_steps is not None and steps >= max_steps:
                model.train(False)
                return steps, epochs_done, epoch_losses
    model.train(False)
    return steps, epochs_done, epoch_losses


def _window_loss(
    model: EnsembleDynamics,
    obs: torch.Tensor,
    actions: torch.Tensor,
    next_obs: torch.Tensor,
    successor: torch.Tensor,
    start: torch.Tensor,
    horizon: int,
    noise_to_signal: float,
    noisy: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    row_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """The multi-step loss of the windows beginning at rows ``start``.

    The training noise shifts each window as a whole (the start state's noise carries
    into every true state after it) and perturbs each step's state change, so its
    first step gets exactly the one-step loss's noise.
    """
    rows, valid = transition_windows(successor, start, horizon)
    start_obs, window_actions, window_next = obs[start], actions[rows], next_obs[rows]
    if noise_to_signal > 0:
        norm = model.normalizer
        true_states = torch.cat([start_obs.unsqueeze(0), window_next])
        deltas = noisy(true_states[1:] - true_states[:-1], norm.delta_std)
        start_obs = noisy(start_obs, norm.obs_std)
        window_next = start_obs + deltas.cumsum(dim=0)
        window_actions = noisy(window_actions, norm.action_std)
    window_weight = None if row_weight is None else row_weight[rows]
    return model.multistep_loss(start_obs, window_actions, window_next, valid, window_weight)


#: Transfer variants of Table I: how a target model is built from a source ensemble.
TRANSFER_METHODS = ("ptl", "pnn", "pnn_v1", "finetune", "scratch")
PROGRESSIVE_METHODS = ("ptl", "pnn", "pnn_v1")


class ProgressiveDynamics(EnsembleDynamics):
    """A progressive ensemble: a frozen source column, a new target column, lateral links.

    The target column has the shape of the source ensemble, is randomly initialized
    and predicts in the target statistics (``self.normalizer``); the source column
    (``self.source``, an :class:`EnsembleDynamics` with its own normalizer) is frozen
    and sees the inputs normalized with the source statistics. Target member j is
    linked to source member j. With ``h^0`` the normalized input, ``h^k`` the
    post-ReLU output of hidden layer k and ``L`` the number of hidden layers:

    - ``"ptl"`` (paper eq. 5): into each hidden layer k = 1..L of the target,
      ``h_T^k = ReLU(W_T^k h_T^(k-1) + b_T^k + W_lc^k ReLU(alpha^k h_S^k))``,
      from the source's layer of the same depth; no lateral into the output.
    - ``"pnn"`` (Rusu et al. 2016): adapters carry the source's layer k-1 output into
      target layer k, for k = 2..L+1 (the output layer included):
      ``+ U^k ReLU(V^k alpha^k h_S^(k-1))``, V^k a square layer with bias.
    - ``"pnn_v1"`` (Rusu et al. 2017): plain linear laterals from the source's layer
      k-1 into target layer k, k = 2..L+1: ``+ U^k h_S^(k-1)``.

    The alphas are learnable scalars, one per lateral link, drawn from U(0, 1) at
    initialization. Lateral weights have no bias (the target layer has one).

    :param source: the trained source ensemble; it is copied and frozen.
    :param method: ``"ptl"``, ``"pnn"`` or ``"pnn_v1"``.
    """

    def __init__(
        self, source: EnsembleDynamics, method: str = "ptl", weight_init: str | None = None
    ) -> None:
        if method not in PROGRESSIVE_METHODS:
            raise ValueError(f"method must be one of {PROGRESSIVE_METHODS}, got {method!r}")
        weight_init = source.weight_init if weight_init is None else weight_init
        super().__init__(
            source.obs_dim, source.action_dim, source.ensemble_size, source.net_arch, weight_init
        )
        self.method = method
        self.source = copy.deepcopy(source)
        self.source.requires_grad_(False)
        e, widths = self.ensemble_size, self.net_arch
        if method == "ptl":
            # target layer k (0-based) gets source hidden k, k < L
            self.lateral_into = list(range(len(widths)))
            self.lateral_from = list(range(len(widths)))
        else:
            # target layer k gets source hidden k-1, k = 1..L (the last is the output layer)
            self.lateral_into = list(range(1, len(widths) + 1))
            self.lateral_from = list(range(len(widths)))
        out_sizes = [*widths, self.obs_dim]
        self.laterals = nn.ModuleList(
            EnsembleLinear(e, widths[src], out_sizes[dst], bias=False)
            for src, dst in zip(self.lateral_from, self.lateral_into, strict=True)
        )
        if method == "pnn":
            self.adapters = nn.ModuleList(
                EnsembleLinear(e, widths[src], widths[src]) for src in self.lateral_from
            )
        if method in ("ptl", "pnn"):
            self.alphas = nn.Parameter(torch.rand(len(self.laterals)))
        if weight_init != "torch":
            for module in (*self.laterals, *getattr(self, "adapters", ())):
                module.reset_parameters(weight_init)

    @torch.no_grad()
    def rollout(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """:meth:`EnsembleDynamics.rollout` for the progressive model (same result as stepwise).

        Per step: one product gives the first layers of both columns (normalizers
        folded in); each source hidden layer then feeds one product that yields both
        the next source layer and the lateral link it drives; the target column
        adds the links. ``"ptl"``'s ``W_lc ReLU(alpha h_S)`` is ``relu(alpha) W_lc h_S``
        since ``h_S >= 0``, so its links are plain products. Products in
        :attr:`compute_dtype`, states in float32.
        """
        dtype, widths = self.compute_dtype, self.net_arch
        depth = len(widths)
        w_first, b_first = _folded_input_layers(
            [self.source.layers[0], self.layers[0]],
            [self.source.normalizer, self.normalizer],
            self.normalizer.obs_mean,
            dtype,
        )
        source_products = self._source_products(dtype)
        target_hidden = [_cast(layer, dtype) for layer in self.layers[1:-1]]
        w_out, b_out = _folded_output_layer(self.layers[-1], self.normalizer, dtype)

        def step(x: torch.Tensor, state: torch.Tensor, out: torch.Tensor, scratch: _Scratch):
            rows, device = (*x.shape[:-1],), x.device
            buffer = scratch("z", (*rows, w_first.shape[-1]), dtype, device)
            z = torch.baddbmm(b_first, x, w_first, out=buffer)
            h_source, pre = _relu_(z[..., : widths[0]]), z[..., widths[0] :]
            links, h = {}, pre
            for j, (weight, bias, n_next, into, tail) in enumerate(source_products):
                buffer = scratch(f"s{j}", (*rows, weight.shape[-1]), dtype, device)
                if bias is None:
                    product = torch.bmm(h_source, weight, out=buffer)
                else:
                    product = torch.baddbmm(bias, h_source, weight, out=buffer)
                if into is not None:
                    link = product[..., n_next:]
                    if tail is not None:
                        link = torch.bmm(_relu_(link), tail,
                                         out=scratch(f"t{j}", (*rows, tail.shape[-1]), dtype,
                                                     device))  # fmt: skip
                    links[into] = link
                h_source = _relu_(product[..., :n_next])
            for k in range(depth):
                if k > 0:
                    weight, bias = target_hidden[k - 1]
                    buffer = scratch(f"h{k}", (*rows, weight.shape[-1]), dtype, device)
                    pre = torch.baddbmm(bias, h, weight, out=buffer)
                h = _relu_(pre.add_(links[k]) if k in links else pre)
            _next_state_into(out, state, b_out, h, w_out, scratch)
            if depth in links:
                out.add_(links[depth])

        return _roll(self, obs, actions, step)

    def _source_products(self, dtype: torch.dtype) -> list[tuple]:
        """Per source hidden layer: the fused product of the next source layer and its link.

        Each entry is ``(weight, bias or None, width of the next source layer (0 if none),
        target layer the link feeds (or None), the link's second product (pnn) or None)``.
        A link into the output layer is scaled by the delta std, as the folded output is.
        """
        depth, e = len(self.net_arch), self.ensemble_size
        last_needed = max(self.lateral_from)
        products = []
        for j in range(last_needed + 1):
            weights, biases, tail, into = [], [], None, None
            n_next = 0
            if j < last_needed:
                layer = self.source.layers[j + 1]
                weights.append(layer.weight)
                biases.append(layer.bias)
                n_next = layer.weight.shape[-1]
            if j in self.lateral_from:
                i = self.lateral_from.index(j)
                into = self.lateral_into[i]
                out_scale = self.normalizer.delta_std if into == depth else 1.0
                if self.method == "ptl":
                    weights.append(torch.relu(self.alphas[i]) * self.laterals[i].weight)
                    biases.append(None)
                elif self.method == "pnn":
                    adapter = self.adapters[i]
                    weights.append(self.alphas[i] * adapter.weight)
                    biases.append(adapter.bias)
                    tail = (self.laterals[i].weight * out_scale).to(dtype)
                else:
                    weights.append(self.laterals[i].weight * out_scale)
                    biases.append(None)
            if all(b is None for b in biases):
                bias = None
            else:
                bias = torch.cat(
                    [w.new_zeros(e, 1, w.shape[-1]) if b is None else b
                     for w, b in zip(weights, biases, strict=True)], dim=-1,
                ).to(dtype)  # fmt: skip
            products.append((torch.cat(weights, dim=-1).to(dtype), bias, n_next, into, tail))
        return products

    def reset_parameters(self) -> None:
        """Re-initialize the target column, the laterals and the alphas (not the source)."""
        super().reset_parameters()
        for module in (*self.laterals, *getattr(self, "adapters", ())):
            module.reset_parameters(self.weight_init)
        if hasattr(self, "alphas"):
            with torch.no_grad():
                self.alphas.uniform_(0.0, 1.0)

    def _output_layers(self) -> list[EnsembleLinear]:
        last = len(self.layers) - 1
        links = zip(self.laterals, self.lateral_into, strict=True)
        return [self.layers[-1], *(lateral for lateral, k in links if k == last)]

    @torch.no_grad()
    def _source_hidden(self, obs: torch.Tensor, actions: torch.Tensor) -> list[torch.Tensor]:
        x = self.source.normalizer.normalize_inputs(obs, actions)
        h, _ = self.source._members_input(x)
        hidden = []
        for layer in self.source.layers[:-1]:
            h = torch.relu(layer(h))
            hidden.append(h)
        return hidden

    def _lateral(self, i: int, h_source: torch.Tensor) -> torch.Tensor:
        if self.method == "ptl":
            return self.laterals[i](torch.relu(self.alphas[i] * h_source))
        if self.method == "pnn":
            return self.laterals[i](torch.relu(self.adapters[i](self.alphas[i] * h_source)))
        return self.laterals[i](h_source)

    def normalized_delta(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The target column's output (normalized state change), fed by the frozen source's
        hidden layers through the laterals, (E, *batch, obs)."""
        source_hidden = self._source_hidden(obs, actions)
        h, batch = self._members_input(self.normalizer.normalize_inputs(obs, actions))
        incoming = dict(zip(self.lateral_into, range(len(self.laterals)), strict=True))
        last = len(self.layers) - 1
        for k, layer in enumerate(self.layers):
            z = layer(h)
            if k in incoming:
                i = incoming[k]
                z = z + self._lateral(i, source_hidden[self.lateral_from[i]])
            h = z if k == last else torch.relu(z)
        return h.reshape(self.ensemble_size, *batch, self.obs_dim)


@torch.no_grad()
def pool_ensembles(models: Sequence[EnsembleDynamics]) -> EnsembleDynamics:
    """One ensemble of all the members of ``models``, each computing what it computed.

    The models may have been trained on different data, so each has its own
    normalizer; the pooled model keeps the first's, and every other model's members
    get it folded into their first and last layers (the algebra of
    :meth:`EnsembleDynamics.refit_normalizer`'s ``"preserve"``), so member ``k`` of the
    result maps raw ``(s, a)`` to the same next state as the member it came from, up to
    float rounding. Members of independent runs disagree where their data differ, which
    is what a planner's risk aversion over the members measures.

    :param models: two or more plain (not progressive) ensembles with the same
        observation and action sizes, hidden layers and weight initialization.
    :return: a new model with ``sum(m.ensemble_size for m in models)`` members, in the
        first model's compute dtype; the inputs are unchanged.
    """
    models = list(models)
    if len(models) < 2:
        raise ValueError(f"pool_ensembles needs at least two models, got {len(models)}")
    first = models[0]
    for k, model in enumerate(models):
        if type(model) is not EnsembleDynamics:
            raise ValueError(
                f"pool_ensembles pools plain ensembles only; model {k} is a "
                f"{type(model).__name__} (a progressive model's source column is shared "
                f"by its members and cannot be split among them)"
            )
        layout = (model.obs_dim, model.action_dim, model.net_arch, model.weight_init)
        expected = (first.obs_dim, first.action_dim, first.net_arch, first.weight_init)
        if layout != expected:
            raise ValueError(
                f"model {k} has (obs_dim, action_dim, net_arch, weight_init) = {layout}, "
                f"model 0 has {expected}: only models of one layout can be pooled"
            )
    # each model re-expressed in the first's normalizer units, then the members stacked
    target = _statistics(first.normalizer)
    renormalized = []
    for model in models[1:]:
        clone = copy.deepcopy(model)
        clone._reexpress_(_statistics(model.normalizer), target)
        renormalized.append(clone)
    size = sum(model.ensemble_size for model in models)
    pooled = EnsembleDynamics(first.obs_dim, first.action_dim, size, first.net_arch,
                              first.weight_init)  # fmt: skip
    pooled.normalizer.load_state_dict(first.normalizer.state_dict())
    pooled.compute_dtype = first.compute_dtype
    for i, layer in enumerate(pooled.layers):
        layer.weight.copy_(torch.cat([m.layers[i].weight for m in [first, *renormalized]]))
        layer.bias.copy_(torch.cat([m.layers[i].bias for m in [first, *renormalized]]))
    return pooled


def make_dynamics(
    method: str,
    obs_dim: int,
    action_dim: int,
    ensemble_size: int = 3,
    net_arch: Sequence[int] = (250, 250),
    weight_init: str = "torch",
) -> EnsembleDynamics:
    """An untrained model of a transfer variant (its source column, if any, random too).

    Loading a state dict then fills in every weight, source column included.
    """
    if method not in TRANSFER_METHODS:
        raise ValueError(f"unknown transfer method {method!r}; choose one of {TRANSFER_METHODS}")
    plain = EnsembleDynamics(obs_dim, action_dim, ensemble_size, net_arch, weight_init)
    if method in PROGRESSIVE_METHODS:
        return ProgressiveDynamics(plain, method)
    return plain
