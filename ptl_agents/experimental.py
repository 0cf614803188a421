"""Knobs without a measured gain, kept so that the benchmarks that measured them still run.

Each of these was tried on Baoding-Big and left off in every preset and in the shipped
agent, because no run showed it doing better than the preset it was added to
(docs/results.md says where each was measured). They are one group,
:class:`ExperimentalSettings`, given as ``PTLAgent(..., experimental={...})`` or
``--set experimental.<name>=value``; the package's ``__init__`` does not export it.
A knob that shows a gain moves to the group of its concept
(:mod:`ptl_agents.settings`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from ptl_agents.settings_base import Settings
from ptl_agents.settings_checks import SettingsError, flag, number, whole

#: The fields that are planning settings: :meth:`PTLAgent.set_planning` may change them.
PLANNING_FIELDS = (
    "drop_margin",
    "evaluation_drop_margin",
    "drop_risk_weight",
    "evaluation_drop_risk_weight",
)


@dataclasses.dataclass(frozen=True)
class ExperimentalSettings(Settings):
    """Knobs without a measured gain (all off by default: PDDM's behaviour).

    :param random_phase_in_steps: the random phase lasts ``n_random_rollouts *
        random_rollout_length`` steps, a dropped rollout restarting (PDDM's sampler);
        False counts rollouts, so early drops shorten it (the behaviour before
        2026-12-15).
    :param action_noise_correlation: with ``collection.action_noise`` s, the noise's
        correlation from one step to the next, rho in [0, 1): an Ornstein-Uhlenbeck
        (AR(1)) process ``x' = rho x + s sqrt(1 - rho^2) eps`` of steady std s,
        restarted at 0 each episode. 0: white Gaussian noise.
    :param shrink_perturb_every: k > 0: before the warm-started trainings numbered k,
        2k, ... the model's weights move a share ``shrink_perturb_mix`` of the way to a
        fresh initialization (shrink and perturb, Ash & Adams 2020); 0 never. Needs
        ``fitting.reinitialize_model=False``.
    :param shrink_perturb_mix: share of fresh weights mixed in, in (0, 1].
    :param loss_horizon: steps of the training loss: 1 is eq. 7; H > 1 also rolls the
        model open-loop through the next H - 1 transitions of each trajectory and
        charges every predicted step (a gradient step costs about H times as much).
    :param pre_drop_weight: weight in the model's loss of the transitions that end
        within ``drop_risk_lookahead`` steps of a real drop, against 1 for the others.
    :param drop_margin: the training planner's safety margin (m): a predicted ball (or
        cube) this far above the task's drop height already counts as dropped; needs a
        ``reward_fn`` with a ``drop_margin`` keyword (the ptl_gym tasks'). 0: the env's
        own reward.
    :param evaluation_drop_margin: the same for ``deterministic=True``; None: ``drop_margin``.
    :param drop_risk_weight: w > 0 learns a drop-risk classifier on the buffer's real
        drops at every training and adds ``-w * termination_penalty * p(drop within
        drop_risk_lookahead steps)`` per predicted state to the training planner's
        scores (:mod:`ptl_agents.drop_risk`).
    :param evaluation_drop_risk_weight: the same for ``deterministic=True``; None:
        ``drop_risk_weight``.
    :param drop_risk_lookahead: steps ahead within which a drop counts (5).
    :param drop_risk_classifier: keep a classifier whatever the weights (True), or
        none (False); None: one iff ``drop_risk_weight > 0``.
    """

    group: ClassVar[str] = "experimental"
    random_phase_in_steps: bool = True
    action_noise_correlation: float = 0.0
    shrink_perturb_every: int = 0
    shrink_perturb_mix: float = 0.2
    loss_horizon: int = 1
    pre_drop_weight: float = 1.0
    drop_margin: float = 0.0
    evaluation_drop_margin: float | None = None
    drop_risk_weight: float = 0.0
    evaluation_drop_risk_weight: float | None = None
    drop_risk_lookahead: int = 5
    drop_risk_classifier: bool | None = None

    def __post_init__(self) -> None:
        self._set(
            "random_phase_in_steps", flag("random_phase_in_steps", self.random_phase_in_steps)
        )
        self._set(
            "action_noise_correlation",
            number(
                "action_noise_correlation", self.action_noise_correlation, 0.0, 1.0, high_open=True
            ),
        )
        self._set(
            "shrink_perturb_every",
            whole("shrink_perturb_every", self.shrink_perturb_every, minimum=0),
        )
        self._set(
            "shrink_perturb_mix",
            number("shrink_perturb_mix", self.shrink_perturb_mix, 0.0, 1.0, low_open=True),
        )
        self._set("loss_horizon", whole("loss_horizon", self.loss_horizon))
        self._set(
            "pre_drop_weight",
            number(
                "pre_drop_weight",
                self.pre_drop_weight,
                low=0.0,
                low_open=True,
                what=" (1: every transition weighs the same)",
            ),
        )
        for name in ("drop_margin", "drop_risk_weight"):
            self._set(name, number(name, getattr(self, name), low=0.0))
        for name in ("evaluation_drop_margin", "evaluation_drop_risk_weight"):
            self._set(name, number(name, getattr(self, name), low=0.0, optional=True))
        self._set("drop_risk_lookahead", whole("drop_risk_lookahead", self.drop_risk_lookahead))
        self._set(
            "drop_risk_classifier",
            flag("drop_risk_classifier", self.drop_risk_classifier, optional=True),
        )
        if not self.has_drop_risk_classifier:
            for name in ("drop_risk_weight", "evaluation_drop_risk_weight"):
                if (getattr(self, name) or 0.0) > 0:
                    why = (
                        "drop_risk_classifier is False"
                        if self.drop_risk_classifier is False
                        else "none is learned at drop_risk_weight 0 (set "
                        "drop_risk_classifier=True to learn one for evaluation only)"
                    )
                    raise SettingsError(
                        f"{name}={getattr(self, name)} needs a drop-risk classifier, and {why}",
                        name,
                    )

    @property
    def has_drop_risk_classifier(self) -> bool:
        """Whether the agent learns a drop-risk classifier."""
        if self.drop_risk_classifier is None:
            return self.drop_risk_weight > 0
        return self.drop_risk_classifier

    def scoring(self, evaluation: bool = False) -> dict[str, Any]:
        """The drop terms a planner scores with (``deterministic=True`` if ``evaluation``)."""
        weight, margin = self.drop_risk_weight, self.drop_margin
        if evaluation:
            if self.evaluation_drop_risk_weight is not None:
                weight = self.evaluation_drop_risk_weight
            if self.evaluation_drop_margin is not None:
                margin = self.evaluation_drop_margin
        return {"drop_risk_weight": weight, "drop_margin": margin}


__all__ = ["PLANNING_FIELDS", "ExperimentalSettings"]
