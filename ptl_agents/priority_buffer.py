"""The paper's prioritized selection of whole trajectories for transfer (Sec. III-C).

:class:`PriorityTrajectoryReplayBuffer` is a
:class:`~ptl_agents.trajectory_buffer.TrajectoryReplayBuffer` that also ranks its
stored trajectories (priority values, eq. 1-2), gives each a selection probability
around the median (eq. 3-4) and draws the transferred ones without replacement
(Algorithm 1). :meth:`~ptl_agents.PTLAgent.transfer` keeps a source's selected
trajectories in one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from ptl_agents.metrics import FINAL_STEPS
from ptl_agents.trajectory_buffer import TrajectoryReplayBuffer

#: StateTD's default hand coordinates: the ptl_gym tasks' observations start with the
#: hand's 24 joint angles.
HAND_OBS_DIM = 24
PRIORITY_FORMULAS = ("paper", "standardized")
SELECTIONS = ("priority", "uniform", "none")
#: Added to the shifted standardized combination so the lowest-ranked trajectory keeps a
#: positive PV: otherwise its smoothness would not count, and a buffer whose trajectories
#: all tie on reward and score would have PV = 0 everywhere and ignore smoothness entirely.
STANDARDIZED_EPS = 1e-6


class PriorityTrajectoryReplayBuffer(TrajectoryReplayBuffer):
    """``TrajectoryReplayBuffer`` with the paper's transfer-sample selection (Sec. III-C).

    Per stored trajectory ``i``: ``Reward_i`` (total reward), ``MeanScore_i`` (mean final
    score) and ``StateTD_i`` (eq. 2: the mean over its stored steps of
    ``||next_obs[hand] - obs[hand]||^2``) give a priority value ``PV_i``; trajectories above
    the median PV are drawn with probability ``(1 + rho) / N``, those at it ``1 / N``, those
    below ``(1 - rho) / N`` (eq. 3-4, normalized), without replacement (Algorithm 1).

    ``priority_formula="paper"`` is eq. 1 exactly::

        PV_i = (lambda1 * Reward_i + (1 - lambda1) * MeanScore_i) * exp(-StateTD_i)

    With the usual negative rewards, eq. 1 ranks the jerkier of two otherwise equal
    trajectories higher (``exp(-StateTD) <= 1`` shrinks a negative value towards 0), and the
    total reward (tens to thousands) swamps the mean score (hundredths), so ``lambda1``
    barely matters. ``priority_formula="standardized"`` keeps the stated intent (higher
    reward, higher score and smoother rank higher)::

        z(x)_i = (x_i - mean(x)) / std(x)      over the stored trajectories; 0 if std(x) = 0
        c_i    = lambda1 * z(Reward)_i + (1 - lambda1) * z(MeanScore)_i
        PV_i   = (c_i - min(c) + 1e-6) * exp(-StateTD_i)

    A missing (NaN) mean score, as in envs without scores, counts as 0 in ``"paper"`` and
    as an average score (``z = 0``, mean and std taken over the known scores) in
    ``"standardized"``.

    :param buffer_size: maximum number of steps stored (per env column, as SB3).
    :param observation_space: observation space (a flat ``Box``).
    :param action_space: action space.
    :param device: device of the sampled tensors.
    :param n_envs: number of parallel envs adding steps.
    :param optimize_memory_usage: not supported; must be False.
    :param handle_timeout_termination: as SB3: a time-limit end is not a termination.
    :param final_steps: steps averaged for the mean final score (paper: 5).
    :param lambda1: weight of the reward against the mean score, in [0, 1] (paper: 0.4).
    :param rho: interpolation of the selection probabilities, in [0, 1) (paper: 0.1).
    :param priority_formula: ``"paper"`` (eq. 1) or ``"standardized"`` (see above).
    :param selection: ``"priority"`` (eq. 3-4), ``"uniform"`` (equal probabilities) or
        ``"none"`` (``select`` returns no trajectory: the paper's Table IV "Scratch", a
        transfer without source experience), for ablations.
    :param hand_obs_indices: observation coordinates of the hand state used by StateTD;
        default the first 24 (all of them if the observation is shorter).
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: torch.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        final_steps: int = FINAL_STEPS,
        *,
        lambda1: float = 0.4,
        rho: float = 0.1,
        priority_formula: str = "paper",
        selection: str = "priority",
        hand_obs_indices: Any = None,
    ) -> None:
        # Checked before the parent allocates the (possibly large) storage.
        if not 0.0 <= lambda1 <= 1.0:
            raise ValueError(f"lambda1 must be in [0, 1], got {lambda1}")
        if not 0.0 <= rho < 1.0:
            # rho = 1 would give the below-median trajectories probability 0.
            raise ValueError(f"rho must be in [0, 1), got {rho}")
        if priority_formula not in PRIORITY_FORMULAS:
            raise ValueError(
                f"priority_formula must be one of {PRIORITY_FORMULAS}, got {priority_formula!r}"
            )
        if selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}, got {selection!r}")
        obs_dim = int(np.prod(observation_space.shape))
        self.hand_obs_indices = self._check_hand_indices(hand_obs_indices, obs_dim)
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
            final_steps=final_steps,
        )
        self.lambda1 = float(lambda1)
        self.rho = float(rho)
        self.priority_formula = priority_formula
        self.selection = selection

    @staticmethod
    def _check_hand_indices(indices: Any, obs_dim: int) -> np.ndarray:
        if indices is None:
            return np.arange(min(HAND_OBS_DIM, obs_dim), dtype=np.int64)
        arr = np.asarray(indices)
        if arr.ndim != 1 or arr.size == 0 or arr.dtype.kind not in "iu":
            raise ValueError(
                f"hand_obs_indices must be a non-empty 1-D sequence of integers, got {indices!r}"
            )
        if arr.min() < 0 or arr.max() >= obs_dim:
            raise ValueError(
                f"hand_obs_indices must lie in [0, {obs_dim - 1}] (the observation has "
                f"{obs_dim} coordinates), got {arr.tolist()}"
            )
        return arr.astype(np.int64)

    # --- priorities ------------------------------------------------------------------
    def _state_td(self, ids: np.ndarray) -> np.ndarray:
        """StateTD (eq. 2) of trajectories ``ids``: mean squared hand-state change per step."""
        pos, env_index = np.nonzero(self.valid_mask())
        tids = self.step_trajectory[pos, env_index]
        flat = (self.buffer_size, self.n_envs, -1)
        hand = self.hand_obs_indices
        obs = self.observations.reshape(flat)[pos[:, None], env_index[:, None], hand]
        next_obs = self.next_observations.reshape(flat)[pos[:, None], env_index[:, None], hand]
        # float64: float32 differences of nearby states lose digits that exp(-StateTD) keeps.
        diff = next_obs.astype(np.float64) - obs.astype(np.float64)
        sq_norm = np.einsum("ij,ij->i", diff, diff)
        total = np.bincount(tids, weights=sq_norm, minlength=self.n_trajectories)
        steps = np.bincount(tids, minlength=self.n_trajectories)
        return total[ids] / np.maximum(steps[ids], 1)

    def trajectory_summaries(self) -> dict[str, np.ndarray]:
        """As ``TrajectoryReplayBuffer.trajectory_summaries``, plus ``state_td`` (eq. 2)."""
        summaries = super().trajectory_summaries()
        summaries["state_td"] = self._state_td(summaries["id"])
        return summaries

    def priority_values(self) -> np.ndarray:
        """Priority value of each stored trajectory, in ``trajectory_summaries`` order."""
        return self._priority_values(self.trajectory_summaries())

    def _priority_values(self, summaries: dict[str, np.ndarray]) -> np.ndarray:
        reward = summaries["total_reward"]
        score = summaries["mean_final_score"]
        smoothness = np.exp(-summaries["state_td"])
        if self.priority_formula == "paper":
            score = np.nan_to_num(score, nan=0.0)
            return (self.lambda1 * reward + (1.0 - self.lambda1) * score) * smoothness
        combined = self.lambda1 * _zscore(reward) + (1.0 - self.lambda1) * _zscore(score)
        if combined.size == 0:
            return combined
        return (combined - combined.min() + STANDARDIZED_EPS) * smoothness

    def selection_probabilities(self) -> np.ndarray:
        """Single-draw probability of each stored trajectory, in ``trajectory_summaries`` order.

        ``"priority"``: eq. 3-4 around the median PV; ``"uniform"`` and ``"none"``: ``1 / N``.
        """
        return self._probabilities(self.priority_values())

    def _probabilities(self, pv: np.ndarray) -> np.ndarray:
        n = pv.size
        if n == 0:
            return np.zeros(0, dtype=np.float64)
        if self.selection != "priority":
            return np.full(n, 1.0 / n)
        median = np.median(pv)
        p = np.where(pv > median, 1.0 + self.rho, np.where(pv < median, 1.0 - self.rho, 1.0))
        return p / p.sum()

    def select(
        self, sample_ratio: float = 0.1, rng: np.random.Generator | int | None = None
    ) -> np.ndarray:
        """Draw trajectory ids without replacement (Algorithm 1), in draw order.

        Draws ``k = max(1, round_half_up(sample_ratio * N))`` of the ``N`` stored
        trajectories, each draw with ``selection_probabilities`` renormalized over those
        not yet drawn. With ``selection="none"`` returns no id (no source experience).

        :param sample_ratio: fraction of the stored trajectories to draw, in (0, 1].
        :param rng: numpy ``Generator``, seed, or None for fresh entropy.
        :return: the selected trajectory ids (int64).
        """
        if not 0.0 < sample_ratio <= 1.0:
            raise ValueError(f"sample_ratio must be in (0, 1], got {sample_ratio}")
        summaries = self.trajectory_summaries()
        ids = summaries["id"]
        if ids.size == 0:
            raise ValueError("the buffer holds no trajectories to select from")
        if self.selection == "none":
            return np.zeros(0, dtype=np.int64)
        k = min(ids.size, max(1, int(np.floor(sample_ratio * ids.size + 0.5))))
        p = self._probabilities(self._priority_values(summaries))
        rng = np.random.default_rng(rng)
        # Gumbel-top-k: the k largest log p_i + Gumbel_i, in order, have exactly the law of k
        # successive draws without replacement, each renormalized over what is left
        # (Kool et al., ICML 2019), without a python loop over the draws.
        keys = np.log(p) + rng.gumbel(size=p.size)
        return ids[np.argsort(-keys, kind="stable")[:k]]


def _zscore(x: np.ndarray) -> np.ndarray:
    """Standard scores over the finite entries (population std); 0 where NaN or if std is 0."""
    z = np.zeros_like(x, dtype=np.float64)
    known = np.isfinite(x)
    if known.any():
        values = x[known]
        std = values.std()
        if std > 0:
            z[known] = (values - values.mean()) / std
    return z


__all__ = [
    "HAND_OBS_DIM",
    "PRIORITY_FORMULAS",
    "SELECTIONS",
    "STANDARDIZED_EPS",
    "PriorityTrajectoryReplayBuffer",
]
