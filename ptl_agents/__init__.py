"""ptl_agents: model-based agents (PDDM, Progressive Transfer Learning) with the SB3 interface.

``PTLAgent`` is driven like any stable-baselines3 algorithm::

    agent = PTLAgent("MPCPolicy", env, **QUICK, seed=0)
    agent.learn(total_timesteps=TOTAL_TIMESTEPS["quick"])
    target = PTLAgent.transfer(agent, "PTL-Baoding-Small-v0", {"method": "ptl"})

Its settings come in groups (:mod:`ptl_agents.settings`): ``PTLAgent(..., planner=
{"n_samples": 300})`` or ``planner=PlannerSettings(n_samples=300)``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # for type checkers and editors; at run time the names load on first use
    from ptl_agents.buffers import PriorityTrajectoryReplayBuffer, TrajectoryReplayBuffer
    from ptl_agents.exploration import VelocityExploration
    from ptl_agents.ground_truth import GroundTruthPolicy, SimulatorDynamics
    from ptl_agents.layers import Normalizer
    from ptl_agents.metrics import EpisodeMetrics, evaluate_episodes, summarize
    from ptl_agents.models import EnsembleDynamics, pool_ensembles
    from ptl_agents.planners import CEMPlanner, MPPIPlanner, RandomShootingPlanner, make_planner
    from ptl_agents.policies import MPCPolicy
    from ptl_agents.presets import CPU, PAPER, PRESETS, QUICK, TINY, TOTAL_TIMESTEPS, get_preset
    from ptl_agents.progressive import ProgressiveDynamics, make_dynamics
    from ptl_agents.ptl import PTLAgent, merge_agents
    from ptl_agents.settings import (
        AgentSettings,
        CollectionSettings,
        FittingSettings,
        ModelSettings,
        PlannerSettings,
        TransferSettings,
    )

# Public name -> the submodule defining it. They are imported lazily (PEP 562) so that
# the ``ptl`` command, which lives in this package, starts without importing torch.
_EXPORTS: dict[str, str] = {
    "CPU": "presets",
    "PAPER": "presets",
    "PRESETS": "presets",
    "QUICK": "presets",
    "TINY": "presets",
    "TOTAL_TIMESTEPS": "presets",
    "get_preset": "presets",
    "CEMPlanner": "planners",
    "MPPIPlanner": "planners",
    "RandomShootingPlanner": "planners",
    "make_planner": "planners",
    "EnsembleDynamics": "models",
    "Normalizer": "models",
    "ProgressiveDynamics": "models",
    "make_dynamics": "models",
    "pool_ensembles": "models",
    "EpisodeMetrics": "metrics",
    "evaluate_episodes": "metrics",
    "summarize": "metrics",
    "GroundTruthPolicy": "ground_truth",
    "SimulatorDynamics": "ground_truth",
    "MPCPolicy": "policies",
    "PTLAgent": "ptl",
    "merge_agents": "ptl",
    "PriorityTrajectoryReplayBuffer": "buffers",
    "TrajectoryReplayBuffer": "buffers",
    "VelocityExploration": "exploration",
    # the settings groups (the experimental one is not exported: ptl_agents.experimental)
    "AgentSettings": "settings",
    "CollectionSettings": "settings",
    "FittingSettings": "settings",
    "ModelSettings": "settings",
    "PlannerSettings": "settings",
    "TransferSettings": "settings",
}

__all__ = [
    "AgentSettings",
    "CollectionSettings",
    "FittingSettings",
    "ModelSettings",
    "PlannerSettings",
    "TransferSettings",
    "CPU",
    "PAPER",
    "PRESETS",
    "QUICK",
    "TINY",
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
    "merge_agents",
    "pool_ensembles",
    "summarize",
]


def __getattr__(name: str) -> Any:
    """Import an exported name (or a submodule, as the eager imports used to) on first use."""
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value  # later lookups skip this function
        return value
    if name.startswith("__"):  # probes such as __wrapped__ are not submodules
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    try:
        return importlib.import_module(f"{__name__}.{name}")
    except ModuleNotFoundError as err:
        if err.name != f"{__name__}.{name}":
            raise  # the submodule exists but one of its own imports is missing
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
