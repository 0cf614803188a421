"""A cheap analytic env for agent tests: a damped 2-D point mass pushed towards the origin.

The action box is [-2, 2]^2 (not [-1, 1]), the env reports no ``score``, and the
batched ``reward_fn`` works on numpy and torch alike, so it exercises the agent's
generic paths.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

DT = 0.1
DAMPING = 0.8
MAX_FORCE = 2.0


def point_mass_reward(obs: Any, action: Any, next_obs: Any) -> Any:
    """Minus the distance of the next position to the origin (numpy or torch, batched)."""
    del obs, action
    return -((next_obs[..., 0] ** 2 + next_obs[..., 1] ** 2 + 1e-12) ** 0.5)


class PointMassEnv(gym.Env):
    """obs = (x, y, vx, vy); action = force in [-2, 2]^2; 30 steps."""

    metadata = {"render_modes": []}

    def __init__(self, max_steps: int = 30) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.action_space = spaces.Box(-MAX_FORCE, MAX_FORCE, (2,), np.float32)
        self.max_steps = max_steps
        self.reward_fn = point_mass_reward

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        pos = self.np_random.uniform(-1.0, 1.0, 2)
        self._state = np.concatenate([pos, np.zeros(2)]).astype(np.float32)
        self._t = 0
        return self._state.copy(), {}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float32), -MAX_FORCE, MAX_FORCE)
        pos, vel = self._state[:2], self._state[2:]
        vel = DAMPING * vel + DT * action
        pos = pos + DT * vel
        obs = np.concatenate([pos, vel]).astype(np.float32)
        reward = float(point_mass_reward(self._state, action, obs))
        self._state = obs
        self._t += 1
        return obs.copy(), reward, False, self._t >= self.max_steps, {}
