"""The planner's settings group, and the evaluation planner that overlays it.

:class:`PlannerSettings` is the MPC planner ``learn()`` plans with (``planner=`` of
:class:`~ptl_agents.PTLAgent`). ``predict(..., deterministic=True)`` may plan with other
fields (``evaluation_planner=``): :func:`evaluation_settings` reads what is given for it,
a partial mapping overlaying the training planner's fields, and keeps the kind and
horizon the two modes share.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from typing import Any, ClassVar

from ptl_agents.settings_base import Settings
from ptl_agents.settings_checks import (
    SettingsError,
    choice,
    flag,
    keywords_of,
    mapping,
    number,
    whole,
)


@dataclasses.dataclass(frozen=True)
class PlannerSettings(Settings):
    """The sampling MPC planner (paper: MPPI) and how it scores candidates.

    :param kind: ``"mppi"`` (paper), ``"cem"`` or ``"random"``.
    :param horizon: planning horizon H (paper: 7).
    :param n_samples: candidate sequences N per step (paper: 700 Baoding, 1000 cube).
    :param kwargs: the planner class's own keywords, checked against its signature:
        MPPI ``kappa`` (20), ``sigma`` (0.9), ``beta`` (0.6), ``include_mean``,
        ``noise_exponent``, ``low_noise_fraction``, ``low_noise_scale``; CEM
        ``n_iterations``, ``n_elites``, ``sigma``, ``alpha``.
    :param risk_aversion: k of the score ``mean - k * std`` over the members' returns
        (0: the paper's mean).
    :param known_targets: score planned states against the targets the task knows
        exactly (Baoding: from the step and the predicted wrist), not the model's
        predicted targets; False scores the prediction (the paper's PDDM). No effect
        on a task without known targets (the cube).
    :param target_lead: None: the task's targets. A number (rad): targets that start
        this far ahead of where the balls have turned to and move at the task's pace,
        so balls that fell behind go on turning instead of making up the lost angle
        (Baoding). Needs ``known_targets``. The env's reward is unchanged.
    """

    group: ClassVar[str] = "planner"
    kind: str = "mppi"
    horizon: int = 7
    n_samples: int = 700
    kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    risk_aversion: float = 0.0
    known_targets: bool = True
    target_lead: float | None = None

    def __post_init__(self) -> None:
        from ptl_agents.planners import PLANNERS

        choice("kind", self.kind, tuple(PLANNERS))
        self._set("horizon", whole("horizon", self.horizon))
        self._set("n_samples", whole("n_samples", self.n_samples))
        kwargs = mapping("kwargs", self.kwargs)
        allowed = self.allowed_kwargs(self.kind)
        unknown = sorted(set(kwargs) - set(allowed))
        if unknown:
            raise SettingsError(
                f"kwargs has unknown keys {unknown} for planner kind {self.kind!r}; it "
                f"takes: {', '.join(allowed)}",
                f"kwargs.{unknown[0]}",
            )
        try:  # the planner class checks its own values: build one, tiny, and drop it
            PLANNERS[self.kind](1, self.horizon, self.n_samples, 0, **kwargs)
        except (TypeError, ValueError) as err:
            raise SettingsError(
                f"kwargs {kwargs} are not allowed for planner kind {self.kind!r}: {err}", "kwargs"
            ) from None
        self._set("kwargs", kwargs)
        self._set("risk_aversion", number("risk_aversion", self.risk_aversion, low=0.0))
        self._set("known_targets", flag("known_targets", self.known_targets))
        self._set(
            "target_lead",
            number(
                "target_lead",
                self.target_lead,
                low=0.0,
                optional=True,
                what=" (rad; None: the task's own targets)",
            ),
        )
        if self.target_lead is not None and not self.known_targets:
            raise SettingsError(
                f"target_lead={self.target_lead} leads the known targets, and known_targets "
                "is False (the planner scores the model's predicted targets); set "
                "known_targets=True or leave target_lead None",
                "target_lead",
            )

    @staticmethod
    def allowed_kwargs(kind: str) -> list[str]:
        """The ``kwargs`` a planner kind accepts (its class's keywords)."""
        from ptl_agents.planners import PLANNERS

        return keywords_of(PLANNERS[kind], ("action_dim", "horizon", "n_samples", "seed"))

    @property
    def builds_planner(self) -> tuple[Any, ...]:
        """What the planner object is built from (kind, horizon, N, kwargs); the other
        fields only change how candidates are scored."""
        return self.kind, self.horizon, self.n_samples, self.kwargs


def evaluation_settings(
    value: Any, planner: PlannerSettings, base: PlannerSettings | None = None
) -> PlannerSettings | None:
    """The evaluation planner from what was given for it: None (plan as training does),
    a :class:`PlannerSettings`, or a mapping of fields that overlays ``base`` (default:
    ``planner``, the training planner). One that equals ``planner`` is None. It plans
    with the training planner's kind and horizon (the warm-start state is shared
    between the two modes)."""
    if value is None:
        return None
    if isinstance(value, PlannerSettings):
        settings = value
    elif isinstance(value, Mapping):
        try:
            settings = (planner if base is None else base).overlay(value)
        except SettingsError as err:
            raise _renamed(err, "planner", "evaluation_planner") from None
    else:
        raise SettingsError(
            f"evaluation_planner must be None, a PlannerSettings or a mapping of planner "
            f"settings that overlays the training planner's, got {value!r}",
            "evaluation_planner",
        )
    for name in ("kind", "horizon"):
        if getattr(settings, name) != getattr(planner, name):
            raise SettingsError(
                f"evaluation_planner.{name} must be the training planner's "
                f"({getattr(planner, name)!r}: the two share the warm-start plan), got "
                f"{getattr(settings, name)!r}",
                f"evaluation_planner.{name}",
            )
    return None if settings == planner else settings


def _renamed(err: SettingsError, old: str, new: str) -> SettingsError:
    """``err`` of the group ``old`` as one of ``new`` (an overlay is checked as the group)."""
    pattern = re.compile(rf"(?<![\w.]){re.escape(old)}([.:])")
    message = pattern.sub(lambda m: f"{new}{m.group(1)}", str(err))
    key = None if err.key is None else pattern.sub(lambda m: f"{new}{m.group(1)}", err.key)
    return SettingsError(message, key)


__all__ = ["PlannerSettings", "evaluation_settings"]
