"""ptl_agents: model-based agents (PDDM, Progressive Transfer Learning) with the SB3 interface.

Available so far: :class:`~ptl_agents.models.EnsembleDynamics` and
:class:`~ptl_agents.models.Normalizer`. ``PTLAgent`` is not implemented yet.
"""

from ptl_agents.models import EnsembleDynamics, Normalizer

__all__ = ["EnsembleDynamics", "Normalizer"]
