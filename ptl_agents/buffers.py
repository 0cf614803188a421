"""The replay buffers of whole trajectories, importable together from here.

- :class:`~ptl_agents.trajectory_buffer.TrajectoryReplayBuffer`
  (:mod:`ptl_agents.trajectory_buffer`): SB3's ``ReplayBuffer`` plus trajectory
  bookkeeping (per-trajectory reward, final score, origin tag; whole-trajectory removal,
  copying and concatenation), written and read as ``.npz`` plain arrays
  (:mod:`ptl_agents.buffer_files`).
- :class:`~ptl_agents.priority_buffer.PriorityTrajectoryReplayBuffer`
  (:mod:`ptl_agents.priority_buffer`): the paper's prioritized selection of whole
  trajectories for transfer (Sec. III-C, eq. 1-4, Algorithm 1).

Both were defined here before they got modules of their own, and checkpoints name
their buffer class by this module's path (SB3 pickles ``replay_buffer_class``), so they
stay importable from it. Importing this module also loads both classes, which
``TrajectoryReplayBuffer.load_arrays`` needs to read a file of either kind.
"""

from __future__ import annotations

from ptl_agents.buffer_files import BUFFER_FORMAT
from ptl_agents.priority_buffer import (
    HAND_OBS_DIM,
    PRIORITY_FORMULAS,
    SELECTIONS,
    STANDARDIZED_EPS,
    PriorityTrajectoryReplayBuffer,
)
from ptl_agents.trajectory_buffer import TrajectoryReplayBuffer

__all__ = [
    "BUFFER_FORMAT",
    "HAND_OBS_DIM",
    "PRIORITY_FORMULAS",
    "SELECTIONS",
    "STANDARDIZED_EPS",
    "PriorityTrajectoryReplayBuffer",
    "TrajectoryReplayBuffer",
]
