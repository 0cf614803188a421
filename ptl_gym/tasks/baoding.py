"""Baoding balls: eq. 8 (reward) and eq. 9 (score) of the PTL paper, batched."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ptl_gym.tasks._array import as_float, euclidean_distance

N_HAND = 24
#: Observation layout (40): 24 hand joints, ball 1 pos/vel, ball 2 pos/vel, targets xy.
BALL1_POS = slice(24, 27)
BALL1_VEL = slice(27, 30)
BALL2_POS = slice(30, 33)
BALL2_VEL = slice(33, 36)
TARGET1_XY = slice(36, 38)
TARGET2_XY = slice(38, 40)
OBS_DIM = 40
WRIST_INDEX = 1  # WRJ0, the wrist's flexion joint


@dataclass(frozen=True)
class BaodingTask:
    """Constants and reward/score/termination of the Baoding task.

    Picklable and free of simulator state, so ``VecEnv.get_attr("task")`` can ship it.

    :param drop_heights: world height (m) of each ball's centre below which it has dropped.
    :param direction: ``"ccw"`` (targets turn with increasing angle) or ``"cw"``.
    :param period: control steps per revolution of the targets.
    """

    drop_heights: tuple[float, float]
    direction: str = "ccw"
    period: int = 60
    distance_weight: float = 5.0
    drop_penalty: float = 500.0
    wrist_penalty: float = 500.0
    wrist_threshold: float = 0.15
    #: Target ellipse in the palm frame (x across the palm, z towards the fingers), m.
    ellipse_center: tuple[float, float] = (0.005, 0.055)
    ellipse_radii: tuple[float, float] = (0.02, 0.036)
    start_angles: tuple[float, float] = (3 * math.pi / 4, -math.pi / 4)
    #: Paper's success thresholds: RT on the rollout's total reward, ST on the mean final score.
    reward_threshold: float = -20.0
    score_threshold: float = -0.02
    hand_obs_indices: tuple[int, ...] = field(default=tuple(range(N_HAND)))

    def __post_init__(self) -> None:
        if self.direction not in ("ccw", "cw"):
            raise ValueError(f"direction must be 'ccw' or 'cw', got {self.direction!r}")
        if int(self.period) != self.period or self.period < 1:
            raise ValueError(f"period must be a positive whole number of steps, got {self.period}")

    @property
    def sign(self) -> float:
        """+1 for counter-clockwise, -1 for clockwise."""
        return 1.0 if self.direction == "ccw" else -1.0

    # --- goals -----------------------------------------------------------------------
    def target_angles(self, step: int) -> np.ndarray:
        """Angles (rad) on the ellipse of the two targets after ``step`` control steps."""
        turned = self.sign * 2.0 * math.pi * step / self.period
        return np.asarray(self.start_angles) + turned

    def target_palm_xz(self, step: int) -> np.ndarray:
        """Palm-frame (x, z) of the two targets after ``step`` steps, shape (2, 2)."""
        angles = self.target_angles(step)
        cx, cz = self.ellipse_center
        rx, rz = self.ellipse_radii
        return np.stack([cx + rx * np.cos(angles), cz + rz * np.sin(angles)], axis=-1)

    def target_rotation(self, step: int) -> float:
        """Angle (rad) the targets have turned after ``step`` steps, in the commanded sense."""
        return 2.0 * math.pi * step / self.period

    # --- reward, score, termination --------------------------------------------------
    def distances(self, obs: Any) -> tuple[Any, Any]:
        """xy distance of each ball to its target."""
        d1 = euclidean_distance(obs[..., BALL1_POS][..., :2], obs[..., TARGET1_XY])
        d2 = euclidean_distance(obs[..., BALL2_POS][..., :2], obs[..., TARGET2_XY])
        return d1, d2

    def is_drop(self, obs: Any) -> Any:
        """True where either ball is below its drop height."""
        return (obs[..., BALL1_POS.start + 2] < self.drop_heights[0]) | (
            obs[..., BALL2_POS.start + 2] < self.drop_heights[1]
        )

    def is_wrist_too_high(self, obs: Any) -> Any:
        """True where the wrist (WRJ0) is lifted above the threshold."""
        return obs[..., WRIST_INDEX] > self.wrist_threshold

    def reward_terms(self, next_obs: Any) -> dict[str, Any]:
        """The four terms of eq. 8, each already weighted; their sum is the reward."""
        d1, d2 = self.distances(next_obs)
        return {
            "reward_distance_1": -self.distance_weight * d1,
            "reward_distance_2": -self.distance_weight * d2,
            "reward_drop": -self.drop_penalty * as_float(self.is_drop(next_obs)),
            "reward_wrist": -self.wrist_penalty * as_float(self.is_wrist_too_high(next_obs)),
        }

    def reward_fn(self, obs: Any, action: Any, next_obs: Any) -> tuple[Any, Any]:
        """Eq. 8 on the next observation, and whether the episode terminates (a drop)."""
        del obs, action  # the reward depends on the state reached only
        terms = self.reward_terms(next_obs)
        reward = (
            terms["reward_distance_1"]
            + terms["reward_distance_2"]
            + terms["reward_drop"]
            + terms["reward_wrist"]
        )
        return reward, self.is_drop(next_obs)

    def score_fn(self, obs: Any) -> Any:
        """Eq. 9: minus the summed xy distances of the balls to their targets."""
        d1, d2 = self.distances(obs)
        return -(d1 + d2)

    # --- rotation progress (numpy only: a diagnostic, not part of the reward) --------
    def ball_line_angle(self, obs: np.ndarray) -> np.ndarray:
        """World-frame angle of the line from ball 1 to ball 2."""
        delta = obs[..., BALL2_POS][..., :2] - obs[..., BALL1_POS][..., :2]
        return np.arctan2(delta[..., 1], delta[..., 0])

    def rotation_increment(self, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """Signed angle the ball line turned between two observations, commanded sense +."""
        turn = self.ball_line_angle(next_obs) - self.ball_line_angle(obs)
        wrapped = (turn + np.pi) % (2 * np.pi) - np.pi
        return self.sign * wrapped
