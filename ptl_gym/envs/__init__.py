"""The environments: :class:`BaodingEnv`, :class:`CubeEnv` and their base :class:`HandEnv`."""

from ptl_gym.envs.baoding import BaodingEnv
from ptl_gym.envs.base import HandEnv, HandSnapshot
from ptl_gym.envs.cube import CubeEnv

__all__ = ["BaodingEnv", "CubeEnv", "HandEnv", "HandSnapshot"]
