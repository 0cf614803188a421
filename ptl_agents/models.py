"""Dynamics models: a normalizer and an ensemble of MLPs evaluated as one batched computation.

As PDDM (Nagabandi et al. 2019), each member predicts the normalized state change
``(s' - s - mean_delta) / std_delta`` from the normalized ``(s, a)``; actions are
clipped to [-1, 1] at the input; the loss is the MSE of eq. 7 of the PTL paper.
The E members' weights are stacked, so a forward pass over all members is a few
``baddbmm`` calls with no Python loop over members or samples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

# Adam's moment estimates decay into denormal floats, which slowed training and
# planning 20-30x at random moments on these CPUs; flushing them changes no result.
torch.set_flush_denormal(True)

_MIN_STD = 1e-6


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
    """

    def __init__(self, ensemble_size: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(ensemble_size, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(ensemble_size, 1, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """PyTorch's default ``nn.Linear`` initialization, member by member."""
        bound = 1.0 / math.sqrt(self.weight.shape[1])
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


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
    ) -> None:
        super().__init__()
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
        self.normalizer = Normalizer(self.obs_dim, self.action_dim)

    def reset_parameters(self) -> None:
        """Re-initialize every member's weights (the normalizer is kept)."""
        for layer in self.layers:
            layer.reset_parameters()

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

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Predicted next observations of every member, shape (E, *batch, obs_dim).

        ``obs`` and ``actions`` have a common leading batch shape, or a leading
        ensemble axis of size E (each member then sees its own rows, as in planning).
        """
        self._check(obs, actions)
        norm_delta = self.forward_normalized(self.normalizer.normalize_inputs(obs, actions))
        if obs.ndim >= 3 and obs.shape[0] == self.ensemble_size:
            base = obs
        else:
            base = obs.unsqueeze(0)
        return base + self.normalizer.denormalize_delta(norm_delta)

    def loss(
        self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor
    ) -> torch.Tensor:
        """Eq. 7: MSE between predicted and true normalized state changes, summed over members.

        Inputs of shape (E, B, dim) give each member its own minibatch (PDDM's scheme);
        inputs of shape (B, dim) are shared.
        """
        self._check(obs, actions)
        target = self.normalizer.normalize_delta(next_obs - obs)
        pred = self.forward_normalized(self.normalizer.normalize_inputs(obs, actions))
        if target.ndim == pred.ndim - 1:
            target = target.unsqueeze(0)
        per_member = ((pred - target) ** 2).mean(dim=tuple(range(1, pred.ndim)))
        return per_member.sum()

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
