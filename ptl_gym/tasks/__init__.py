"""Task math: reward, score, termination and goals as pure batched array functions.

Every function here takes numpy arrays or torch tensors of any leading batch
shape (``obs[..., k]``) and returns the same kind, so the environment's ``step``
and a planner's batched rollouts call exactly the same code.
"""

from ptl_gym.tasks.baoding import BaodingTask
from ptl_gym.tasks.cube import CUBE_GOALS, CubeTask

__all__ = ["BaodingTask", "CubeTask", "CUBE_GOALS"]
