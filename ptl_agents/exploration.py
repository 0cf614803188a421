"""PDDM's random "velocity" exploration for position-controlled hands.

Uniform random actions make a position-controlled hand jitter in place. PDDM
instead starts each rollout at a uniform random action and then moves every
action coordinate at a random velocity (magnitude in [vel_min, vel_max], random
sign), drawing new velocities every ``hold`` steps and turning back at the
action limits. Batched over environments.
"""

from __future__ import annotations

import numpy as np


class VelocityExploration:
    """Smooth random actions in [-1, 1], one row per environment.

    :param action_dim: action size.
    :param n_envs: number of environments acted for at once.
    :param vel_min: smallest per-step change of an action coordinate (DESIGN: 0.05).
    :param vel_max: largest per-step change (DESIGN: 0.15).
    :param hold: steps between velocity draws (DESIGN: 2).
    :param seed: seed of the generator; the same seed gives the same actions.
    """

    def __init__(
        self,
        action_dim: int,
        n_envs: int = 1,
        vel_min: float = 0.05,
        vel_max: float = 0.15,
        hold: int = 2,
        seed: int | None = None,
    ) -> None:
        if not 0 <= vel_min <= vel_max:
            raise ValueError(f"need 0 <= vel_min <= vel_max, got {vel_min} and {vel_max}")
        if hold < 1 or n_envs < 1 or action_dim < 1:
            raise ValueError(
                f"hold, n_envs and action_dim must be >= 1, got {hold}, {n_envs}, {action_dim}"
            )
        self.action_dim, self.n_envs = int(action_dim), int(n_envs)
        self.vel_min, self.vel_max, self.hold = float(vel_min), float(vel_max), int(hold)
        self.rng = np.random.default_rng(seed)
        self._action = np.zeros((self.n_envs, self.action_dim))
        self._velocity = np.zeros((self.n_envs, self.action_dim))
        self._steps = np.zeros(self.n_envs, dtype=np.int64)

    def _draw_velocity(self, rows: np.ndarray) -> None:
        size = (int(rows.sum()), self.action_dim)
        magnitude = self.rng.uniform(self.vel_min, self.vel_max, size)
        sign = np.where(self.rng.integers(0, 2, size) == 0, -1.0, 1.0)
        velocity = magnitude * sign
        # Turn back at the limits, so the action does not stick to a bound.
        prev = self._action[rows]
        velocity = np.where(prev <= -1.0, np.abs(velocity), velocity)
        velocity = np.where(prev >= 1.0, -np.abs(velocity), velocity)
        self._velocity[rows] = velocity

    def __call__(self, episode_start: np.ndarray | None = None) -> np.ndarray:
        """Next actions, shape (n_envs, action_dim); ``episode_start`` rows start afresh."""
        start = np.zeros(self.n_envs, dtype=bool) if episode_start is None else episode_start
        start = np.asarray(start, dtype=bool).reshape(self.n_envs)
        if start.any():
            self._action[start] = self.rng.uniform(-1.0, 1.0, (int(start.sum()), self.action_dim))
            self._steps[start] = 0
            self._draw_velocity(start)
        moving = ~start
        if moving.any():
            redraw = moving & (self._steps % self.hold == 0)
            if redraw.any():
                self._draw_velocity(redraw)
            self._action[moving] = np.clip(self._action[moving] + self._velocity[moving], -1, 1)
        self._steps += 1
        return self._action.copy()
