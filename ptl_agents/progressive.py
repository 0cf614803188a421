"""The progressive ensemble (paper eq. 5; PNN): a frozen source column, a new target
column and lateral links, and the models of the transfer variants of Table I."""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import nn

from ptl_agents.layers import (
    EnsembleLinear,
    _cast,
    _folded_input_layers,
    _folded_output_layer,
    _next_state_into,
    _relu_,
    _roll,
    _Scratch,
    _statistics,
)
from ptl_agents.models import EnsembleDynamics, pool_ensembles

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
        # The alphas multiply the product instead of its input, which is the same map
        # (ReLU(a h_S) = ReLU(a) h_S for h_S >= 0; V (a h_S) = a (V h_S)): a's gradient is
        # then a sum over the product, and autograd needs no product with the lateral's
        # transpose, one of the three products a lateral costs a training step.
        if self.method == "ptl":
            return torch.relu(self.alphas[i]) * self.laterals[i](h_source)
        if self.method == "pnn":
            adapter = self.adapters[i]
            scaled = self.alphas[i] * torch.bmm(h_source, adapter.weight) + adapter.bias
            return self.laterals[i](torch.relu(scaled))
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
def pool_progressive(models: Sequence[ProgressiveDynamics]) -> ProgressiveDynamics:
    """One progressive model of all the target members of ``models`` (see
    :func:`~ptl_agents.models.pool_ensembles`, which calls this for progressive models).

    Member ``k`` of the result is member ``j`` of model ``r``, linked to a copy of
    model ``r``'s source member ``j``; the target columns are re-expressed in the first
    model's target normalizer, the source columns in the first source's, and each
    model's alphas are folded into its laterals (``ReLU(a) W`` for ``"ptl"``, ``a V``
    for ``"pnn"``'s adapters), so every member computes what it computed, up to float
    rounding. The pooled alphas are 1: further training starts from the folded links.
    """
    models = list(models)
    first = models[0]
    for k, model in enumerate(models):
        layout = (model.method, model.obs_dim, model.action_dim, model.net_arch,
                  model.weight_init)  # fmt: skip
        expected = (first.method, first.obs_dim, first.action_dim, first.net_arch,
                    first.weight_init)  # fmt: skip
        if layout != expected:
            raise ValueError(
                f"model {k} has (method, obs_dim, action_dim, net_arch, weight_init) = "
                f"{layout}, model 0 has {expected}: only progressive models of one method "
                f"and layout can be pooled"
            )
    source = pool_ensembles([model.source for model in models])
    source.compute_dtype = first.source.compute_dtype
    pooled = ProgressiveDynamics(source, first.method, first.weight_init)
    pooled.normalizer.load_state_dict(first.normalizer.state_dict())
    pooled.compute_dtype = first.compute_dtype
    target = _statistics(first.normalizer)
    folded = []
    for model in models:
        clone = copy.deepcopy(model)
        clone._reexpress_(_statistics(model.normalizer), target)
        for i in range(len(clone.laterals)):
            if clone.method == "ptl":
                clone.laterals[i].weight.mul_(torch.relu(clone.alphas[i]))
            elif clone.method == "pnn":
                clone.adapters[i].weight.mul_(clone.alphas[i])
        folded.append(clone)
    stacks = [(pooled.layers, [m.layers for m in folded]),
              (pooled.laterals, [m.laterals for m in folded])]  # fmt: skip
    if first.method == "pnn":
        stacks.append((pooled.adapters, [m.adapters for m in folded]))
    for modules, per_model in stacks:
        for i, module in enumerate(modules):
            module.weight.copy_(torch.cat([each[i].weight for each in per_model]))
            if module.bias is not None:
                module.bias.copy_(torch.cat([each[i].bias for each in per_model]))
    if hasattr(pooled, "alphas"):
        pooled.alphas.fill_(1.0)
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
