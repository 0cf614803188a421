"""Dynamics models: a normalizer and an ensemble of MLPs evaluated as one batched computation.

As PDDM (Nagabandi et al. 2019), each member predicts the normalized state change
``(s' - s - mean_delta) / std_delta`` from the normalized ``(s, a)``; actions are
clipped to [-1, 1] at the input; the loss is the MSE of eq. 7 of the PTL paper.
The E members' weights are stacked, so a forward pass over all members is a few
``baddbmm`` calls with no Python loop over members or samples.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Sequence

import torch
from torch import nn

from ptl_agents.layers import (
    WEIGHT_INITS,
    EnsembleLinear,
    Normalizer,
    _cast,
    _folded_input_layers,
    _folded_output_layer,
    _next_state_into,
    _relu_,
    _roll,
    _Scratch,
    _Statistics,
    _statistics,
)

#: What :meth:`EnsembleDynamics.refit_normalizer` does with the statistics.
NORMALIZER_UPDATES = ("refit", "preserve", "freeze")
#: How :func:`fit_dynamics` deals minibatches to the members: one for all (PDDM) or
#: one shuffle per member (PETS-like: the members see the data in different orders).
MEMBER_BATCHES = ("shared", "independent")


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

    Progressive models (:class:`~ptl_agents.progressive.ProgressiveDynamics`, all of one
    method) pool too: target member ``k`` of the result keeps its own source member,
    so the source columns are pooled alongside (one source's members repeated when
    every target came from that source), and each model's alphas are folded into its
    laterals (the pooled alphas are 1), as one scalar per link cannot hold two runs'.

    :param models: two or more ensembles, all plain or all progressive of one method,
        with the same observation and action sizes, hidden layers and weight
        initialization.
    :return: a new model with ``sum(m.ensemble_size for m in models)`` members, in the
        first model's compute dtype; the inputs are unchanged.
    """
    models = list(models)
    if len(models) < 2:
        raise ValueError(f"pool_ensembles needs at least two models, got {len(models)}")
    first = models[0]
    kinds = {type(model).__name__ for model in models}
    if type(first) is not EnsembleDynamics and kinds == {type(first).__name__}:
        from ptl_agents.progressive import pool_progressive  # it builds on this module

        return pool_progressive(models)
    for k, model in enumerate(models):
        if type(model) is not EnsembleDynamics:
            raise ValueError(
                f"pool_ensembles pools models of one kind; model {k} is a "
                f"{type(model).__name__}, model 0 a {type(first).__name__}"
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


@torch.no_grad()
def ensemble_members(model: EnsembleDynamics, members: Sequence[int]) -> EnsembleDynamics:
    """A new ensemble of ``model``'s members ``members``, in that order, each computing
    exactly what it computed (the normalizer is shared by all members, so it is kept).

    The inverse of pooling for the first run of a pooled agent: members ``0..E-1`` of
    :func:`pool_ensembles`'s result are the first model's, bit for bit.

    :param model: a plain ensemble (a progressive target's members are tied to its
        source columns and are not split).
    :param members: distinct member indices in ``[0, model.ensemble_size)``.
    :raises ValueError: a progressive model, no members, a repeated or out-of-range index.
    """
    if type(model) is not EnsembleDynamics:
        raise ValueError(
            f"members can be taken from a plain ensemble only, not a {type(model).__name__}"
        )
    chosen = [int(k) for k in members]
    size = model.ensemble_size
    if not chosen or len(set(chosen)) != len(chosen) or not all(0 <= k < size for k in chosen):
        raise ValueError(
            f"members must be distinct indices in 0..{size - 1} of this {size}-member "
            f"ensemble, got {list(members)}"
        )
    picked = EnsembleDynamics(model.obs_dim, model.action_dim, len(chosen), model.net_arch,
                              model.weight_init)  # fmt: skip
    picked.normalizer.load_state_dict(model.normalizer.state_dict())
    picked.compute_dtype = model.compute_dtype
    index = torch.tensor(chosen, device=model.layers[0].weight.device)
    for mine, theirs in zip(picked.layers, model.layers, strict=True):
        mine.weight.copy_(theirs.weight.index_select(0, index))
        mine.bias.copy_(theirs.bias.index_select(0, index))
    return picked.to(model.layers[0].weight.device)
