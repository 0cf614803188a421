"""The simulator as the planner's model: the ceiling a learned dynamics model aims at.

PDDM has this as ``use_ground_truth_dynamics``. :class:`GroundTruthPolicy` plans
with the same planners as :class:`~ptl_agents.MPCPolicy`, but scores candidates
by simulating them exactly from the env's present state (``HandEnv.simulate``,
batched over candidates with ``mujoco.rollout`` and threads). It needs no
training, so it answers "is this task, at this size, solvable by this planner?"
before hours of learning, and gives every results table an oracle row beside the
hold pose. It is slow: each candidate step is 40 physics substeps.

With ``return_noise`` > 0 the oracle scores candidates with noise added to their exact
returns, so that it ranks them only as well as a learned model might: a calibration
of how good a model's ranking has to be before the planner does the task. With
``return_noise_bias`` > 0 part of that noise is a model-like bias rather than
independent luck: alike for candidates that deviate alike, and, by
``return_noise_memory``, carried over from step to step.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ptl_agents.planners import make_planner, mppi_weights, rollout_returns, split_reward
from ptl_agents.policies import check_target_lead, warm_start_means


def rank_correlation(a: torch.Tensor, b: torch.Tensor) -> float:
    """Spearman correlation of two score vectors (N,) (ties broken by position)."""
    ranks = [torch.argsort(torch.argsort(x)).double() for x in (a, b)]
    ra, rb = (r - r.mean() for r in ranks)
    denominator = float(ra.norm() * rb.norm())
    return float((ra * rb).sum()) / denominator if denominator > 0 else float("nan")


def top_overlap(predicted: torch.Tensor, true: torch.Tensor, share: float = 0.1) -> float:
    """Share of the ``share`` best candidates by ``predicted`` that are best by ``true``."""
    k = max(1, int(round(share * predicted.shape[0])))
    mine = set(torch.topk(predicted, k).indices.tolist())
    return len(mine & set(torch.topk(true, k).indices.tolist())) / k


def planned_action(scores: torch.Tensor, candidates: torch.Tensor, kappa: float) -> torch.Tensor:
    """MPPI's first action (A,) from scores (N,) of candidates (N, H, A): their first
    actions averaged with MPPI's weights (:func:`~ptl_agents.planners.mppi_weights`)."""
    return mppi_weights(scores.double(), kappa) @ candidates[:, 0].double()


def planned_step_error(
    predicted: torch.Tensor, true: torch.Tensor, candidates: torch.Tensor, kappa: float
) -> torch.Tensor:
    """How far (A,) MPPI's first action under ``predicted`` scores lands from the one
    under the true returns, for the same candidates (N, H, A), in units of the true
    plan's move away from the plain mean of the candidates' first actions (its norm:
    0 when MPPI acts as on the true returns; about 1 or more when its action is as far
    off as the true update is long)."""
    true_action = planned_action(true, candidates, kappa)
    true_move = true_action - candidates[:, 0].double().mean(0)
    error = planned_action(predicted, candidates, kappa) - true_action
    return error / true_move.norm().clamp(min=1e-12)


def step_error_persistence(errors: list[torch.Tensor | None]) -> float:
    """Mean cosine between consecutive :func:`planned_step_error` vectors (``None``
    breaks the chain, e.g. at an episode's start): about 0 when the scores' errors are
    fresh each step, near 1 when they push the plan the same way step after step, as a
    biased model's do; nan without a consecutive pair."""
    cosines = [
        float(torch.nn.functional.cosine_similarity(a, b, dim=0))
        for a, b in zip(errors, errors[1:], strict=False)
        if a is not None and b is not None and bool(a.any()) and bool(b.any())
    ]
    return sum(cosines) / len(cosines) if cosines else math.nan


def ranking_quality(
    predicted: torch.Tensor,
    true: torch.Tensor,
    drops: torch.Tensor,
    step_error: torch.Tensor | None = None,
) -> dict[str, float]:
    """How well scores (N,) rank candidates against their true returns (N,).

    ``rank_correlation``: Spearman over all candidates, which the gap between those
    that drop a ball (``drops``, (N,) bool) and those that keep them can dominate;
    ``kept_rank_correlation``: Spearman among the candidates that keep the balls (nan
    with fewer than 3); ``top_tenth_overlap``: :func:`top_overlap`; ``top_tenth_drops``:
    the share of the best tenth by ``predicted`` that drops; ``step_error``: the norm of
    the :func:`planned_step_error` given (nan without one).
    """
    k = max(1, int(round(0.1 * predicted.shape[0])))
    kept = ~drops
    top = torch.topk(predicted, k).indices
    return {
        "rank_correlation": rank_correlation(predicted, true),
        "kept_rank_correlation": (
            rank_correlation(predicted[kept], true[kept]) if int(kept.sum()) >= 3 else float("nan")
        ),  # fmt: skip
        "top_tenth_overlap": top_overlap(predicted, true),
        "top_tenth_drops": float(drops[top].double().mean()),
        "step_error": math.nan if step_error is None else float(step_error.norm()),
    }


#: The measures of :func:`ranking_quality`, in table order, and the persistence of the
#: step errors over consecutive states (:func:`step_error_persistence`).
RANKING_MEASURES = ("rank_correlation", "kept_rank_correlation", "top_tenth_overlap",
                    "top_tenth_drops", "step_error", "step_error_persistence")  # fmt: skip


def mean_ranking(
    records: list[dict[str, float]], step_errors: list[torch.Tensor | None] | None = None
) -> dict[str, float]:
    """The mean of each :data:`RANKING_MEASURES` entry over records (nan entries left
    out: a state where fewer than 3 candidates keep the balls has no kept ranking; a
    measure with no finite value is absent), with the :func:`step_error_persistence` of
    ``step_errors`` where they have a consecutive pair."""
    means = {}
    for key in RANKING_MEASURES:
        values = [r[key] for r in records if math.isfinite(r.get(key, math.nan))]
        if values:
            means[key] = sum(values) / len(values)
    persistence = step_error_persistence(step_errors or [])
    if math.isfinite(persistence):
        means["step_error_persistence"] = persistence
    return means


class _Recorded:
    """A 'model' that returns states simulated before: the truth, scored as a model's."""

    def __init__(self, states: torch.Tensor) -> None:
        self.states = states

    def rollout(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.states


class SimulatorDynamics:
    """An env's simulator behind the planner's model interface (an ensemble of one).

    :param env: a ptl_gym env (anything whose unwrapped env has ``simulate``).
    :param n_threads: threads of ``mujoco.rollout`` (default: the usable cores).
    """

    ensemble_size = 1

    def __init__(self, env: gym.Env, n_threads: int | None = None) -> None:
        self.env = _simulating_env(env)
        self.n_threads = n_threads

    @torch.no_grad()
    def rollout(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """States (H + 1, 1, 1, N, obs_dim) of candidates (1, N, H, A) from the env's state.

        ``obs`` must be the env's current observation (it is the first state returned);
        the simulation starts from the env's full physics state, not from ``obs``.
        """
        if obs.shape[0] != 1 or actions.shape[0] != 1:
            raise ValueError(
                f"the simulator plans for its one env: expected obs (1, obs_dim) and actions "
                f"(1, N, H, A), got {tuple(obs.shape)} and {tuple(actions.shape)}"
            )
        predicted = self.env.simulate(actions[0].cpu().numpy(), self.n_threads)  # (N, H, D)
        start = np.broadcast_to(obs.cpu().numpy()[:, None], (predicted.shape[0], 1, obs.shape[-1]))
        states = np.concatenate([start, predicted], axis=1).transpose(1, 0, 2)  # (H + 1, N, D)
        return torch.as_tensor(states, dtype=obs.dtype, device=obs.device)[:, None, None]


def _simulating_env(env: gym.Env) -> Any:
    inner = getattr(env, "unwrapped", env)
    if not callable(getattr(inner, "simulate", None)) or not hasattr(inner, "task"):
        raise TypeError(
            f"ground-truth planning needs a ptl_gym env (with simulate() and a task), got "
            f"{type(inner).__name__}"
        )
    return inner


class GroundTruthPolicy:
    """Model-predictive control with the true simulator as the model (SB3's ``predict``).

    The policy plans in the env it was given: call ``predict`` with that env's
    current observation, step that env with the action, and pass the returned
    state (the warm-start mean, (1, H, A)) back, as with
    :class:`~ptl_agents.MPCPolicy`. With a ``DummyVecEnv`` of one env, give it the
    VecEnv (it plans in ``envs[0]``).

    :param env: the ptl_gym env to plan in (or a one-env ``DummyVecEnv``).
    :param planner: ``"mppi"`` (PDDM's), ``"cem"`` or ``"random"``.
    :param horizon: planning horizon H.
    :param n_samples: candidate sequences N per step.
    :param planner_kwargs: planner settings (MPPI: ``kappa``, ``sigma``, ``beta``).
    :param seed: seed of the planner's noise.
    :param termination_penalty: per-step penalty after a simulated drop (default: the
        task's ``drop_penalty``, as :class:`~ptl_agents.PTLAgent` plans).
    :param n_threads: threads of the batched simulation (default: the usable cores).
    :param return_noise: scores are the exact returns plus Gaussian noise of this many
        times the spread (std) of the exact returns of the candidates that keep the balls,
        so the noise confuses the order among those and hardly that of a drop (hundreds
        below); 0: exact. The noise is seeded by ``seed``, the episode (as the planner's
        deterministic noise) and the call, and :attr:`ranking` records, per call, how
        well the noisy scores still rank the candidates (:func:`ranking_quality`).
    :param return_noise_bias: the share (0 to 1) of the noise's variance that is a bias:
        a linear function of the candidates' action sequences along a random direction,
        standardized over the candidates, so candidates that deviate alike get alike
        errors, as from a model; 0: independent noise per candidate and call.
    :param return_noise_memory: how the bias's direction carries over from one planning
        step to the next: the correlation rho of an AR(1) walk of it (1: one direction
        all episode, which misleads the planner the same way at every step; 0: a fresh
        direction every step).
    """

    def __init__(
        self,
        env: gym.Env | Any,
        planner: str = "mppi",
        horizon: int = 7,
        n_samples: int = 200,
        planner_kwargs: dict[str, Any] | None = None,
        seed: int = 0,
        termination_penalty: float | None = None,
        n_threads: int | None = None,
        return_noise: float = 0.0,
        return_noise_bias: float = 0.0,
        return_noise_memory: float = 1.0,
        target_lead: float | None = None,
    ) -> None:
        if not math.isfinite(return_noise) or return_noise < 0:
            raise ValueError(f"return_noise must be a finite number >= 0, got {return_noise}")
        if not 0.0 <= return_noise_bias <= 1.0:  # NaN fails too
            raise ValueError(
                f"return_noise_bias must be a share in [0, 1], got {return_noise_bias}"
            )
        if not 0.0 <= return_noise_memory <= 1.0:
            raise ValueError(
                f"return_noise_memory must be a correlation in [0, 1], got {return_noise_memory}"
            )
        envs = getattr(env, "envs", None)
        if envs is not None:
            if len(envs) != 1:
                raise ValueError(f"GroundTruthPolicy plans in one env; the VecEnv has {len(envs)}")
            env = envs[0]
        self.dynamics = SimulatorDynamics(env, n_threads)
        task = self.dynamics.env.task
        self.action_space = self.dynamics.env.action_space
        self.action_dim, self.horizon = int(self.action_space.shape[0]), int(horizon)
        self.planner = make_planner(planner, self.action_dim, self.horizon, int(n_samples), seed,
                                    **(planner_kwargs or {}))  # fmt: skip
        self.reward_fn = task.reward_fn
        self.target_lead = check_target_lead(target_lead)
        lead_targets = getattr(task, "known_target_states", None)
        #: what is written into the simulated states before scoring: the led targets
        self.state_correction = (
            functools.partial(lead_targets, lead=self.target_lead)
            if self.target_lead is not None and lead_targets is not None else None
        )  # fmt: skip
        self.termination_penalty = (
            getattr(task, "drop_penalty", None) if termination_penalty is None
            else termination_penalty
        )  # fmt: skip
        self.seed, self.return_noise = int(seed), float(return_noise)
        self.return_noise_bias = float(return_noise_bias)
        self.return_noise_memory = float(return_noise_memory)
        self._bias_direction: torch.Tensor | None = None
        #: per scoring call with ``return_noise`` > 0: :func:`ranking_quality` of the noisy
        #: scores against the exact returns
        self.ranking: list[dict[str, float]] = []
        #: per MPPI scoring call with ``return_noise`` > 0: :func:`planned_step_error`,
        #: ``None`` where an episode starts (for :func:`step_error_persistence`)
        self.step_errors: list[torch.Tensor | None] = []
        self._calls_this_episode = 0

    def predicted_returns(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Returns (1, N) of candidate sequences (1, N, H, A) from the env's state: exact,
        or with ``return_noise`` added."""
        if self.return_noise == 0:
            return rollout_returns(self.dynamics, self.reward_fn, obs, actions, 1,
                                   self.termination_penalty, self.state_correction)  # fmt: skip
        returns, drops = self.returns_and_drops(obs, actions)
        episode = int(getattr(self.planner, "deterministic_episode", 0))
        episode_seed = (self.seed * 1_000_003 + episode) * 1_000_003
        generator = torch.Generator().manual_seed((episode_seed + self._calls_this_episode) % 2**63)
        self._calls_this_episode += 1
        kept = returns[0][~drops[0]]
        spread = (kept if kept.numel() >= 2 else returns[0]).std()
        noise = torch.randn(returns.shape, generator=generator, dtype=returns.dtype)
        share = self.return_noise_bias
        if share > 0:
            direction = self._next_bias_direction(actions[0, 0].numel(), episode_seed,
                                                  generator, returns.dtype)  # fmt: skip
            projection = actions[0].reshape(actions.shape[1], -1).to(returns.dtype) @ direction
            bias = (projection - projection.mean()) / projection.std().clamp(min=1e-12)
            noise = math.sqrt(1.0 - share) * noise + math.sqrt(share) * bias.reshape(noise.shape)
        noisy = returns + self.return_noise * spread * noise
        kappa = getattr(self.planner, "kappa", None)  # MPPI's; None for CEM and random
        error = None
        if kappa is not None:
            error = planned_step_error(noisy[0], returns[0], actions[0], kappa)
            self.step_errors.append(error)
        self.ranking.append(ranking_quality(noisy[0], returns[0], drops[0], error))
        return noisy

    def _next_bias_direction(
        self, size: int, episode_seed: int, generator: torch.Generator, dtype: torch.dtype
    ) -> torch.Tensor:
        """The bias direction of this call: the episode's first, then an AR(1) step of it
        (the step's innovation from the call's generator, after its independent noise)."""
        rho = self.return_noise_memory
        if self._bias_direction is None:  # the episode's first call
            first = torch.Generator().manual_seed((episode_seed - 1) % 2**63)
            self._bias_direction = torch.randn(size, generator=first, dtype=dtype)
        elif rho < 1.0:
            fresh = torch.randn(size, generator=generator, dtype=dtype)
            self._bias_direction = rho * self._bias_direction + math.sqrt(1 - rho**2) * fresh
        return self._bias_direction

    @torch.no_grad()
    def returns_and_drops(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact returns (1, N) of candidates (1, N, H, A) and whether each drops a ball
        within the horizon (1, N), from one simulation."""
        states = self.dynamics.rollout(obs, actions)  # (H + 1, 1, 1, N, obs)
        if self.state_correction is not None:
            states = self.state_correction(states)
        returns = rollout_returns(_Recorded(states), self.reward_fn, obs, actions, 1,
                                  self.termination_penalty)  # fmt: skip
        step_actions = actions.clamp(-1.0, 1.0).permute(2, 0, 1, 3).unsqueeze(1)
        _, terminated = split_reward(self.reward_fn(states[:-1], step_actions, states[1:]))
        return returns, terminated.any(dim=0).reshape(1, -1)

    def predict(
        self,
        observation: np.ndarray,
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """SB3's ``predict`` for the one env: ``(action, warm-start mean)``."""
        obs = np.asarray(observation, dtype=np.float32)
        vectorized = obs.ndim == 2
        if obs.shape[-1] != self.dynamics.env.observation_space.shape[0] or (
            vectorized and obs.shape[0] != 1
        ) or obs.ndim > 2:  # fmt: skip
            raise ValueError(
                f"GroundTruthPolicy.predict takes the env's observation, shape "
                f"{self.dynamics.env.observation_space.shape} or (1, ...); got {obs.shape}"
            )
        if not np.all(np.isfinite(obs)):
            raise ValueError("the observation passed to predict() contains NaN or inf")
        obs_t = torch.as_tensor(obs.reshape(1, -1))
        if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]):
            self._calls_this_episode, self._bias_direction = 0, None
            self.step_errors.append(None)
        mean = torch.as_tensor(
            warm_start_means(state, episode_start, 1, self.horizon, self.action_dim)
        )
        action, new_mean = self.planner.plan(obs_t, mean, self.predicted_returns, deterministic)
        action = np.clip(action.numpy(), self.action_space.low, self.action_space.high)
        return (action if vectorized else action[0]), new_mean.numpy()


__all__ = [
    "RANKING_MEASURES",
    "GroundTruthPolicy",
    "SimulatorDynamics",
    "mean_ranking",
    "planned_action",
    "planned_step_error",
    "rank_correlation",
    "ranking_quality",
    "step_error_persistence",
    "top_overlap",
]
