"""Cube reorientation: eq. 10 (reward) and eq. 11 (score) of the PTL paper, batched."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ptl_gym.tasks._array import as_float, euclidean_distance

N_HAND = 24
#: Observation layout (39, PDDM's): hand 24, cube pos 3, hinge angles 3,
#: linear velocity 3, angular (hinge) velocity 3, target hinge angles 3.
CUBE_POS = slice(24, 27)
CUBE_RPY = slice(27, 30)
CUBE_LINVEL = slice(30, 33)
CUBE_ANGVEL = slice(33, 36)
TARGET_RPY = slice(36, 39)
OBS_DIM = 39

#: The four goals of PDDM's cube task (hinge angles about x, y, z; rad).
CUBE_GOALS: dict[str, tuple[float, float, float]] = {
    "left": (0.0, 0.0, -1.5),
    "right": (0.0, 0.0, 1.5),
    "up": (1.5, 0.0, 0.0),
    "down": (-1.5, 0.0, 0.0),
}


@dataclass(frozen=True)
class CubeTask:
    """Constants and reward/score/termination of the cube reorientation task.

    :param drop_height: world height (m) of the cube centre below which it has dropped.
    """

    drop_height: float
    orientation_weight: float = 7.0
    drop_penalty: float = 100.0
    reward_threshold: float = -250.0
    score_threshold: float = -0.5
    hand_obs_indices: tuple[int, ...] = field(default=tuple(range(N_HAND)))

    def orientation_error(self, obs: Any) -> Any:
        """Euclidean distance between the cube's and the target's hinge angles."""
        return euclidean_distance(obs[..., CUBE_RPY], obs[..., TARGET_RPY])

    def is_drop(self, obs: Any, margin: float = 0.0) -> Any:
        """True where the cube centre is below the drop height (raised by ``margin``, m)."""
        return obs[..., CUBE_POS.start + 2] < self.drop_height + margin

    def reward_terms(self, next_obs: Any, drop_margin: float = 0.0) -> dict[str, Any]:
        """The two terms of eq. 10, weighted; their sum is the reward.

        :param drop_margin: count a drop this far (m) above the drop height; 0 is eq. 10.
        """
        dropped = self.is_drop(next_obs, drop_margin)
        return {
            "reward_orientation": -self.orientation_weight * self.orientation_error(next_obs),
            "reward_drop": -self.drop_penalty * as_float(dropped),
        }

    def reward_fn(
        self, obs: Any, action: Any, next_obs: Any, drop_margin: float = 0.0
    ) -> tuple[Any, Any]:
        """Eq. 10 on the next observation, and whether the episode terminates (a drop).

        :param drop_margin: a planner's safety margin (m): a cube this far above the drop
            height already counts as dropped. The env uses 0, eq. 10 itself.
        """
        del obs, action
        terms = self.reward_terms(next_obs, drop_margin)
        dropped = self.is_drop(next_obs, drop_margin)
        return terms["reward_orientation"] + terms["reward_drop"], dropped

    def score_fn(self, obs: Any) -> Any:
        """Eq. 11: minus the orientation error."""
        return -self.orientation_error(obs)
