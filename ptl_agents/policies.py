"""MPCPolicy: a learned ensemble dynamics model plus a sampling planner, as an SB3 policy.

``predict`` follows SB3's contract (single or vectorized observations, returns
``(actions, state)``). The ``state`` it returns is each env's warm-start mean
action sequence, an array of shape (n_envs, horizon, action_dim): pass it back
on the next call. Rows whose ``episode_start`` is True start from zeros, and a
change of batch size starts every row afresh.

The planner works in [-1, 1]. For a ``Box`` action space with other bounds the
policy sets ``squash_output`` and maps actions with SB3's ``unscale_action``;
``reward_fn`` always sees actions in the env's own units.

Its settings are the agent's groups (:mod:`ptl_agents.settings`): the model's, the
planner's, the evaluation planner's and the experimental drop terms, given as the
settings objects or their dicts; the policy checks only what needs its task (a
``reward_fn`` with a ``drop_margin`` keyword, known targets that take a lead).
"""

from __future__ import annotations

import functools
import inspect
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule

from ptl_agents.drop_risk import DropRiskClassifier, check_lookahead
from ptl_agents.experimental import ExperimentalSettings
from ptl_agents.planners import RewardFn, StateCorrection, make_planner, rollout_returns
from ptl_agents.precision import check_precision, resolve_precision
from ptl_agents.progressive import make_dynamics
from ptl_agents.settings import ModelSettings, PlannerSettings, evaluation_settings, number


def check_target_lead(value: Any) -> float | None:
    """``target_lead`` checked: None (the task's targets) or a finite number >= 0 (rad)."""
    return number("target_lead", value, low=0.0, optional=True,
                  what=" (rad; None: the task's own targets)")  # fmt: skip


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


#: ``target_lead``'s "leave it as it is" in :meth:`MPCPolicy.predicted_returns`, where
#: None is a setting (the task's targets).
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
    :param model: the ensemble (:class:`~ptl_agents.settings.ModelSettings` or its dict).
    :param planner: what training rollouts (``deterministic=False``) plan with
        (:class:`~ptl_agents.settings.PlannerSettings` or its dict).
    :param evaluation_planner: what ``deterministic=True`` (evaluation, deployment)
        plans with: a ``PlannerSettings``, a dict overlaying ``planner``'s fields, or
        None (the same as training), so an agent can explore in training and play
        safe when evaluated.
    :param experimental: the experimental drop terms (the learned drop risk, the drop
        margin), :class:`~ptl_agents.experimental.ExperimentalSettings` or its dict.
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
    :param state_correction: exact quantities written into predicted states before
        scoring where a planner has ``known_targets`` (see
        :func:`~ptl_agents.planners.rollout_returns`); the agent sets the task's known
        targets here. A planner's ``target_lead`` needs one with a ``lead`` keyword.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        reward_fn: RewardFn,
        model: ModelSettings | dict[str, Any] | None = None,
        planner: PlannerSettings | dict[str, Any] | None = None,
        evaluation_planner: PlannerSettings | dict[str, Any] | None = None,
        experimental: ExperimentalSettings | dict[str, Any] | None = None,
        termination_penalty: float | None = None,
        planner_seed: int | None = None,
        model_method: str = "scratch",
        optimizer_class: type[torch.optim.Optimizer] = torch.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        precision: str = "float32",
        state_correction: StateCorrection | None = None,
    ) -> None:
        check_precision(precision)
        model = ModelSettings.coerce(model)
        planner = PlannerSettings.coerce(planner)
        evaluation = evaluation_settings(evaluation_planner, planner)
        experimental = ExperimentalSettings.coerce(experimental)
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
        self.model_settings = model
        self.termination_penalty = termination_penalty
        self.planner_seed = planner_seed
        self.obs_dim, self.action_dim = observation_space.shape[0], action_space.shape[0]
        self.model_method = model_method
        self.precision = precision
        self.state_correction = state_correction
        #: The learned drop-risk classifier (``experimental.drop_risk_classifier``), else None.
        self.drop_risk = (
            DropRiskClassifier(self.obs_dim, lookahead=experimental.drop_risk_lookahead)
            if experimental.has_drop_risk_classifier
            else None
        )
        #: Set once the classifier has been fitted on data with drops (saved).
        self.register_buffer("drop_risk_fitted", torch.zeros((), dtype=torch.bool))
        self.dynamics = make_dynamics(
            model_method, self.obs_dim, self.action_dim, model.ensemble_size,
            list(model.net_arch), model.weight_init,
        )  # fmt: skip
        self.planner_settings = planner
        self.evaluation_planner: PlannerSettings | None = None
        self.experimental = experimental
        self.planner = make_planner(
            planner.kind, self.action_dim, planner.horizon, planner.n_samples, planner_seed,
            **planner.kwargs,
        )  # fmt: skip
        self._check_supported(planner, evaluation, experimental)
        self.evaluation_planner = evaluation
        self._deterministic_planner = self._make_deterministic_planner(
            self.planner, planner, evaluation
        )
        low = torch.as_tensor(action_space.low, dtype=torch.float32)
        high = torch.as_tensor(action_space.high, dtype=torch.float32)
        self.register_buffer("action_low", low, persistent=False)
        self.register_buffer("action_high", high, persistent=False)
        self.reset_optimizer(lr_schedule(1))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        evaluation = self.evaluation_planner
        data.update(
            reward_fn=self.reward_fn,
            model=self.model_settings.to_dict(),
            planner=self.planner_settings.to_dict(),
            evaluation_planner=None if evaluation is None else evaluation.to_dict(),
            experimental=self.experimental.to_dict(),
            termination_penalty=self.termination_penalty,
            planner_seed=self.planner_seed,
            model_method=self.model_method,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            precision=self.precision,
            state_correction=self.state_correction,
        )
        return data

    # --- the settings, read-only -------------------------------------------------------
    @property
    def ensemble_size(self) -> int:
        """Members of the ensemble (``model.ensemble_size``)."""
        return self.model_settings.ensemble_size

    @property
    def horizon(self) -> int:
        """The planning horizon H (both planners share it)."""
        return self.planner_settings.horizon

    @property
    def planner_name(self) -> str:
        """The planner's kind (``"mppi"``, ``"cem"``, ``"random"``)."""
        return self.planner_settings.kind

    @property
    def n_samples(self) -> int:
        """Candidates N of the training planner."""
        return self.planner_settings.n_samples

    @property
    def risk_aversion(self) -> float:
        return self.planner_settings.risk_aversion

    @property
    def target_lead(self) -> float | None:
        return self.planner_settings.target_lead

    @property
    def drop_risk_weight(self) -> float:
        return self.experimental.drop_risk_weight

    @property
    def drop_margin(self) -> float:
        return self.experimental.drop_margin

    @property
    def drop_risk_lookahead(self) -> int:
        return self.experimental.drop_risk_lookahead

    @property
    def compute_dtype(self) -> torch.dtype:
        """The dtype of the model's matmuls (``precision`` resolved on this device)."""
        return resolve_precision(self.precision, self.device)

    def set_precision(self, precision: str) -> None:
        """Plan and train in another precision from now on (the weights are unchanged)."""
        self.precision = check_precision(precision)

    def set_ensemble_size(self, size: int) -> None:
        """Record that ``self.dynamics`` now has ``size`` members (a merged ensemble)."""
        self.model_settings = self.model_settings.overlay({"ensemble_size": size})

    def set_planning(
        self,
        planner: PlannerSettings,
        evaluation_planner: PlannerSettings | None,
        experimental: ExperimentalSettings,
    ) -> None:
        """Plan with these settings from now on; the model is unchanged.

        The kind and horizon stay; the new planners are built before anything changes,
        so settings this policy cannot plan with leave it as it was. The training
        planner's noise stream goes on where it was.
        """
        planner = PlannerSettings.coerce(planner)
        evaluation = evaluation_settings(evaluation_planner, planner)
        experimental = ExperimentalSettings.coerce(experimental)
        for name in ("kind", "horizon"):
            if getattr(planner, name) != getattr(self.planner_settings, name):
                raise ValueError(
                    f"the planner's {name} ({getattr(self.planner_settings, name)!r}) cannot "
                    f"change on a built agent, got {getattr(planner, name)!r}"
                )
        if experimental.has_drop_risk_classifier != (self.drop_risk is not None):
            experimental = experimental.overlay(
                {"drop_risk_classifier": self.drop_risk is not None}
            )  # the classifier is the model's: it stays as it is (checked here)
        self._check_supported(planner, evaluation, experimental)
        built = self.planner
        if planner.builds_planner != self.planner_settings.builds_planner:
            # the old planner's seed (random when planner_seed is None) keeps the noise
            built = make_planner(
                planner.kind, self.action_dim, planner.horizon, planner.n_samples,
                self.planner.seed, **planner.kwargs,
            )  # fmt: skip
            built.to(self.device)
            built.load_state_dict(self.planner.state_dict())  # the noise stream goes on
            built.deterministic_episode = self.planner.deterministic_episode
        deterministic = self._make_deterministic_planner(built, planner, evaluation)
        self.planner, self.planner_settings = built, planner
        self.evaluation_planner, self.experimental = evaluation, experimental
        self._deterministic_planner = deterministic

    def _check_supported(
        self,
        planner: PlannerSettings,
        evaluation: PlannerSettings | None,
        experimental: ExperimentalSettings,
    ) -> None:
        """What the settings need of this policy's task and classifier."""
        weights = [experimental.scoring(False)["drop_risk_weight"],
                   experimental.scoring(True)["drop_risk_weight"]]  # fmt: skip
        if max(weights) > 0 and self.drop_risk is None:
            raise ValueError(
                f"drop_risk_weight={max(weights)} needs a drop-risk classifier, and this "
                "policy has none (it was built with drop_risk_weight=0 or "
                "drop_risk_classifier=False); only 0 is allowed"
            )
        margins = [experimental.scoring(False)["drop_margin"],
                   experimental.scoring(True)["drop_margin"]]  # fmt: skip
        if max(margins) > 0 and not accepts_drop_margin(self.reward_fn):
            raise ValueError(
                f"drop_margin={max(margins)} needs a reward_fn with a drop_margin keyword "
                f"(as the ptl_gym tasks' reward_fn), and this one ({self.reward_fn!r}) has "
                f"none; only 0 is allowed"
            )
        for settings in (planner, evaluation):
            lead = None if settings is None else settings.target_lead
            if (
                lead is not None
                and self.state_correction is not None
                and not accepts_keyword(self.state_correction, "lead")
            ):
                raise ValueError(
                    f"target_lead={lead} needs a state_correction with a lead keyword (as "
                    f"the Baoding task's known_target_states), and {self.state_correction!r} "
                    f"has none; only None is allowed"
                )

    @property
    def evaluation(self) -> PlannerSettings:
        """What ``deterministic=True`` plans with (the training planner if no other)."""
        return self.planner_settings if self.evaluation_planner is None else self.evaluation_planner

    def scoring(self, deterministic: bool = False) -> dict[str, Any]:
        """The :meth:`predicted_returns` keywords the planner of a mode scores with."""
        settings = self.evaluation if deterministic else self.planner_settings
        return {
            "risk_aversion": settings.risk_aversion,
            **self.experimental.scoring(deterministic),
            "target_lead": settings.target_lead,
            "known_targets": settings.known_targets,
        }

    def evaluation_scoring(self) -> dict[str, Any]:
        """The :meth:`predicted_returns` keywords that ``deterministic=True`` scores with."""
        return self.scoring(deterministic=True)

    def evaluation_planner_kwargs(self) -> dict[str, Any]:
        """The planner keywords that ``deterministic=True`` plans with."""
        return dict(self.evaluation.kwargs)

    def _make_deterministic_planner(
        self, built: Any, planner: PlannerSettings, evaluation: PlannerSettings | None
    ) -> list[Any]:
        # In a list, not an attribute: a planner attribute would be a submodule, and its
        # buffers would change the saved state_dict. Empty: plan with the training
        # planner ``built`` (the evaluation planner only scores otherwise, or is None).
        if evaluation is None or evaluation.builds_planner == planner.builds_planner:
            return []
        deterministic = make_planner(
            evaluation.kind, self.action_dim, evaluation.horizon, evaluation.n_samples,
            built.seed, **evaluation.kwargs,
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
        self.experimental = self.experimental.overlay(
            {"drop_risk_classifier": True, "drop_risk_lookahead": lookahead}
        )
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
        known_targets: bool | None = None,
    ) -> torch.Tensor:
        """Model-predicted returns (B, N) of candidate sequences (B, N, H, A) in [-1, 1].

        Each scoring keyword defaults to the training planner's (:meth:`scoring`).

        :param risk_aversion: k of ``mean - k * std``.
        :param drop_risk_weight: the learned drop risk's weight.
        :param drop_margin: the safety margin on the drop height.
        :param target_lead: the planned targets' lead (rad) over the balls, None for
            the task's targets; ``"keep"``: the training planner's.
        :param known_targets: score against the task's known targets (where the policy
            has a ``state_correction``).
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
        known = self.planner_settings.known_targets if known_targets is None else known_targets
        correction = self.state_correction if known else None
        if lead is not None and correction is not None:  # no known targets: nothing to lead
            if not accepts_keyword(correction, "lead"):
                raise ValueError(f"target_lead={lead} needs a state_correction with a lead "
                                 f"keyword, and {correction!r} has none")  # fmt: skip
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
        if deterministic and self.evaluation_scoring() != self.scoring():
            evaluate = functools.partial(self.predicted_returns, **self.evaluation_scoring())
        if deterministic and self._deterministic_planner:
            planner = self._deterministic_planner[0].to(self.device)
            planner.deterministic_episode = self.planner.deterministic_episode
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
