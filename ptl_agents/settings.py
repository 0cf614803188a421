"""The agent's settings, one typed group per concept, each checked in one place.

:class:`~ptl_agents.PTLAgent` takes its settings as these groups, each a frozen
dataclass or a plain dict of its fields (as SB3 takes ``policy_kwargs``)::

    PTLAgent("MPCPolicy", env, planner={"n_samples": 300, "kwargs": {"kappa": 10.0}},
             model=ModelSettings(ensemble_size=5))

- :class:`ModelSettings`: the ensemble dynamics model.
- :class:`FittingSettings`: how each training fits it.
- :class:`PlannerSettings`: the MPC planner; ``evaluation_planner`` (what
  ``predict(..., deterministic=True)`` plans with) is one too, and a partial dict given
  for it overlays the training planner's fields.
- :class:`CollectionSettings`: how the training data is collected.
- :class:`TransferSettings`: how :meth:`PTLAgent.transfer` builds a target.
- :class:`~ptl_agents.experimental.ExperimentalSettings`: knobs without a measured
  gain, kept so the benchmarks that measured them still run.

Every group checks its values in ``__post_init__`` and raises :class:`SettingsError`
(a ``ValueError``) naming the field and what it allows; :class:`AgentSettings` holds
all of them plus the top-level keywords and checks what spans groups. ``to_dict()``
gives plain values (YAML and JSON) and ``from_dict()`` reads them back. The CLI's
``--set group.field=value`` and the YAML configs are read against these definitions
(:mod:`ptl_agents.config`).

Checkpoints and configs written before the groups (flat keywords such as
``n_samples=300``) are read through :func:`regroup`, which maps each old keyword to its
dotted path (:data:`FLAT_KEYS`).

This module imports neither torch nor the envs at import time; the planner's and the
exploration's keywords are checked against their classes when a group is built.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import numbers
import re
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import numpy as np

#: Keys of a group that are mappings: a partial overlay merges them key by key.
_MAPPING_FIELDS = ("kwargs", "exploration_kwargs")


class SettingsError(ValueError):
    """A setting that is not allowed; ``key`` is its dotted path where known."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


# --- checks -------------------------------------------------------------------------------
def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def whole(name: str, value: Any, minimum: int = 1, optional: bool = False) -> int | None:
    """``value`` as an int >= ``minimum`` (None allowed if ``optional``)."""
    if optional and value is None:
        return None
    if not _is_number(value) or not math.isfinite(value) or int(value) != value:
        raise SettingsError(
            f"{name} must be a whole number >= {minimum}{' or None' if optional else ''}, "
            f"got {value!r}",
            name,
        )
    if value < minimum:
        raise SettingsError(f"{name} must be a whole number >= {minimum}, got {value!r}", name)
    return int(value)


def number(
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    optional: bool = False,
    what: str = "",
) -> float | None:
    """``value`` as a finite float in the given range (None allowed if ``optional``)."""
    if optional and value is None:
        return None
    ok = _is_number(value) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        if low is not None and high is not None:
            bounds = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
            allowed = f"number in {bounds}"
        elif low is not None:
            allowed = f"finite number {'>' if low_open else '>='} {low:g}"
        else:
            allowed = "finite number"
        none = " or None" if optional else ""
        raise SettingsError(f"{name} must be a {allowed}{none}{what}, got {value!r}", name)
    return float(value)


def choice(name: str, value: Any, choices: tuple, optional: bool = False) -> Any:
    """``value`` if it is one of ``choices`` (or None if ``optional``)."""
    if optional and value is None:
        return None
    if not isinstance(value, str) or value not in choices:
        none = " or None" if optional else ""
        raise SettingsError(f"{name} must be one of {list(choices)}{none}, got {value!r}", name)
    return value


def flag(name: str, value: Any, optional: bool = False) -> bool | None:
    """``value`` if it is a bool (or None if ``optional``)."""
    if optional and value is None:
        return None
    if not isinstance(value, (bool, np.bool_)):
        none = ", false or None" if optional else " or false"
        raise SettingsError(f"{name} must be true{none}, got {value!r}", name)
    return bool(value)


def mapping(name: str, value: Any) -> dict[str, Any]:
    """A copy of ``value`` if it is a mapping with string keys (None: empty)."""
    if value is None:
        return {}
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise SettingsError(f"{name} must be a mapping of names to values, got {value!r}", name)
    return dict(value)


def keywords_of(cls: type, skip: tuple[str, ...]) -> list[str]:
    """The keyword parameters of ``cls.__init__`` other than ``skip``."""
    parameters = inspect.signature(cls.__init__).parameters
    return [p for p in parameters if p not in ("self", *skip)]


def _plain(value: Any) -> Any:
    """A YAML/JSON value: tuples become lists, mappings plain dicts, groups their dicts."""
    if isinstance(value, Settings):
        return value.to_dict()
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


class Settings:
    """What every group shares: construction from a dict, ``to_dict``, overlays."""

    #: The group's name: its keyword of :class:`~ptl_agents.PTLAgent` and its config key.
    group: ClassVar[str] = ""

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]):
        """The group from a mapping of its fields (missing ones take their defaults)."""
        if not isinstance(data, Mapping):
            raise SettingsError(
                f"{cls.group} must be a mapping of its settings or a {cls.__name__}, got {data!r}",
                cls.group,
            )
        unknown = [k for k in data if k not in cls.field_names()]
        if unknown:
            key = unknown[0]
            raise SettingsError(
                f"unknown setting {cls.group}.{key}{_moved_hint(key, cls.group)}; "
                f"{cls.group} has: {', '.join(cls.field_names())}",
                f"{cls.group}.{key}",
            )
        try:
            return cls(**data)
        except SettingsError as err:
            raise _prefixed(err, cls.group) from None

    @classmethod
    def coerce(cls, value: Any):
        """``value`` as this group: an instance, a mapping of fields, or None (defaults)."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        return cls.from_dict(value)

    def to_dict(self) -> dict[str, Any]:
        """Every field as a plain value (lists for tuples), in definition order."""
        return {name: _plain(getattr(self, name)) for name in self.field_names()}

    def overlay(self, changes: Mapping[str, Any] | None):
        """A copy with ``changes`` (a mapping of fields) applied and checked; the mapping
        fields (a planner's ``kwargs``, ``exploration_kwargs``) merge key by key."""
        if not changes:
            return self
        if isinstance(changes, Settings):
            raise TypeError("overlay() takes a mapping of fields; use the instance itself")
        merged = self.to_dict()
        for key, value in changes.items():
            if key in _MAPPING_FIELDS and isinstance(value, Mapping) and key in merged:
                merged[key] = {**merged[key], **value}
            else:
                merged[key] = value
        return type(self).from_dict(merged)

    def changes_from(self, base: Settings) -> dict[str, Any]:
        """The fields where this group differs from ``base`` (for a mapping field, the
        keys whose values differ): what :meth:`overlay` on ``base`` needs to give it."""
        ours, theirs = self.to_dict(), base.to_dict()
        changes: dict[str, Any] = {}
        for key, value in ours.items():
            if key in _MAPPING_FIELDS and isinstance(value, dict):
                diff = {k: v for k, v in value.items() if theirs[key].get(k, _MISSING) != v}
                if diff:
                    changes[key] = diff
            elif value != theirs[key]:
                changes[key] = value
        return changes

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)  # frozen dataclasses normalize in __post_init__


_MISSING = object()


def _prefixed(err: SettingsError, group: str) -> SettingsError:
    """``err`` of a group's field, its key and message given the group's dotted path."""
    key = err.key
    if key is None:
        return SettingsError(f"{group}: {err}", group)
    if key.startswith(f"{group}."):
        return err
    message = str(err)
    head = key.split(".")[0]
    message = f"{group}.{message}" if message.startswith(head) else f"{group}: {message}"
    return SettingsError(message, f"{group}.{key}")


# --- the groups ---------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ModelSettings(Settings):
    """The dynamics model: an ensemble of MLPs predicting state changes (PDDM).

    :param ensemble_size: ensemble members E (paper: 3).
    :param net_arch: hidden layer widths of each member (paper: [250, 250]).
    :param weight_init: ``"xavier"`` (PDDM: Glorot-uniform weights, zero biases) or
        ``"torch"`` (``nn.Linear``'s default).
    :param normalizer_update: how each training updates the input/output normalizer:
        ``"refit"``, ``"preserve"`` (refit, and re-express warm-started weights so the
        model computes the same function) or ``"freeze"`` (keep the first fit, or the
        last fresh fit's); None: ``"refit"`` with ``fitting.reinitialize_model``, else
        ``"preserve"``.
    """

    group: ClassVar[str] = "model"
    ensemble_size: int = 3
    net_arch: tuple[int, ...] = (250, 250)
    weight_init: str = "xavier"
    normalizer_update: str | None = None

    def __post_init__(self) -> None:
        from ptl_agents.layers import WEIGHT_INITS
        from ptl_agents.models import NORMALIZER_UPDATES

        self._set("ensemble_size", whole("ensemble_size", self.ensemble_size))
        arch = self.net_arch
        if not isinstance(arch, (list, tuple, np.ndarray)) or len(arch) == 0:
            raise SettingsError(
                f"net_arch must be a non-empty list of layer widths >= 1, got {arch!r}",
                "net_arch",
            )
        self._set("net_arch", tuple(whole("net_arch", h) for h in arch))
        choice("weight_init", self.weight_init, WEIGHT_INITS)
        choice("normalizer_update", self.normalizer_update, NORMALIZER_UPDATES, optional=True)


@dataclasses.dataclass(frozen=True)
class FittingSettings(Settings):
    """How each training fits the model on the replay buffer (eq. 7).

    :param n_epochs: epochs per training (paper: 40).
    :param n_initial_epochs: epochs of the first training (after the random phase);
        None: ``n_epochs``.
    :param max_gradient_steps: cap on the gradient steps of one training; None: no cap.
    :param reinitialize_model: re-initialize the model (and optimizer) before each
        training, as PDDM does; False warm-starts from the last model.
    :param refit_every: k > 0: with a warm-started model, the trainings numbered k, 2k,
        ... (the first is 0) are fresh fits instead (re-initialized weights, refitted
        normalizer, a new optimizer at the learning-rate schedule's start,
        ``refit_epochs`` epochs of the whole buffer, no step cap), as
        :meth:`PTLAgent.refit_model` does after a run; 0 never refits.
    :param refit_epochs: epochs of each periodic fresh fit.
    :param train_noise: Gaussian noise added to each minibatch's observations, actions
        and state changes, as a fraction of each dimension's std (PDDM: 0.01).
    :param symmetry_augmentation: train on each transition and its images under the
        task's ``observation_symmetries`` (Baoding with equal balls: the ball swap).
    :param member_batches: ``"shared"`` (PDDM: every member trains on the same
        minibatches) or ``"independent"`` (each member shuffles the data on its own).
    """

    group: ClassVar[str] = "fitting"
    n_epochs: int = 40
    n_initial_epochs: int | None = None
    max_gradient_steps: int | None = None
    reinitialize_model: bool = True
    refit_every: int = 0
    refit_epochs: int = 40
    train_noise: float = 0.01
    symmetry_augmentation: bool = True
    member_batches: str = "shared"

    def __post_init__(self) -> None:
        from ptl_agents.models import MEMBER_BATCHES

        self._set("n_epochs", whole("n_epochs", self.n_epochs))
        self._set(
            "n_initial_epochs", whole("n_initial_epochs", self.n_initial_epochs, optional=True)
        )
        self._set(
            "max_gradient_steps",
            whole("max_gradient_steps", self.max_gradient_steps, optional=True),
        )
        self._set("reinitialize_model", flag("reinitialize_model", self.reinitialize_model))
        self._set("refit_every", whole("refit_every", self.refit_every, minimum=0))
        self._set("refit_epochs", whole("refit_epochs", self.refit_epochs))
        self._set("train_noise", number("train_noise", self.train_noise, low=0.0))
        self._set(
            "symmetry_augmentation", flag("symmetry_augmentation", self.symmetry_augmentation)
        )
        choice("member_batches", self.member_batches, MEMBER_BATCHES)
        if self.refit_every and self.reinitialize_model:
            raise SettingsError(
                "refit_every > 0 needs reinitialize_model=False: a model re-initialized at "
                "every training is always fresh",
                "refit_every",
            )

    @property
    def first_epochs(self) -> int:
        """Epochs of the first training (``n_initial_epochs``, else ``n_epochs``)."""
        return self.n_epochs if self.n_initial_epochs is None else self.n_initial_epochs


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


@dataclasses.dataclass(frozen=True)
class CollectionSettings(Settings):
    """How ``learn()`` collects its data (PTL paper Alg. 2).

    :param n_random_rollouts: random-exploration rollouts before the first training (100).
    :param random_rollout_length: steps of each random rollout (30); the random phase
        lasts ``n_random_rollouts * random_rollout_length`` steps.
    :param rollouts_per_iteration: MPC rollouts between two trainings (paper: 30).
    :param random_steps_per_iteration: random-exploration steps added to every
        iteration before its MPC rollouts (0).
    :param action_noise: the std of Gaussian noise added to the planned actions of the
        training rollouts (on [-1, 1], then clipped); evaluation and the random phase
        are never noised. None or 0: none (PDDM). An SB3 ``ActionNoise`` object goes to
        ``PTLAgent(action_noise=...)`` instead.
    :param exploration_kwargs: keywords of :class:`~ptl_agents.VelocityExploration`
        (``vel_min``, ``vel_max``, ``hold``), PDDM's random exploration.
    :param pre_drop_restarts: rollouts added to every iteration (before its MPC
        rollouts) that restart from a state the training rollouts passed through a few
        steps before one of their real drops, planning as training does for at most
        ``pre_drop_restart_steps`` steps (:mod:`ptl_agents.restarts`). Needs envs with
        ``snapshot()`` (the ``ptl_gym`` envs). 0: none (PDDM).
    :param pre_drop_lookback: ``(nearest, farthest)`` steps before a drop from which a
        restart may start, drawn uniformly.
    :param pre_drop_restart_steps: steps of a restart rollout at most.
    :param pre_drop_restart_noise: the std of the Gaussian noise on the restarts'
        executed actions, in place of ``action_noise``; None: the restarts explore as
        the training rollouts do.
    """

    group: ClassVar[str] = "collection"
    n_random_rollouts: int = 100
    random_rollout_length: int = 30
    rollouts_per_iteration: int = 30
    random_steps_per_iteration: int = 0
    action_noise: float | None = None
    exploration_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    pre_drop_restarts: int = 0
    pre_drop_lookback: tuple[int, int] = (3, 8)
    pre_drop_restart_steps: int = 15
    pre_drop_restart_noise: float | None = None

    def __post_init__(self) -> None:
        from ptl_agents.exploration import VelocityExploration
        from ptl_agents.restarts import check_lookback

        for name in ("n_random_rollouts", "random_steps_per_iteration", "pre_drop_restarts"):
            self._set(name, whole(name, getattr(self, name), minimum=0))
        for name in ("random_rollout_length", "rollouts_per_iteration", "pre_drop_restart_steps"):
            self._set(name, whole(name, getattr(self, name)))
        noise = number(
            "action_noise",
            self.action_noise,
            low=0.0,
            optional=True,
            what=" (the std on the [-1, 1] actions)",
        )
        self._set("action_noise", noise or None)  # 0: no noise
        kwargs = mapping("exploration_kwargs", self.exploration_kwargs)
        allowed = keywords_of(VelocityExploration, ("action_dim", "n_envs", "seed"))
        unknown = sorted(set(kwargs) - set(allowed))
        if unknown:
            raise SettingsError(
                f"exploration_kwargs has unknown keys {unknown}; allowed: {', '.join(allowed)}",
                f"exploration_kwargs.{unknown[0]}",
            )
        try:
            VelocityExploration(1, **kwargs)
        except (TypeError, ValueError) as err:
            raise SettingsError(
                f"exploration_kwargs {kwargs} are not allowed: {err}", "exploration_kwargs"
            ) from None
        self._set("exploration_kwargs", kwargs)
        try:
            self._set("pre_drop_lookback", check_lookback(self.pre_drop_lookback))
        except ValueError as err:
            raise SettingsError(str(err), "pre_drop_lookback") from None
        self._set(
            "pre_drop_restart_noise",
            number(
                "pre_drop_restart_noise",
                self.pre_drop_restart_noise,
                low=0.0,
                optional=True,
                what=" (None: the training noise)",
            ),
        )

    @property
    def random_phase_steps(self) -> int:
        """Steps of the random phase (``n_random_rollouts * random_rollout_length``)."""
        return self.n_random_rollouts * self.random_rollout_length


@dataclasses.dataclass(frozen=True)
class TransferSettings(Settings):
    """How :meth:`PTLAgent.transfer` builds a target from a source (paper Sec. III-C/D).

    :param method: how the target model is built: ``"ptl"``, ``"pnn"``, ``"pnn_v1"``
        (the frozen source column plus a new target column), ``"finetune"`` (the source
        weights, all trained) or ``"scratch"`` (random weights).
    :param selection: which source trajectories are kept: ``"priority"`` (Algorithm
        1), ``"uniform"`` or ``"none"`` (no source data).
    :param sample_ratio: share of source trajectories selected (paper: 0.1).
    :param source_removal_fraction: share of the selected source trajectories removed
        after each MPC iteration, lowest priority first (0 keeps them all).
    :param priority_formula: ``"paper"`` (eq. 1) or ``"standardized"``.
    :param lambda1: reward weight of eq. 1 (paper: 0.4).
    :param rho: probability spread of eq. 3 (paper: 0.1).
    """

    group: ClassVar[str] = "transfer"
    method: str = "ptl"
    selection: str = "priority"
    sample_ratio: float = 0.1
    source_removal_fraction: float = 0.05
    priority_formula: str = "paper"
    lambda1: float = 0.4
    rho: float = 0.1

    def __post_init__(self) -> None:
        from ptl_agents.buffers import PRIORITY_FORMULAS, SELECTIONS
        from ptl_agents.progressive import TRANSFER_METHODS

        choice("method", self.method, TRANSFER_METHODS)
        choice("selection", self.selection, SELECTIONS)
        self._set(
            "sample_ratio",
            number("sample_ratio", self.sample_ratio, low=0.0, high=1.0, low_open=True),
        )
        self._set(
            "source_removal_fraction",
            number("source_removal_fraction", self.source_removal_fraction, 0.0, 1.0),
        )
        choice("priority_formula", self.priority_formula, PRIORITY_FORMULAS)
        self._set("lambda1", number("lambda1", self.lambda1, 0.0, 1.0))
        self._set("rho", number("rho", self.rho, 0.0, 1.0, high_open=True))


#: What a transfer sets in the source's settings unless the call gives them: a
#: re-initialized or periodically reset target model would throw the transferred
#: weights away.
TRANSFER_RESETS: dict[str, dict[str, Any]] = {
    "fitting": {"reinitialize_model": False, "refit_every": 0},
    "experimental": {"shrink_perturb_every": 0},
}


def _experimental_default() -> Any:
    from ptl_agents.experimental import ExperimentalSettings

    return ExperimentalSettings()


def group_classes() -> dict[str, type[Settings]]:
    """The groups of :class:`AgentSettings` by keyword (``evaluation_planner`` is a
    :class:`PlannerSettings` too)."""
    from ptl_agents.experimental import ExperimentalSettings

    return {
        "model": ModelSettings,
        "fitting": FittingSettings,
        "planner": PlannerSettings,
        "evaluation_planner": PlannerSettings,
        "collection": CollectionSettings,
        "experimental": ExperimentalSettings,
    }


@dataclasses.dataclass(frozen=True)
class AgentSettings(Settings):
    """Everything a :class:`~ptl_agents.PTLAgent` is configured with, checked together.

    The groups may be given as mappings of their fields (missing fields take their
    defaults); ``evaluation_planner`` as a mapping overlays ``planner``. What spans
    groups is checked here. ``PTLAgent.settings()`` returns one; a transfer keeps it.

    :param learning_rate: Adam's learning rate (paper: 1e-3) or an SB3 schedule.
    :param batch_size: model minibatch size (paper: 512).
    :param buffer_size: replay capacity in steps (per env).
    :param precision: ``"float32"``, ``"bfloat16"`` or ``"auto"`` (the model's matmuls).
    :param termination_penalty: planner penalty per step after a predicted
        termination; None: the task's ``drop_penalty`` (else the terminating step's
        reward is repeated).
    """

    group: ClassVar[str] = ""
    learning_rate: float | Callable[[float], float] = 1e-3
    batch_size: int = 512
    buffer_size: int = 200_000
    precision: str = "float32"
    termination_penalty: float | None = None
    model: ModelSettings = dataclasses.field(default_factory=ModelSettings)
    fitting: FittingSettings = dataclasses.field(default_factory=FittingSettings)
    planner: PlannerSettings = dataclasses.field(default_factory=PlannerSettings)
    evaluation_planner: PlannerSettings | None = None
    collection: CollectionSettings = dataclasses.field(default_factory=CollectionSettings)
    experimental: Any = dataclasses.field(default_factory=_experimental_default)

    def __post_init__(self) -> None:
        from ptl_agents.precision import PRECISIONS

        if not callable(self.learning_rate):
            self._set(
                "learning_rate",
                number(
                    "learning_rate",
                    self.learning_rate,
                    low=0.0,
                    low_open=True,
                    what=" or a schedule",
                ),
            )
        self._set("batch_size", whole("batch_size", self.batch_size))
        self._set("buffer_size", whole("buffer_size", self.buffer_size))
        choice("precision", self.precision, PRECISIONS)
        self._set(
            "termination_penalty",
            number(
                "termination_penalty",
                self.termination_penalty,
                optional=True,
                what=" (None: the task's drop penalty)",
            ),
        )
        for name, cls in group_classes().items():
            if name != "evaluation_planner":
                self._set(name, cls.coerce(getattr(self, name)))
        self._set("evaluation_planner", evaluation_settings(self.evaluation_planner, self.planner))
        # what spans groups
        experimental, fitting = self.experimental, self.fitting
        if experimental.shrink_perturb_every and fitting.reinitialize_model:
            raise SettingsError(
                "experimental.shrink_perturb_every > 0 needs fitting.reinitialize_model=False: "
                "a model re-initialized at every training is always fresh",
                "experimental.shrink_perturb_every",
            )
        if experimental.action_noise_correlation and not self.collection.action_noise:
            raise SettingsError(
                "experimental.action_noise_correlation > 0 needs a collection.action_noise > 0 "
                "(the std of the correlated noise)",
                "experimental.action_noise_correlation",
            )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> AgentSettings:
        if not isinstance(data, Mapping):
            raise SettingsError(f"the settings must be a mapping, got {data!r}")
        unknown = [k for k in data if k not in cls.field_names()]
        if unknown:
            key = unknown[0]
            raise SettingsError(
                f"unknown setting {key}{_moved_hint(key)}; the settings are: "
                f"{', '.join(cls.field_names())}",
                key,
            )
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        """Plain values; a schedule ``learning_rate`` stays the callable it is."""
        data = super().to_dict()
        data["learning_rate"] = self.learning_rate  # a number, or a schedule
        return data

    def groups(self) -> dict[str, Any]:
        """The groups by keyword (``evaluation_planner`` may be None)."""
        names = ("model", "fitting", "planner", "evaluation_planner", "collection", "experimental")
        return {name: getattr(self, name) for name in names}

    @property
    def evaluation(self) -> PlannerSettings:
        """What ``deterministic=True`` plans with: the evaluation planner, else the planner."""
        return self.planner if self.evaluation_planner is None else self.evaluation_planner


# --- the flat keywords of before 2026-12-23 (before the groups) ----------------------------
#: Each flat :class:`~ptl_agents.PTLAgent` keyword (and CLI key) of before the groups ->
#: its dotted path now. :func:`regroup` reads old checkpoints, registry entries and
#: saved configs through it; the CLI names the new path for an old key.
FLAT_KEYS: dict[str, str] = {
    "planner": "planner.kind",
    "horizon": "planner.horizon",
    "n_samples": "planner.n_samples",
    "planner_kwargs": "planner.kwargs",
    "risk_aversion": "planner.risk_aversion",
    "known_targets": "planner.known_targets",
    "target_lead": "planner.target_lead",
    "deterministic_planning": "evaluation_planner",
    "ensemble_size": "model.ensemble_size",
    "net_arch": "model.net_arch",
    "weight_init": "model.weight_init",
    "normalizer_update": "model.normalizer_update",
    "n_epochs": "fitting.n_epochs",
    "n_initial_epochs": "fitting.n_initial_epochs",
    "max_gradient_steps": "fitting.max_gradient_steps",
    "reinitialize_model": "fitting.reinitialize_model",
    "refit_every": "fitting.refit_every",
    "refit_epochs": "fitting.refit_epochs",
    "train_noise": "fitting.train_noise",
    "symmetry_augmentation": "fitting.symmetry_augmentation",
    "member_batches": "fitting.member_batches",
    "n_random_rollouts": "collection.n_random_rollouts",
    "random_rollout_length": "collection.random_rollout_length",
    "rollouts_per_iteration": "collection.rollouts_per_iteration",
    "random_steps_per_iteration": "collection.random_steps_per_iteration",
    "action_noise": "collection.action_noise",
    "exploration_kwargs": "collection.exploration_kwargs",
    "pre_drop_restarts": "collection.pre_drop_restarts",
    "pre_drop_lookback": "collection.pre_drop_lookback",
    "pre_drop_restart_steps": "collection.pre_drop_restart_steps",
    "pre_drop_restart_noise": "collection.pre_drop_restart_noise",
    "random_phase_in_steps": "experimental.random_phase_in_steps",
    "action_noise_correlation": "experimental.action_noise_correlation",
    "shrink_perturb_every": "experimental.shrink_perturb_every",
    "shrink_perturb_mix": "experimental.shrink_perturb_mix",
    "loss_horizon": "experimental.loss_horizon",
    "pre_drop_weight": "experimental.pre_drop_weight",
    "drop_margin": "experimental.drop_margin",
    "drop_risk_weight": "experimental.drop_risk_weight",
    "drop_risk_lookahead": "experimental.drop_risk_lookahead",
    "drop_risk_classifier": "experimental.drop_risk_classifier",
}
#: The keys of the old ``deterministic_planning`` overlay -> their dotted paths now.
FLAT_EVALUATION_KEYS: dict[str, str] = {
    "n_samples": "evaluation_planner.n_samples",
    "planner_kwargs": "evaluation_planner.kwargs",
    "risk_aversion": "evaluation_planner.risk_aversion",
    "target_lead": "evaluation_planner.target_lead",
    "drop_risk_weight": "experimental.evaluation_drop_risk_weight",
    "drop_margin": "experimental.evaluation_drop_margin",
}
#: Flat settings that no longer exist -> the value at which they did nothing. An old
#: checkpoint or config that set one to another value is refused (it would describe an
#: agent this code cannot build); at that value it loads.
REMOVED: dict[str, Any] = {}
#: The top-level keywords that kept their names.
TOP_LEVEL_KEYS = ("learning_rate", "batch_size", "buffer_size", "precision", "termination_penalty")


def _moved_hint(key: str, group: str | None = None) -> str:
    """`` (now planner.n_samples)`` for an old flat key, else ''."""
    path = FLAT_KEYS.get(key)
    if path is not None and path.split(".")[0] != group:
        return f" (the settings are grouped now: {key} is {path})"
    return ""


def regroup(flat: Mapping[str, Any]) -> dict[str, Any]:
    """Flat keywords of before the groups as the grouped mapping they mean now.

    Keys that kept their names (``learning_rate``, ..., and keys that are groups already)
    pass through; an old ``deterministic_planning`` overlay becomes a partial
    ``evaluation_planner`` (and the experimental evaluation drop terms). Values are not
    checked here: build :class:`AgentSettings` from the result to check them.

    :raises SettingsError: a key of :data:`REMOVED` set to another value than its own.
    """
    grouped: dict[str, Any] = {}

    def put(path: str, value: Any) -> None:
        head, _, rest = path.partition(".")
        if not rest:
            grouped[head] = value
        else:
            target = grouped.setdefault(head, {})
            if target is None:
                target = grouped[head] = {}
            target[rest] = value

    for key, value in flat.items():
        if key in REMOVED:
            if value != REMOVED[key]:
                raise SettingsError(
                    f"{key}={value!r}: this setting no longer exists (only its default "
                    f"{REMOVED[key]!r}, which changed nothing, can be read)",
                    key,
                )
            continue
        if key == "deterministic_planning":
            overlay = dict(value or {})
            if overlay:
                grouped.setdefault("evaluation_planner", {})
            for name, item in overlay.items():
                put(FLAT_EVALUATION_KEYS.get(name, f"evaluation_planner.{name}"), item)
        elif key in FLAT_KEYS and not (key == "planner" and isinstance(value, Mapping)):
            put(FLAT_KEYS[key], value)
        elif isinstance(value, Mapping) and key in grouped and isinstance(grouped[key], dict):
            grouped[key].update(value)
        else:
            grouped[key] = value
    return grouped


def flat_key_error(key: str) -> str | None:
    """The message for an old flat key (``n_samples``): where it is now, or None."""
    if key in FLAT_KEYS:
        return (
            f"{key} is now {FLAT_KEYS[key]} (the settings are grouped by concept: "
            f"model, fitting, planner, evaluation_planner, collection, experimental)"
        )
    if key in REMOVED:
        return f"{key} no longer exists"
    return None


__all__ = [
    "AgentSettings",
    "CollectionSettings",
    "FittingSettings",
    "ModelSettings",
    "PlannerSettings",
    "Settings",
    "SettingsError",
    "TransferSettings",
    "evaluation_settings",
    "regroup",
]
