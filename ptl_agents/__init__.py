"""ptl_agents: model-based agents (PDDM, Progressive Transfer Learning) with the SB3 interface.

Available so far: :class:`~ptl_agents.models.EnsembleDynamics`,
:class:`~ptl_agents.models.Normalizer` and
:class:`~ptl_agents.exploration.VelocityExploration`. ``PTLAgent`` is not
implemented yet.
"""

from ptl_agents.exploration import VelocityExploration
from ptl_agents.models import EnsembleDynamics, Normalizer

__all__ = ["EnsembleDynamics", "Normalizer", "VelocityExploration"]
