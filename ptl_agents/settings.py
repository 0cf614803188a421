"""The agent's settings, one typed group per concept, each checked in one place.

:class:`~ptl_agents.PTLAgent` takes its settings as these groups, each a frozen
dataclass or a plain dict of its fields (as SB3 takes ``policy_kwargs``)::

    PTLAgent("MPCPolicy", env, planner={"n_samples": 300, "kwargs": {"kappa": 10.0}},
             model=ModelSettings(ensemble_size=5))

- :class:`ModelSettings`: the ensemble dynamics model.
- :class:`FittingSettings`: how each training fits it.
- :class:`~ptl_agents.planner_settings.PlannerSettings`: the MPC planner;
  ``evaluation_planner`` (what ``predict(..., deterministic=True)`` plans with) is one
  too, and a partial dict given for it overlays the training planner's fields
  (:mod:`ptl_agents.planner_settings`).
- :class:`CollectionSettings`: how the training data is collected.
- :class:`TransferSettings`: how :meth:`PTLAgent.transfer` builds a target.
- :class:`~ptl_agents.experimental.ExperimentalSettings`: knobs without a measured
  gain, kept so the benchmarks that measured them still run.

Every group checks its values in ``__post_init__`` and raises
:class:`~ptl_agents.settings_checks.SettingsError` (a ``ValueError``) naming the field
and what it allows (:mod:`ptl_agents.settings_checks`); what the groups share is
:class:`~ptl_agents.settings_base.Settings`. :class:`AgentSettings` holds all of them
plus the top-level keywords and checks what spans groups. ``to_dict()`` gives plain
values (YAML and JSON) and ``from_dict()`` reads them back. The CLI's
``--set group.field=value`` and the YAML configs are read against these definitions
(:mod:`ptl_agents.config`).

Checkpoints and configs written before the groups (flat keywords such as
``n_samples=300``) are read through :func:`~ptl_agents.legacy_settings.regroup`, which
maps each old keyword to its dotted path (:mod:`ptl_agents.legacy_settings`).

The names of those modules are importable from this one too, where they were defined
before; this module, like them, imports neither torch nor the envs at import time: the
keywords and values that torch-backed classes (planners, models, transfer methods)
allow are looked up when a group is built.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from ptl_agents.experimental import ExperimentalSettings
from ptl_agents.exploration import VelocityExploration
from ptl_agents.legacy_settings import (  # noqa: F401  (re-exported: their old import path)
    FLAT_EVALUATION_KEYS,
    FLAT_KEYS,
    REMOVED,
    TOP_LEVEL_KEYS,
    flat_key_error,
    moved_hint,
    regroup,
)
from ptl_agents.planner_settings import PlannerSettings, evaluation_settings
from ptl_agents.restarts import check_lookback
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
    :param source_members: the source ensemble's members the target is built on, in
        this order (None: all of them). Of a pooled source (``ptl merge``), ``(0, 1,
        2)`` is its first run: a progressive target over the whole 6-member
        ``baoding-big`` plans and trains with 12 columns, about five times slower per
        env step (docs/transfer.md). The source data is unaffected.
    """

    group: ClassVar[str] = "transfer"
    method: str = "ptl"
    selection: str = "priority"
    sample_ratio: float = 0.1
    source_removal_fraction: float = 0.05
    priority_formula: str = "paper"
    lambda1: float = 0.4
    rho: float = 0.1
    source_members: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        from ptl_agents.priority_buffer import PRIORITY_FORMULAS, SELECTIONS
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
        members = self.source_members
        if members is not None:
            if isinstance(members, (str, bytes)) or not isinstance(members, Sequence | np.ndarray):
                raise SettingsError(
                    f"source_members must be a list of member indices or None, got {members!r}",
                    "source_members",
                )
            members = tuple(whole("source_members", k, minimum=0) for k in members)
            if not members or len(set(members)) != len(members):
                raise SettingsError(
                    f"source_members must be distinct member indices, at least one, got "
                    f"{list(members)}",
                    "source_members",
                )
            self._set("source_members", members)


#: What a transfer sets in the source's settings unless the call gives them: a
#: re-initialized or periodically reset target model would throw the transferred
#: weights away.
TRANSFER_RESETS: dict[str, dict[str, Any]] = {
    "fitting": {"reinitialize_model": False, "refit_every": 0},
    "experimental": {"shrink_perturb_every": 0},
}


def group_classes() -> dict[str, type[Settings]]:
    """The groups of :class:`AgentSettings` by keyword (``evaluation_planner`` is a
    :class:`PlannerSettings` too)."""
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
    experimental: Any = dataclasses.field(default_factory=ExperimentalSettings)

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
                f"unknown setting {key}{moved_hint(key)}; the settings are: "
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
