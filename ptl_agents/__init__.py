"""ptl_agents: model-based agents (PDDM, Progressive Transfer Learning) with the SB3 interface.

The agent arrives with the next issues; this package is a placeholder for now.
"""

__all__: list[str] = []
