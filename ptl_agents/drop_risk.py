"""A learned drop-risk classifier: warns the planner before the predicted balls fall.

A dynamics model trained on early data foresees few drops more than a step or two
ahead (on Baoding, 59 % one step ahead, 5-11 % three to seven steps ahead), so
MPPI keeps choosing actions whose drop it cannot see yet. This classifier learns,
from the real drops in the replay buffer, the probability that a rollout ends in
a drop within the next ``lookahead`` steps of a state. The planner adds
``-weight * penalty * p(drop soon)`` for every predicted state it scores
(:func:`ptl_agents.planners.rollout_returns`'s ``state_penalty``).

Labels: a step of a trajectory that terminated (a drop, not a time limit) within
``lookahead`` steps after it is positive, every other step negative. The loss is
class-balanced (positives weighted by negatives / positives), as drops are rare
in good data and common in early data.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

_MIN_STD = 1e-6


def steps_to_drop(done: np.ndarray, trajectory: np.ndarray) -> np.ndarray:
    """Per step, how many steps after it its trajectory terminates (0: the terminating
    step itself); -1 in trajectories that did not terminate.

    :param done: per step, 1 where the step terminated the episode (not truncation).
    :param trajectory: per step, its trajectory id; steps of one trajectory in time order.
    """
    done = np.asarray(done).astype(bool).ravel()
    trajectory = np.asarray(trajectory).ravel()
    order = np.argsort(trajectory, kind="stable")  # groups trajectories, keeps time order
    ids = trajectory[order]
    ends = np.r_[np.flatnonzero(ids[1:] != ids[:-1]), ids.size - 1]  # last step of each
    end_of = np.repeat(ends, np.diff(np.r_[-1, ends]))  # each sorted step's group end
    sorted_left = np.where(done[order][end_of], end_of - np.arange(ids.size), -1)
    steps_left = np.empty_like(sorted_left)
    steps_left[order] = sorted_left
    return steps_left


def drop_labels(done: np.ndarray, trajectory: np.ndarray, lookahead: int) -> np.ndarray:
    """1 where the step's trajectory terminates within ``lookahead`` steps (this one included).

    :param done: per step, 1 where the step terminated the episode (not truncation).
    :param trajectory: per step, its trajectory id; steps of one trajectory in time order.
    """
    if lookahead < 1:
        raise ValueError(f"lookahead must be >= 1, got {lookahead}")
    steps_left = steps_to_drop(done, trajectory)
    return ((steps_left >= 0) & (steps_left < lookahead)).astype(np.float32)


def check_lookahead(value: object) -> int:
    """``value`` as a lookahead (a whole number of steps >= 1), else a ValueError."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer)):
        raise ValueError(f"lookahead must be a whole number >= 1, got {value!r}")
    if not np.isfinite(value) or int(value) != value or value < 1:
        raise ValueError(f"lookahead must be a whole number >= 1, got {value!r}")
    return int(value)


class DropRiskClassifier(nn.Module):
    """``p(drop within lookahead steps | state)``: a small MLP on the normalized state.

    :param obs_dim: observation size.
    :param hidden: hidden layer sizes.
    :param lookahead: steps ahead a drop counts as "soon".
    """

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (64, 64), lookahead: int = 5):
        super().__init__()
        if lookahead < 1:
            raise ValueError(f"lookahead must be >= 1, got {lookahead}")
        self.lookahead = int(lookahead)
        sizes = [obs_dim, *hidden, 1]
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            layers += [nn.Linear(a, b), nn.ReLU()]
        self.net = nn.Sequential(*layers[:-1])
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        """Logits of shape ``obs.shape[:-1]``."""
        x = (obs - self.obs_mean) / self.obs_std
        return self.net(x.to(self.obs_mean.dtype)).squeeze(-1)

    @torch.no_grad()
    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Probabilities of a drop soon, shape ``obs.shape[:-1]``."""
        return torch.sigmoid(self.logits(obs))

    def fit(
        self,
        obs: torch.Tensor,
        labels: torch.Tensor,
        optimizer: torch.optim.Optimizer,
        steps: int,
        batch_size: int,
        rng: np.random.Generator,
    ) -> float:
        """``steps`` class-balanced minibatch steps; returns the last minibatch's loss.

        The input statistics are refitted first (the classifier is small and cheap to
        re-learn, so a shift of its inputs is absorbed by the steps that follow).
        """
        with torch.no_grad():
            self.obs_mean.copy_(obs.mean(0))
            self.obs_std.copy_(obs.std(0).clamp_min(_MIN_STD))
        positives = float(labels.sum())
        negatives = float(labels.numel()) - positives
        if positives == 0 or negatives == 0:
            return float("nan")  # nothing to tell apart yet
        loss_fn = nn.BCEWithLogitsLoss(pos_weight=torch.tensor(negatives / positives))
        size, batch = obs.shape[0], min(batch_size, obs.shape[0])
        loss = torch.zeros(())
        for _ in range(steps):
            idx = torch.as_tensor(rng.integers(0, size, batch), device=obs.device)
            loss = loss_fn(self.logits(obs[idx]), labels[idx])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        return float(loss.detach())
