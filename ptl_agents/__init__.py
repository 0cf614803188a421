"""ptl_agents: model-based agents (PDDM, Progressive Transfer Learning) with the SB3 interface.

``PTLAgent`` is driven like any stable-baselines3 algorithm::

    agent = PTLAgent("MPCPolicy", env, **QUICK, seed=0)
    agent.learn(total_timesteps=TOTAL_TIMESTEPS["quick"])
    target = PTLAgent.transfer(agent, "PTL-Baoding-Small-v0", method="ptl")
"""

from ptl_agents.buffers import PriorityTrajectoryReplayBuffer, TrajectoryReplayBuffer
from ptl_agents.exploration import VelocityExploration
from ptl_agents.ground_truth import GroundTruthPolicy, SimulatorDynamics
from ptl_agents.metrics import EpisodeMetrics, evaluate_episodes, summarize
from ptl_agents.models import EnsembleDynamics, Normalizer, ProgressiveDynamics, make_dynamics
from ptl_agents.planners import CEMPlanner, MPPIPlanner, RandomShootingPlanner, make_planner
from ptl_agents.policies import MPCPolicy
from ptl_agents.presets import CPU, PAPER, PRESETS, QUICK, TOTAL_TIMESTEPS, get_preset
from ptl_agents.ptl import PTLAgent

__all__ = [
    "CPU",
    "PAPER",
    "PRESETS",
    "QUICK",
    "TOTAL_TIMESTEPS",
    "CEMPlanner",
    "EnsembleDynamics",
    "EpisodeMetrics",
    "GroundTruthPolicy",
    "MPCPolicy",
    "MPPIPlanner",
    "Normalizer",
    "PTLAgent",
    "PriorityTrajectoryReplayBuffer",
    "ProgressiveDynamics",
    "RandomShootingPlanner",
    "SimulatorDynamics",
    "TrajectoryReplayBuffer",
    "VelocityExploration",
    "evaluate_episodes",
    "get_preset",
    "make_dynamics",
    "make_planner",
    "summarize",
]
