"""ptl_gym: Baoding-balls and cube-reorientation tasks on a 24-DoF hand, for Gymnasium.

Importing the package registers the environment ids::

    import gymnasium as gym
    import ptl_gym  # noqa: F401  (or gym.make("ptl_gym:PTL-Baoding-Small-v0"))

    env = gym.make("PTL-Baoding-Small-v0")
"""

from __future__ import annotations

import os

# Offscreen rendering needs a GL backend chosen before mujoco is imported; on a
# machine without a display EGL is the one that works.
if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("MUJOCO_GL", "egl")

from gymnasium.envs.registration import register  # noqa: E402

from ptl_gym.envs.baoding import BIG_BALL_RADIUS, SMALL_BALL_RADIUS  # noqa: E402
from ptl_gym.envs.base import EPISODE_STEPS  # noqa: E402
from ptl_gym.envs.cube import BIG_CUBE_SIZE, SMALL_CUBE_SIZE  # noqa: E402

__version__ = "0.1.0"

#: The paper's reward thresholds RT (per rollout), passed to ``register``.
BAODING_REWARD_THRESHOLD = -20.0
CUBE_REWARD_THRESHOLD = -250.0

_BAODING = "ptl_gym.envs.baoding:BaodingEnv"
_CUBE = "ptl_gym.envs.cube:CubeEnv"

#: Every registered id and the keywords it fixes.
ENV_IDS: dict[str, tuple[str, dict]] = {
    "PTL-Baoding-v0": (_BAODING, {}),
    "PTL-Baoding-Big-v0": (_BAODING, {"ball_radii": (BIG_BALL_RADIUS, BIG_BALL_RADIUS)}),
    "PTL-Baoding-Small-v0": (_BAODING, {"ball_radii": (SMALL_BALL_RADIUS, SMALL_BALL_RADIUS)}),
    "PTL-Baoding-BigSmall-v0": (_BAODING, {"ball_radii": (BIG_BALL_RADIUS, SMALL_BALL_RADIUS)}),
    "PTL-Cube-v0": (_CUBE, {}),
    "PTL-Cube-Big-v0": (_CUBE, {"cube_size": BIG_CUBE_SIZE}),
    "PTL-Cube-Small-v0": (_CUBE, {"cube_size": SMALL_CUBE_SIZE}),
}

#: The ids with fixed sizes: the paper's source and target tasks.
SIZED_ENV_IDS: tuple[str, ...] = (
    "PTL-Baoding-Big-v0",
    "PTL-Baoding-Small-v0",
    "PTL-Baoding-BigSmall-v0",
    "PTL-Cube-Big-v0",
    "PTL-Cube-Small-v0",
)

for _env_id, (_entry_point, _kwargs) in ENV_IDS.items():
    register(
        id=_env_id,
        entry_point=_entry_point,
        kwargs=_kwargs,
        max_episode_steps=EPISODE_STEPS,
        reward_threshold=(
            BAODING_REWARD_THRESHOLD if _entry_point == _BAODING else CUBE_REWARD_THRESHOLD
        ),
    )

__all__ = ["ENV_IDS", "EPISODE_STEPS", "SIZED_ENV_IDS", "__version__"]
