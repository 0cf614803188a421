"""MPCPolicy: a learned ensemble dynamics model plus a sampling planner, as an SB3 policy.

``predict`` follows SB3's contract (single or vectorized observations, returns
``(actions, state)``). The ``state`` it returns is each env's warm-start mean
action sequence, an array of shape (n_envs, horizon, action_dim): pass it back
on the next call. Rows whose ``episode_start`` is True start from zeros, and a
change of batch size starts every row afresh.

The planner works in [-1, 1]. For a ``Box`` action space with other bounds the
policy sets ``squash_output`` and maps actions with SB3's ``unscale_action``;
``reward_fn`` always sees actions in the env's own units.
"""

from __future__ import annotations

import functools
import inspect
import math
import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule

from ptl_agents.drop_risk import DropRiskClassifier, check_lookahead
from ptl_agents.models import make_dynamics
from ptl_agents.planners import RewardFn, StateCorrection, make_planner, rollout_returns
from ptl_agents.precision import check_precision, resolve_precision


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _check_nonnegative(name: str, value: Any) -> None:
    if not _is_number(value) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


def _check_n_samples(value: Any) -> None:
    if not _is_number(value) or int(value) != value or value < 1:
        raise ValueError(f"n_samples must be a whole number >= 1, got {value!r}")


#: The settings :meth:`MPCPolicy.set_planning` changes, and ``deterministic_planning`` may hold.
PLANNING_KEYS = (
    "n_samples", "planner_kwargs", "risk_aversion", "drop_risk_weight", "drop_margin",
    "target_lead",
)  # fmt: skip


def check_target_lead(value: Any) -> float | None:
    """``target_lead`` checked: None (the task's targets) or a finite number >= 0 (rad)."""
    if value is None:
        return None
    if not _is_number(value) or not math.isfinite(value) or value < 0:
        raise ValueError(
            f"target_lead must be None (the task's own targets) or a finite number >= 0 "
            f"(rad), got {value!r}"
        )
    return float(value)


def check_planning(planning: dict[str, Any] | None) -> dict[str, Any]:
    """A checked copy of planning settings (keys of :data:`PLANNING_KEYS`); ``{}`` for None."""
    if planning is None:
        return {}
    if not isinstance(planning, dict):
        raise TypeError(f"planning settings must be a dict, got {planning!r}")
    unknown = sorted(set(planning) - set(PLANNING_KEYS))
    if unknown:
        raise ValueError(f"planning settings take {PLANNING_KEYS}; got unknown keys {unknown}")
    checked: dict[str, Any] = {}
    samples, kwargs, risk, drop_risk, margin = (
        planning.get(k)
        for k in ("n_samples", "planner_kwargs", "risk_aversion", "drop_risk_weight", "drop_margin")
    )
    if "target_lead" in planning:  # None is a setting here: the task's own targets
        checked["target_lead"] = check_target_lead(planning["target_lead"])
    if samples is not None:
        _check_n_samples(samples)
        checked["n_samples"] = int(samples)
    if risk is not None:
        _check_nonnegative("risk_aversion", risk)
        checked["risk_aversion"] = float(risk)
    if drop_risk is not None:
        _check_nonnegative("drop_risk_weight", drop_risk)
        checked["drop_risk_weight"] = float(drop_risk)
    if margin is not None:
        _check_nonnegative("drop_margin", margin)
        checked["drop_margin"] = float(margin)
    if kwargs is not None:
        if not isinstance(kwargs, dict):
            raise TypeError(f"planner_kwargs must be a dict, got {kwargs!r}")
        if kwargs:
            checked["planner_kwargs"] = dict(kwargs)
    return checked


def accepts_keyword(function: Any, name: str) -> bool:
    """Whether ``function`` takes the keyword ``name`` (or any keyword)."""
    try:
        parameters = inspect.signature(function).parameters.values()
    except (TypeError, ValueError):  # a callable without a signature
        return False
    return any(p.name == name or p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters)


def accepts_drop_margin(reward_fn: Any) -> bool:
    """Whether ``reward_fn`` takes the ``drop_margin`` keyword (the ptl_gym tasks' do)."""
    return accepts_keyword(reward_fn, "drop_margin")


#: ``target_lead``'s "leave it as it is" in :meth:`MPCPolicy.set_planning` and
#: :meth:`MPCPolicy.predicted_returns`, where None is a setting (the task's targets).
KEEP = "keep"


def _is_unit_box(space: spaces.Box) -> bool:
    return bool(np.all(space.low == -1.0) and np.all(space.high == 1.0))


def warm_start_means(
    state: Any, episode_start: Any, n_envs: int, horizon: int, action_dim: int
) -> np.ndarray:
    """Each env's warm-start mean (n_envs, horizon, action_dim) for the next plan.

    ``state`` as ``predict`` returned it; rows whose ``episode_start`` is True, or all
    rows if ``state`` is missing or of another shape, start from zeros.
    """
    expected = (n_envs, horizon, action_dim)
    if state is None or np.shape(state) != expected:
        return np.zeros(expected, dtype=np.float32)
    state = np.array(state, dtype=np.float32)
    if episode_start is not None:
        starts = np.asarray(episode_start, dtype=bool).reshape(-1)
        if starts.size != n_envs:
            raise ValueError(f"episode_start has {starts.size} entries for {n_envs} observations")
        state[starts] = 0.0
    return state


class MPCPolicy(BasePolicy):
    """Model-predictive control with a learned ensemble (PDDM's controller).

    :param observation_space: a flat ``Box``.
    :param action_space: a flat ``Box``.
    :param lr_schedule: learning rate schedule of the model's optimizer (SB3).
    :param reward_fn: batched ``reward_fn(obs, action, next_obs)`` returning ``reward``
        or ``(reward, terminated)``, on torch tensors of any leading shape.
    :param ensemble_size: ensemble members E.
    :param net_arch: hidden layer sizes of each member.
    :param planner: ``"mppi"``, ``"cem"`` or ``"random"``.
    :param horizon: planning horizon H.
    :param n_samples: candidate sequences N per env and step.
    :param planner_kwargs: extra planner parameters (MPPI: ``kappa``, ``sigma``, ``beta``;
        CEM: ``n_elites``, ``n_iterations``, ``sigma``, ``alpha``).
    :param termination_penalty: per-step penalty after a predicted termination (PDDM);
        ``None`` repeats the terminating step's reward.
    :param planner_seed: seed of the planner's generator.
    :param model_method: the dynamics model's build: ``"scratch"`` or ``"finetune"``
        (a plain ensemble), ``"ptl"``, ``"pnn"`` or ``"pnn_v1"`` (a progressive model
        whose source column is filled in by :meth:`PTLAgent.transfer` or loading).
    :param optimizer_class: optimizer of the model (paper: Adam).
    :param optimizer_kwargs: its extra keywords.
    :param precision: ``"float32"``, ``"bfloat16"`` (the model's matmuls in bfloat16;
        states, rewards and weights float32) or ``"auto"`` (bfloat16 where the hardware
        has native bfloat16 matmuls); see :mod:`ptl_agents.precision`.
    :param weight_init: the model's initialization, ``"torch"`` or ``"xavier"`` (PDDM).
    :param state_correction: exact quantities written into predicted states before
        scoring (see :func:`~ptl_agents.planners.rollout_returns`); the agent sets the
        task's known targets here.
    :param risk_aversion: scores candidates by ``mean - k * std`` of the members' returns.
    :param drop_risk_weight: w > 0 adds ``-w * termination_penalty * p(drop soon)`` for
        every predicted state, p from a classifier learned on the buffer's real drops
        (:mod:`ptl_agents.drop_risk`); 0 (default) has no classifier.
    :param drop_margin: the planner's safety margin (m): a predicted object this far
        above the task's drop height already counts as dropped (the penalty, and the
        termination penalty after it). Gives the planner about a step more warning of
        a fall than the drop height itself; needs a ``reward_fn`` with a
        ``drop_margin`` keyword, as the ptl_gym tasks'. 0 (default): the task's
        reward as the env computes it.
    :param target_lead: None (default): score against the task's targets. A number
        (rad): against targets that start this far ahead of where the balls have
        turned to and move at the task's pace, so that balls that fell behind go on
        turning from where they are instead of making up the lost angle (Baoding:
        :meth:`ptl_gym.tasks.BaodingTask.known_target_states`). Needs a
        ``state_correction`` with a ``lead`` keyword (the agent's known targets);
        without a ``state_correction`` (a task without known targets, as the cube) it
        has no effect, as ``known_targets`` has none there.
    :param drop_risk_lookahead: steps ahead within which a drop counts as "soon".
    :param drop_risk_classifier: keep a classifier even at ``drop_risk_weight=0`` (an
        agent trained with one and set to plan without it keeps it, so a later weight
        > 0 uses it again); None: a classifier iff ``drop_risk_weight > 0``.
    :param deterministic_planning: settings that replace the ones above when planning
        with ``deterministic=True`` (evaluation and deployment): ``n_samples``,
        ``planner_kwargs`` (merged into ``planner_kwargs``), ``risk_aversion``,
        ``drop_risk_weight``, ``drop_margin`` and ``target_lead``. Training rollouts plan with
        ``deterministic=False`` and keep the others, so an agent can explore in training
        and play safe when evaluated.
        ``None``: the same settings.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        reward_fn: RewardFn,
        ensemble_size: int = 3,
        net_arch: Sequence[int] = (250, 250),
        planner: str = "mppi",
        horizon: int = 7,
        n_samples: int = 700,
        planner_kwargs: dict[str, Any] | None = None,
        termination_penalty: float | None = None,
        planner_seed: int | None = None,
        model_method: str = "scratch",
        optimizer_class: type[torch.optim.Optimizer] = torch.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        precision: str = "float32",
        weight_init: str = "torch",
        state_correction: StateCorrection | None = None,
        risk_aversion: float = 0.0,
        drop_risk_weight: float = 0.0,
        drop_risk_lookahead: int = 5,
        drop_risk_classifier: bool | None = None,
        deterministic_planning: dict[str, Any] | None = None,
        drop_margin: float = 0.0,
        target_lead: float | None = None,
    ) -> None:
        check_precision(precision)
        target_lead = check_target_lead(target_lead)
        _check_nonnegative("risk_aversion", risk_aversion)
        _check_nonnegative("drop_risk_weight", drop_risk_weight)
        _check_nonnegative("drop_margin", drop_margin)
        has_classifier = (
            drop_risk_weight > 0 if drop_risk_classifier is None else bool(drop_risk_classifier)
        )
        if state_correction is not None and not callable(state_correction):
            raise TypeError(f"state_correction must be callable, got {state_correction!r}")
        for name, space in (("observation", observation_space), ("action", action_space)):
            if not isinstance(space, spaces.Box) or len(space.shape) != 1:
                raise ValueError(f"MPCPolicy needs a flat Box {name} space, got {space}")
        if not callable(reward_fn):
            raise TypeError(f"reward_fn must be callable, got {reward_fn!r}")
        super().__init__(
            observation_space,
            action_space,
            normalize_images=False,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=not _is_unit_box(action_space),
        )
        self.reward_fn = reward_fn
        self.ensemble_size, self.net_arch = int(ensemble_size), [int(h) for h in net_arch]
        self.planner_name, self.horizon, self.n_samples = planner, int(horizon), int(n_samples)
        self.planner_kwargs = dict(planner_kwargs or {})
        self.termination_penalty = termination_penalty
        self.planner_seed = planner_seed
        self.obs_dim, self.action_dim = observation_space.shape[0], action_space.shape[0]
        self.model_method = model_method
        self.precision = precision
        self.weight_init = weight_init
        self.state_correction = state_correction
        self.risk_aversion = float(risk_aversion)
        self.drop_risk_weight = float(drop_risk_weight)
        self.drop_risk_lookahead = int(drop_risk_lookahead)
        self.drop_margin = float(drop_margin)
        self.target_lead = target_lead
        #: The learned drop-risk classifier (see ``drop_risk_classifier``), else None.
        self.drop_risk = (
            DropRiskClassifier(observation_space.shape[0], lookahead=drop_risk_lookahead)
            if has_classifier
            else None
        )
        self._check_supported_planning({
            "drop_risk_weight": self.drop_risk_weight, "drop_margin": self.drop_margin,
            "target_lead": self.target_lead,
        })  # fmt: skip
        #: Set once the classifier has been fitted on data with drops (saved).
        self.register_buffer("drop_risk_fitted", torch.zeros((), dtype=torch.bool))
        self.dynamics = make_dynamics(
            model_method, self.obs_dim, self.action_dim, self.ensemble_size, self.net_arch,
            weight_init,
        )  # fmt: skip
        self.planner = make_planner(
            planner, self.action_dim, self.horizon, self.n_samples, planner_seed,
            **self.planner_kwargs,
        )  # fmt: skip
        self.deterministic_planning = self._check_supported_planning(
            check_planning(deterministic_planning)
        )
        self._deterministic_planner = self._make_deterministic_planner(
            self.planner, self.planner_kwargs, self.n_samples, self.deterministic_planning
        )
        low = torch.as_tensor(action_space.low, dtype=torch.float32)
        high = torch.as_tensor(action_space.high, dtype=torch.float32)
        self.register_buffer("action_low", low, persistent=False)
        self.register_buffer("action_high", high, persistent=False)
        self.reset_optimizer(lr_schedule(1))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            reward_fn=self.reward_fn,
            ensemble_size=self.ensemble_size,
            net_arch=self.net_arch,
            planner=self.planner_name,
            horizon=self.horizon,
            n_samples=self.n_samples,
            planner_kwargs=self.planner_kwargs,
            termination_penalty=self.termination_penalty,
            planner_seed=self.planner_seed,
            model_method=self.model_method,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            precision=self.precision,
            weight_init=self.weight_init,
            state_correction=self.state_correction,
            risk_aversion=self.risk_aversion,
            drop_risk_weight=self.drop_risk_weight,
            drop_risk_lookahead=self.drop_risk_lookahead,
            drop_risk_classifier=self.drop_risk is not None,
            deterministic_planning=self.deterministic_planning,
            drop_margin=self.drop_margin,
            target_lead=self.target_lead,
        )
        return data

    @property
    def compute_dtype(self) -> torch.dtype:
        """The dtype of the model's matmuls (``precision`` resolved on this device)."""
        return resolve_precision(self.precision, self.device)

    def set_precision(self, precision: str) -> None:
        """Plan and train in another precision from now on (the weights are unchanged)."""
        self.precision = check_precision(precision)

    def set_planning(
        self,
        n_samples: int | None = None,
        planner_kwargs: dict[str, Any] | None = None,
        risk_aversion: float | None = None,
        deterministic_only: bool = False,
        drop_risk_weight: float | None = None,
        drop_margin: float | None = None,
        target_lead: float | None | str = KEEP,
    ) -> None:
        """Plan with other settings from now on; the model is unchanged.

        :param n_samples: candidate sequences N per step.
        :param planner_kwargs: planner keywords merged into the current ones
            (MPPI: ``sigma``, ``kappa``, ``beta``, ``noise_exponent``, ``include_mean``).
        :param risk_aversion: k of ``mean - k * std`` over the members' returns.
        :param deterministic_only: change only what ``deterministic=True`` plans with
            (``deterministic_planning``). Otherwise the settings given apply in both
            modes: they leave ``deterministic_planning``, which keeps its other keys.
        :param drop_risk_weight: the learned drop risk's weight (0: plan without it);
            > 0 needs the agent's classifier (trained with ``drop_risk_weight > 0``).
        :param drop_margin: the planner's safety margin (m) on the drop height.
        :param target_lead: the lead (rad) of the planned targets over the balls, or
            None for the task's own targets; ``"keep"`` (default) leaves it.
        """
        settings = {"n_samples": n_samples, "planner_kwargs": planner_kwargs,
                    "risk_aversion": risk_aversion, "drop_risk_weight": drop_risk_weight,
                    "drop_margin": drop_margin}  # fmt: skip
        if not (isinstance(target_lead, str) and target_lead == KEEP):
            settings["target_lead"] = target_lead
        given = self._check_supported_planning(check_planning(settings))
        overlay = {**self.deterministic_planning}
        base_kwargs, base_samples = dict(self.planner_kwargs), self.n_samples
        base_risk, base_drop_risk = self.risk_aversion, self.drop_risk_weight
        base_margin, base_lead = self.drop_margin, self.target_lead
        if deterministic_only:
            overlay.update({k: v for k, v in given.items() if k != "planner_kwargs"})
            if "planner_kwargs" in given:
                overlay["planner_kwargs"] = {
                    **overlay.get("planner_kwargs", {}),
                    **given["planner_kwargs"],
                }
        else:
            base_kwargs.update(given.get("planner_kwargs", {}))
            base_samples = given.get("n_samples", base_samples)
            base_risk = given.get("risk_aversion", base_risk)
            base_drop_risk = given.get("drop_risk_weight", base_drop_risk)
            base_margin = given.get("drop_margin", base_margin)
            base_lead = given.get("target_lead", base_lead)
            for key in ("n_samples", "risk_aversion", "drop_risk_weight", "drop_margin",
                        "target_lead"):  # fmt: skip
                if key in given:
                    overlay.pop(key, None)
            left = {
                k: v for k, v in overlay.pop("planner_kwargs", {}).items()
                if k not in given.get("planner_kwargs", {})
            }  # fmt: skip
            if left:
                overlay["planner_kwargs"] = left
        # Both planners are built before anything changes, so bad keywords leave the
        # policy as it was; the old planner's seed (random when planner_seed is None)
        # keeps the deterministic noise.
        planner = make_planner(self.planner_name, self.action_dim, self.horizon, base_samples,
                               self.planner.seed, **base_kwargs)  # fmt: skip
        planner.to(self.device)
        planner.load_state_dict(self.planner.state_dict())  # the noise stream goes on
        deterministic = self._make_deterministic_planner(
            planner, base_kwargs, base_samples, overlay
        )
        planner.deterministic_episode = self.planner.deterministic_episode
        self.planner, self.planner_kwargs, self.n_samples = planner, base_kwargs, base_samples
        self.risk_aversion, self.deterministic_planning = base_risk, overlay
        self.drop_risk_weight, self.drop_margin = base_drop_risk, base_margin
        self.target_lead = base_lead
        self._deterministic_planner = deterministic

    def _check_supported_planning(self, planning: dict[str, Any]) -> dict[str, Any]:
        if planning.get("drop_risk_weight", 0.0) > 0 and self.drop_risk is None:
            raise ValueError(
                f"drop_risk_weight={planning['drop_risk_weight']} needs a drop-risk "
                "classifier, and this policy has none (drop_risk_weight=0 at build, or "
                "drop_risk_classifier=False); only 0 is allowed"
            )
        if planning.get("drop_margin", 0.0) > 0 and not accepts_drop_margin(self.reward_fn):
            raise ValueError(
                f"drop_margin={planning['drop_margin']} needs a reward_fn with a "
                "drop_margin keyword (as the ptl_gym tasks' reward_fn), and this one "
                f"({self.reward_fn!r}) has none; only 0 is allowed"
            )
        if (
            planning.get("target_lead") is not None
            and self.state_correction is not None
            and not accepts_keyword(self.state_correction, "lead")
        ):
            raise ValueError(
                f"target_lead={planning['target_lead']} needs a state_correction with a "
                f"lead keyword (as the Baoding task's known_target_states), and "
                f"{self.state_correction!r} has none; only None is allowed"
            )
        return planning

    def set_deterministic_planning(self, planning: dict[str, Any] | None) -> None:
        """Replace what ``deterministic=True`` plans with (None: the training settings)."""
        checked = self._check_supported_planning(check_planning(planning))
        deterministic = self._make_deterministic_planner(
            self.planner, self.planner_kwargs, self.n_samples, checked
        )  # built first: bad keywords leave the policy as it was
        self.deterministic_planning, self._deterministic_planner = checked, deterministic

    def evaluation_scoring(self) -> dict[str, float]:
        """The ``predicted_returns`` keywords that ``deterministic=True`` scores with."""
        overlay = self.deterministic_planning or {}
        return {
            "risk_aversion": overlay.get("risk_aversion", self.risk_aversion),
            "drop_risk_weight": overlay.get("drop_risk_weight", self.drop_risk_weight),
            "drop_margin": overlay.get("drop_margin", self.drop_margin),
            "target_lead": overlay.get("target_lead", self.target_lead),
        }

    def evaluation_planner_kwargs(self) -> dict[str, Any]:
        """The planner keywords that ``deterministic=True`` plans with."""
        overlay = (self.deterministic_planning or {}).get("planner_kwargs", {})
        return {**self.planner_kwargs, **overlay}

    def _make_deterministic_planner(
        self, planner: Any, kwargs: dict[str, Any], n_samples: int, overlay: dict[str, Any]
    ) -> list[Any]:
        # In a list, not an attribute: a planner attribute would be a submodule, and its
        # buffers would change the saved state_dict. Empty: plan with ``planner``.
        if "n_samples" not in overlay and not overlay.get("planner_kwargs"):
            return []
        deterministic = make_planner(
            self.planner_name, self.action_dim, self.horizon,
            overlay.get("n_samples", n_samples), planner.seed,
            **{**kwargs, **overlay.get("planner_kwargs", {})},
        )  # fmt: skip
        return [deterministic]

    def reset_optimizer(self, learning_rate: float) -> None:
        """A fresh optimizer over the model's trainable parameters.

        Adam and AdamW use their fused kernel unless ``optimizer_kwargs`` says otherwise:
        one call per step instead of several per parameter, about 10 % of a training
        step at the paper's sizes.
        """
        kwargs = dict(self.optimizer_kwargs)
        if self.optimizer_class in (torch.optim.Adam, torch.optim.AdamW):
            kwargs.setdefault("fused", True)
        self.optimizer = self.optimizer_class(
            self.dynamics.trainable_parameters(), lr=learning_rate, **kwargs
        )
        if self.drop_risk is not None:
            self.drop_risk_optimizer = torch.optim.Adam(self.drop_risk.parameters(), lr=1e-3)

    def add_drop_risk_classifier(self, lookahead: int | None = None) -> DropRiskClassifier:
        """A new, unfitted drop-risk classifier in place of the policy's (if any).

        For a model trained without one: :meth:`PTLAgent.fit_drop_risk` fits it on the
        replay buffer afterwards. The planning weight stays as it is (0: unused).

        :param lookahead: steps ahead within which a drop counts; None: the policy's.
        """
        lookahead = check_lookahead(self.drop_risk_lookahead if lookahead is None else lookahead)
        classifier = DropRiskClassifier(self.obs_dim, lookahead=lookahead)
        self.drop_risk = classifier.to(self.device)
        self.drop_risk_lookahead = lookahead
        self.drop_risk_optimizer = torch.optim.Adam(self.drop_risk.parameters(), lr=1e-3)
        self.drop_risk_fitted.fill_(False)
        return self.drop_risk

    # --- planning ----------------------------------------------------------------------
    def _env_reward(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        drop_margin: float = 0.0,
    ):
        if self.squash_output:
            action = self.action_low + (action + 1.0) * 0.5 * (self.action_high - self.action_low)
        if drop_margin > 0:
            return self.reward_fn(obs, action, next_obs, drop_margin=drop_margin)
        return self.reward_fn(obs, action, next_obs)  # user reward_fns need no keyword

    def predicted_returns(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        risk_aversion: float | None = None,
        drop_risk_weight: float | None = None,
        drop_margin: float | None = None,
        target_lead: float | None | str = KEEP,
    ) -> torch.Tensor:
        """Model-predicted returns (B, N) of candidate sequences (B, N, H, A) in [-1, 1].

        :param risk_aversion: k of ``mean - k * std``; None: the policy's ``risk_aversion``.
        :param drop_risk_weight: the drop risk's weight; None: the policy's.
        :param drop_margin: the safety margin on the drop height; None: the policy's.
        :param target_lead: the planned targets' lead (rad) over the balls, None for
            the task's targets; ``"keep"``: the policy's.
        """
        self.dynamics.compute_dtype = self.compute_dtype
        risk = self.risk_aversion if risk_aversion is None else risk_aversion
        weight = self.drop_risk_weight if drop_risk_weight is None else drop_risk_weight
        penalty = None
        if weight > 0 and self.drop_risk is not None and bool(self.drop_risk_fitted):
            penalty = functools.partial(self._drop_risk_penalty, weight=weight)
        margin = self.drop_margin if drop_margin is None else drop_margin
        reward = functools.partial(self._env_reward, drop_margin=margin)
        keep = isinstance(target_lead, str) and target_lead == KEEP
        lead = self.target_lead if keep else check_target_lead(target_lead)
        correction = self.state_correction
        if lead is not None and correction is not None:  # no known targets: nothing to lead
            self._check_supported_planning({"target_lead": lead})
            correction = functools.partial(correction, lead=lead)
        return rollout_returns(
            self.dynamics, reward, obs, actions, self.ensemble_size,
            self.termination_penalty, correction, risk, penalty,
        )  # fmt: skip

    def _drop_risk_penalty(self, states: torch.Tensor, weight: float) -> torch.Tensor:
        return -weight * float(self.termination_penalty or 1.0) * self.drop_risk(states)

    def initial_state(self, n_envs: int) -> np.ndarray:
        """The warm-start state of ``n_envs`` envs at an episode start (zero means)."""
        return np.zeros((n_envs, self.horizon, self.action_dim), dtype=np.float32)

    def _warm_start(self, state: Any, episode_start: Any, n_envs: int) -> np.ndarray:
        return warm_start_means(state, episode_start, n_envs, self.horizon, self.action_dim)

    @torch.no_grad()
    def plan(
        self,
        obs: torch.Tensor,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[torch.Tensor, np.ndarray]:
        """Actions in [-1, 1] (B, A) for observations (B, obs_dim), and the new state."""
        obs = obs.to(device=self.device, dtype=torch.float32)
        mean = self._warm_start(state, episode_start, obs.shape[0])
        mean_t = torch.as_tensor(mean, device=self.device)
        planner, evaluate = self.planner, self.predicted_returns
        if deterministic and self.deterministic_planning:
            if self._deterministic_planner:
                planner = self._deterministic_planner[0].to(self.device)
                planner.deterministic_episode = self.planner.deterministic_episode
            evaluate = functools.partial(self.predicted_returns, **self.evaluation_scoring())
        actions, new_mean = planner.plan(obs, mean_t, evaluate, deterministic=deterministic)
        return actions, new_mean.cpu().numpy()

    def _predict(self, observation: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        actions, _ = self.plan(observation, None, None, deterministic)
        return actions

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """SB3's ``predict``; ``state`` is the per-env warm-start mean (see the module doc)."""
        self.set_training_mode(False)
        if (
            isinstance(observation, tuple)
            and len(observation) == 2
            and isinstance(observation[1], dict)
        ):
            raise ValueError(
                "You have passed a tuple to predict() instead of a numpy array: you are "
                "probably mixing Gym API with SB3 VecEnv API: `obs, info = env.reset()` "
                "(Gym) vs `obs = vec_env.reset()` (SB3 VecEnv). Pass `obs` only."
            )
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        if not torch.isfinite(obs_tensor).all():
            raise ValueError("the observation passed to predict() contains NaN or inf")
        actions, new_state = self.plan(obs_tensor, state, episode_start, deterministic)
        actions = actions.cpu().numpy().reshape((-1, *self.action_space.shape))
        if self.squash_output:
            actions = self.unscale_action(actions)
        else:
            actions = np.clip(actions, self.action_space.low, self.action_space.high)
        if not vectorized_env:
            actions = actions.squeeze(axis=0)
        return actions, new_state
