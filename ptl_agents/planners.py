"""Sampling-based model-predictive planners, batched over (envs, samples, ensemble members).

All planners share one interface: given the current observations of B envs and
each env's warm-start mean action sequence (B, H, A), they return the action to
execute now and the new mean. Candidate sequences are scored by
:func:`rollout_returns`, which rolls every candidate through every ensemble
member with the task's batched ``reward_fn``. The only Python loop is over the H
horizon steps, which depend on each other.

Randomness comes from a ``torch.Generator`` owned by the planner; its state is
part of the planner's ``state_dict`` (so it is saved with the agent).
``deterministic=True`` draws the noise of that call from a second generator
reset to a fixed seed, so the same observation and mean give the same action;
``deterministic_episode`` picks one of a family of such fixed seeds (evaluation
uses one per episode, so deterministic episodes from the same start differ).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

#: ``reward_fn(obs, action, next_obs)`` returning ``reward`` or ``(reward, terminated)``.
RewardFn = Callable[[Any, Any, Any], Any]
#: ``dynamics(obs, actions)`` with a leading ensemble axis: (E, ..., obs) -> (E, ..., obs).
DynamicsFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
#: ``correct(trajectory) -> trajectory`` on predicted states (H + 1, E, B, N, obs_dim).
StateCorrection = Callable[[torch.Tensor], torch.Tensor]
#: ``penalty(states (H, E, B, N, obs_dim)) -> (H, E, B, N)``, added to the rewards.
StatePenalty = Callable[[torch.Tensor], torch.Tensor]

_DETERMINISTIC_OFFSET = 0x5EED
_EPISODE_STRIDE = 7919  # a prime: the fixed seeds of evaluation episodes never coincide


def split_reward(output: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """``(reward, terminated)`` from a reward_fn's output (terminated False if not given)."""
    if isinstance(output, tuple):
        reward, terminated = output
        terminated = torch.as_tensor(terminated, device=reward.device).to(torch.bool)
        return reward, terminated.expand_as(reward)
    return output, torch.zeros_like(output, dtype=torch.bool)


@torch.no_grad()
def rollout_returns(
    dynamics: DynamicsFn,
    reward_fn: RewardFn,
    obs: torch.Tensor,
    actions: torch.Tensor,
    ensemble_size: int,
    termination_penalty: float | None = None,
    correct_states: StateCorrection | None = None,
    risk_aversion: float = 0.0,
    state_penalty: StatePenalty | None = None,
) -> torch.Tensor:
    """Predicted return of every candidate sequence, averaged over ensemble members.

    :param dynamics: the ensemble model, called with a leading ensemble axis (its
        ``rollout`` fast path is used where it has one).
    :param reward_fn: the task's batched reward; see :data:`RewardFn`.
    :param obs: current observations, shape (B, obs_dim).
    :param actions: candidate sequences in [-1, 1], shape (B, N, H, A).
    :param ensemble_size: number of members E.
    :param termination_penalty: as PDDM, from the first predicted termination on a
        candidate gets ``-termination_penalty`` at every remaining step. ``None``
        repeats the reward of the step that terminated instead.
    :param correct_states: replaces what the task knows exactly in the predicted
        states before they are scored (e.g. Baoding's future targets); called on the
        trajectory (H + 1, E, B, N, obs_dim) whose first state is the real one.
    :param risk_aversion: k in ``mean - k * std`` over the members' returns; 0 is the
        paper's mean, k > 0 prefers candidates the members agree on.
    :param state_penalty: a penalty (<= 0) per predicted state (H, E, B, N) added to
        each step's reward, e.g. the learned drop risk (:mod:`ptl_agents.drop_risk`).
    :return: returns of shape (B, N).
    """
    # One reward call over the whole horizon, (H, E, B, N, dim): a few larger ops
    # instead of the same ops on each step's small slab.
    if hasattr(dynamics, "rollout"):
        trajectory = dynamics.rollout(obs, actions)
        if correct_states is not None:
            trajectory = correct_states(trajectory)
        states, next_states = trajectory[:-1], trajectory[1:]
        step_actions = actions.clamp(-1.0, 1.0).permute(2, 0, 1, 3).unsqueeze(1)
        step_actions = step_actions.expand(-1, ensemble_size, -1, -1, -1)
    else:
        steps = _imagine(dynamics, obs, actions, ensemble_size)
        states, step_actions, next_states = (torch.stack(x) for x in zip(*steps, strict=True))
        if correct_states is not None:
            trajectory = correct_states(torch.cat([states[:1], next_states]))
            states, next_states = trajectory[:-1], trajectory[1:]
    reward, terminated = split_reward(reward_fn(states, step_actions, next_states))
    if state_penalty is not None:
        reward = reward + state_penalty(next_states)
    terminations = terminated.to(torch.int32).cumsum(0)
    done_before = terminations > terminated  # some earlier step terminated
    if termination_penalty is None:
        # every step after the first termination repeats that step's reward
        first = (terminations == 0).sum(0, keepdim=True).clamp_max(reward.shape[0] - 1)
        after_done = reward.gather(0, first).expand_as(reward)
    else:
        after_done = torch.full_like(reward, -float(termination_penalty))
    member_returns = torch.where(done_before, after_done, reward).sum(0)  # (E, B, N)
    if risk_aversion == 0.0 or member_returns.shape[0] == 1:
        return member_returns.mean(0)
    std, mean = torch.std_mean(member_returns, dim=0, correction=0)
    return mean - risk_aversion * std


def _imagine(dynamics: DynamicsFn, obs: torch.Tensor, actions: torch.Tensor, ensemble_size: int):
    # Any callable model, step by step (models with a ``rollout`` fast path use theirs).
    batch, n_samples, horizon, _ = actions.shape
    state = obs[None, :, None, :].expand(ensemble_size, batch, n_samples, obs.shape[-1])
    for t in range(horizon):
        action_t = actions[:, :, t].unsqueeze(0).expand(ensemble_size, -1, -1, -1)
        next_state = dynamics(state, action_t)
        yield state, action_t, next_state
        state = next_state


class Planner(nn.Module, ABC):
    """Common state of the planners: sizes, action bounds and the seeded generators.

    :param action_dim: size A of the (normalized, [-1, 1]) action.
    :param horizon: planning horizon H.
    :param n_samples: candidate sequences N per env and call.
    :param seed: seed of the running generator (and, offset, of the fixed one).
    """

    def __init__(self, action_dim: int, horizon: int, n_samples: int, seed: int | None = None):
        super().__init__()
        if action_dim < 1 or horizon < 1 or n_samples < 1:
            raise ValueError(
                f"action_dim, horizon and n_samples must be >= 1, got {action_dim}, "
                f"{horizon}, {n_samples}"
            )
        self.action_dim, self.horizon, self.n_samples = int(action_dim), int(horizon), n_samples
        self.seed = int(torch.seed() if seed is None else seed) % (2**63)
        self.generator = torch.Generator().manual_seed(self.seed)
        self._fixed_generator = torch.Generator()
        #: Which fixed noise ``deterministic=True`` draws: evaluation sets one per episode so
        #: that deterministic episodes from the same start differ (0 is the default).
        self.deterministic_episode = 0
        self.register_buffer("rng_state", self.generator.get_state())

    # The generator is not a tensor: mirror its state into a buffer when saving and back
    # after loading, so ``state_dict`` round-trips it.
    def _save_to_state_dict(self, destination: dict, prefix: str, keep_vars: bool) -> None:
        self.rng_state = self.generator.get_state()
        super()._save_to_state_dict(destination, prefix, keep_vars)

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args: Any) -> None:
        super()._load_from_state_dict(state_dict, prefix, *args)
        self.generator.set_state(self.rng_state.cpu().to(torch.uint8))

    def _noise_generator(self, deterministic: bool) -> torch.Generator:
        if deterministic:
            offset = _DETERMINISTIC_OFFSET + _EPISODE_STRIDE * int(self.deterministic_episode)
            return self._fixed_generator.manual_seed((self.seed + offset) % (2**63))
        return self.generator

    def _randn(self, shape: tuple[int, ...], gen: torch.Generator, like: torch.Tensor):
        # Drawn on the CPU so the same seed gives the same numbers on any device.
        return torch.randn(shape, generator=gen).to(device=like.device, dtype=like.dtype)

    def _rand(self, shape: tuple[int, ...], gen: torch.Generator, like: torch.Tensor):
        return torch.rand(shape, generator=gen).to(device=like.device, dtype=like.dtype)

    @staticmethod
    def shift(mean: torch.Tensor) -> torch.Tensor:
        """Drop the executed first step of each mean and repeat the last (PDDM)."""
        return torch.cat([mean[:, 1:], mean[:, -1:]], dim=1)

    @abstractmethod
    def plan(
        self,
        obs: torch.Tensor,
        mean: torch.Tensor,
        evaluate: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        deterministic: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Actions (B, A) to execute now and the new warm-start means (B, H, A).

        :param obs: observations (B, obs_dim).
        :param mean: previous means (B, H, A); zeros at an episode start.
        :param evaluate: ``evaluate(obs, actions (B, N, H, A)) -> returns (B, N)``.
        :param deterministic: draw this call's noise from the fixed-seed generator.
        """


def colored_noise_matrix(horizon: int, exponent: float) -> torch.Tensor:
    """(H, H) map from white to colored noise along the horizon (iCEM's power law).

    Row t gives step t as a combination of H unit Gaussians: the real Fourier basis
    of length H, each frequency f (in cycles per horizon, the constant term counted
    as f = 1 as iCEM cuts off) weighted by ``f^(-exponent / 2)``; rows are
    normalized so every step keeps unit variance. Exponent 0 gives an orthogonal
    matrix (white noise); larger exponents give smoother sequences.
    """
    steps = torch.arange(horizon, dtype=torch.float64)
    columns, frequencies = [torch.ones(horizon)], [1.0]
    for k in range(1, horizon // 2 + 1):
        angle = 2 * math.pi * k * steps / horizon
        columns.append(torch.cos(angle))
        frequencies.append(float(k))
        if 2 * k != horizon:  # the Nyquist term has no sine
            columns.append(torch.sin(angle))
            frequencies.append(float(k))
    basis = torch.stack(columns, dim=1).to(torch.float64)  # (H, H), orthogonal columns
    basis = basis / basis.norm(dim=0, keepdim=True)
    weights = torch.tensor(frequencies, dtype=torch.float64) ** (-exponent / 2)
    matrix = basis * weights
    return (matrix / matrix.norm(dim=1, keepdim=True)).to(torch.float32)


class MPPIPlanner(Planner):
    """PDDM's MPPI (Nagabandi et al. 2019): filtered noise around the shifted mean.

    Noise is N(0, sigma^2) per coordinate, with the last 10% of the samples at 0.3
    sigma; sample t is ``beta * (mean_t + eps_t) + (1 - beta) * sample_{t-1}``, where
    sample_{-1} is the action executed last; sequences are clipped to [-1, 1]; the new
    mean is the average of the samples weighted by ``exp(kappa * (R - max R))``.

    :param kappa: reward-weighting temperature (paper: 20 Baoding, 10 cube).
    :param sigma: noise scale (paper: 0.9).
    :param beta: temporal filter coefficient (paper: 0.6).
    :param low_noise_fraction: share of samples drawn at ``low_noise_scale * sigma``.
    :param low_noise_scale: their noise scale relative to sigma.
    :param noise_exponent: iCEM's colored noise (Pinneri et al. 2020): the noise along
        the horizon has power spectral density ~ 1/f^exponent, each step still of
        variance sigma^2; 0 (default) is PDDM's white noise, iCEM uses 2 to 3.
    :param include_mean: make the first candidate noise-free (the shifted mean,
        filtered as every sample), so the planner always scores its own plan (iCEM).
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int = 7,
        n_samples: int = 700,
        seed: int | None = None,
        kappa: float = 20.0,
        sigma: float = 0.9,
        beta: float = 0.6,
        low_noise_fraction: float = 0.1,
        low_noise_scale: float = 0.3,
        noise_exponent: float = 0.0,
        include_mean: bool = False,
    ) -> None:
        super().__init__(action_dim, horizon, n_samples, seed)
        if not math.isfinite(noise_exponent) or noise_exponent < 0:
            raise ValueError(f"noise_exponent must be a finite number >= 0, got {noise_exponent}")
        if kappa <= 0 or sigma < 0 or not 0 < beta <= 1 or not 0 <= low_noise_fraction <= 1:
            raise ValueError(
                f"MPPI needs kappa > 0, sigma >= 0, 0 < beta <= 1 and 0 <= low_noise_fraction "
                f"<= 1; got kappa={kappa}, sigma={sigma}, beta={beta}, "
                f"low_noise_fraction={low_noise_fraction}"
            )
        self.kappa, self.sigma, self.beta = float(kappa), float(sigma), float(beta)
        self.n_low_noise = int(low_noise_fraction * n_samples)
        scale = torch.full((n_samples, 1, 1), self.sigma)
        scale[n_samples - self.n_low_noise :] *= low_noise_scale
        if include_mean:
            scale[0] = 0.0
        self.register_buffer("noise_scale", scale, persistent=False)
        self.noise_exponent, self.include_mean = float(noise_exponent), bool(include_mean)
        self.register_buffer(
            "noise_colouring", colored_noise_matrix(horizon, noise_exponent), persistent=False
        )

    def sample(self, mean: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Candidate sequences (B, N, H, A) around the shifted means, and those means."""
        batch = mean.shape[0]
        shape = (batch, self.n_samples, self.horizon, self.action_dim)
        eps = self._randn(shape, gen, mean)
        if self.noise_exponent > 0:
            eps = torch.einsum("tk,bnka->bnta", self.noise_colouring.to(mean), eps)
        eps = eps * self.noise_scale.to(mean)
        past_action = mean[:, None, None, 0]  # (B, 1, 1, A)
        shifted = self.shift(mean)
        targets = self.beta * (shifted.unsqueeze(1) + eps)
        # The filter's recursion unrolled: sample_t = sum_k<=t (1-beta)^(t-k) target_k
        # + (1-beta)^(t+1) past, one product over the horizon instead of H small steps.
        weights, decay = self._filter_weights(mean)
        samples = torch.einsum("tk,bnka->bnta", weights, targets)
        samples.add_(decay[:, None] * past_action)
        return samples.clamp_(-1.0, 1.0), shifted

    def _filter_weights(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower-triangular (H, H) weights ``(1-beta)^(t-k)`` and the decay ``(1-beta)^(t+1)``."""
        steps = torch.arange(self.horizon, dtype=torch.float64)
        lag = steps[:, None] - steps[None, :]
        keep = 1.0 - self.beta
        weights = torch.where(lag >= 0, keep ** lag.clamp_min(0), torch.zeros(()))
        decay = keep ** (steps + 1)
        return weights.to(like), decay.to(like)

    def plan(
        self,
        obs: torch.Tensor,
        mean: torch.Tensor,
        evaluate: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        deterministic: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One MPPI update: the filtered samples averaged with weights ``exp(kappa * R)``."""
        samples, _ = self.sample(mean, self._noise_generator(deterministic))
        returns = evaluate(obs, samples)
        weights = mppi_weights(returns, self.kappa)
        new_mean = torch.einsum("bn,bnha->bha", weights, samples)
        return new_mean[:, 0], new_mean


def mppi_weights(returns: torch.Tensor, kappa: float) -> torch.Tensor:
    """MPPI's weights over the candidates (last axis): ``exp(kappa * R)``, normalized."""
    weights = torch.exp(kappa * (returns - returns.max(dim=-1, keepdim=True).values))
    return weights / (weights.sum(dim=-1, keepdim=True) + 1e-10)


class CEMPlanner(Planner):
    """Cross-entropy method: refit a Gaussian to the elite sequences a few times.

    :param n_iterations: refits per call.
    :param n_elites: sequences kept per refit (default: 10% of the samples, at least 2).
    :param sigma: initial standard deviation of every coordinate.
    :param alpha: weight of the previous Gaussian in each refit (smoothing).
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int = 7,
        n_samples: int = 700,
        seed: int | None = None,
        n_iterations: int = 3,
        n_elites: int | None = None,
        sigma: float = 0.5,
        alpha: float = 0.1,
    ) -> None:
        super().__init__(action_dim, horizon, n_samples, seed)
        self.n_elites = max(2, n_samples // 10) if n_elites is None else int(n_elites)
        if not 1 <= self.n_elites <= n_samples or n_iterations < 1 or not 0 <= alpha < 1:
            raise ValueError(
                f"CEM needs 1 <= n_elites <= n_samples ({n_samples}), n_iterations >= 1 and "
                f"0 <= alpha < 1; got n_elites={self.n_elites}, n_iterations={n_iterations}, "
                f"alpha={alpha}"
            )
        self.n_iterations, self.sigma, self.alpha = int(n_iterations), float(sigma), float(alpha)

    def plan(
        self,
        obs: torch.Tensor,
        mean: torch.Tensor,
        evaluate: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        deterministic: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``n_iterations`` refits of the Gaussian to the elites; its mean is the plan."""
        gen = self._noise_generator(deterministic)
        mu = self.shift(mean)
        std = torch.full_like(mu, self.sigma)
        shape = (mean.shape[0], self.n_samples, self.horizon, self.action_dim)
        for _ in range(self.n_iterations):
            samples = (mu.unsqueeze(1) + std.unsqueeze(1) * self._randn(shape, gen, mean)).clamp(
                -1.0, 1.0
            )
            returns = evaluate(obs, samples)
            elite_idx = returns.topk(self.n_elites, dim=1).indices
            elites = samples.gather(1, elite_idx[:, :, None, None].expand(-1, -1, *shape[2:]))
            mu = self.alpha * mu + (1 - self.alpha) * elites.mean(1)
            std = self.alpha * std + (1 - self.alpha) * elites.std(1)
        return mu[:, 0], mu


class RandomShootingPlanner(Planner):
    """Uniform random sequences in [-1, 1]; the best one's first action is executed."""

    def plan(
        self,
        obs: torch.Tensor,
        mean: torch.Tensor,
        evaluate: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        deterministic: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The best of uniform random sequences."""
        shape = (mean.shape[0], self.n_samples, self.horizon, self.action_dim)
        samples = self._rand(shape, self._noise_generator(deterministic), mean) * 2.0 - 1.0
        best = evaluate(obs, samples).argmax(dim=1)
        best_sequence = samples[torch.arange(shape[0], device=mean.device), best]
        return best_sequence[:, 0], best_sequence


PLANNERS: dict[str, type[Planner]] = {
    "mppi": MPPIPlanner,
    "cem": CEMPlanner,
    "random": RandomShootingPlanner,
}


def make_planner(
    name: str,
    action_dim: int,
    horizon: int,
    n_samples: int,
    seed: int | None = None,
    **planner_kwargs: Any,
) -> Planner:
    """Build a planner by name (``"mppi"``, ``"cem"`` or ``"random"``)."""
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; choose one of {sorted(PLANNERS)}")
    try:
        return PLANNERS[name](action_dim, horizon, n_samples, seed, **planner_kwargs)
    except TypeError as err:
        raise TypeError(f"bad planner_kwargs for {name!r}: {err}") from err
