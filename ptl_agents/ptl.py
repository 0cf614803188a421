"""PTLAgent: PDDM's model-based agent (paper Sec. III-D/E) with the stable-baselines3 interface.

``learn()`` runs Algorithm 2 of the paper without the transfer parts: first
``collection.n_random_rollouts`` rollouts of ``collection.random_rollout_length``
steps with PDDM's random velocity exploration (stored as truncated), then model
training, then iterations of ``collection.rollouts_per_iteration`` MPC rollouts, each
followed by training the model on all the data. The settings are grouped by concept
(:mod:`ptl_agents.settings`).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import inspect
import io
import json
import math
import os
import pathlib
import time
import warnings
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import (
    ActionNoise,
    NormalActionNoise,
    OrnsteinUhlenbeckActionNoise,
    VectorizedActionNoise,
)
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecEnv

from ptl_agents.buffers import PriorityTrajectoryReplayBuffer, TrajectoryReplayBuffer
from ptl_agents.drop_risk import check_lookahead, drop_labels
from ptl_agents.experimental import PLANNING_FIELDS, ExperimentalSettings
from ptl_agents.exploration import VelocityExploration
from ptl_agents.metrics import (
    EpisodeMetrics,
    EpisodeTotals,
    EpisodeTracker,
    first_env_attr,
    success_thresholds,
    summarize,
)
from ptl_agents.models import PROGRESSIVE_METHODS, fit_dynamics, successor_index
from ptl_agents.planners import RewardFn
from ptl_agents.policies import KEEP, MPCPolicy
from ptl_agents.precision import check_precision, describe_precision
from ptl_agents.pretrained import is_pretrained_name, pretrained_files
from ptl_agents.restarts import PreDropStates
from ptl_agents.settings import (
    FLAT_KEYS,
    REMOVED,
    TOP_LEVEL_KEYS,
    TRANSFER_RESETS,
    AgentSettings,
    CollectionSettings,
    FittingSettings,
    ModelSettings,
    PlannerSettings,
    Settings,
    TransferSettings,
    evaluation_settings,
    flat_key_error,
    regroup,
)

CHECKPOINT_FORMAT = "ptl_agents.PTLAgent/1"
#: Every tenth trajectory (ids 9, 19, ...) is held out to give the validation loss.
VALIDATION_EVERY = 10
_EVAL_CHUNK = 8192


def held_out_rows(trajectory: np.ndarray) -> np.ndarray:
    """The rows of the held-out trajectories (every :data:`VALIDATION_EVERY`-th), which
    no training fits; none while every row would be held out (a buffer this small)."""
    held_out = np.asarray(trajectory) % VALIDATION_EVERY == VALIDATION_EVERY - 1
    if held_out.all():
        held_out[:] = False
    return held_out


#: Gradient steps of the drop-risk classifier per training (a small MLP: about 0.3 s).
DROP_RISK_STEPS = 300


#: The groups a transfer that reuses the source's networks (ptl, pnn, pnn_v1,
#: finetune) must share with the source: these fields of ``model``.
SOURCE_NETWORK_KEYS = ("ensemble_size", "net_arch")
#: The agent's attributes of the flat settings of before the groups, read from an old
#: checkpoint (the agent's own copies of the policy's ``planner``, ``horizon``,
#: ``n_samples`` and ``ensemble_size`` are dropped: the policy's are the settings).
_FLAT_ATTRIBUTES = (
    "planner", "horizon", "n_samples", "ensemble_size", "n_epochs", "n_initial_epochs",
    "max_gradient_steps", "reinitialize_model", "refit_every", "refit_epochs",
    "shrink_perturb_every", "shrink_perturb_mix", "n_random_rollouts",
    "random_rollout_length", "rollouts_per_iteration", "random_phase_in_steps",
    "random_steps_per_iteration", "pre_drop_restarts", "pre_drop_lookback",
    "pre_drop_restart_steps", "pre_drop_restart_noise", "symmetry_augmentation",
    "train_noise", "loss_horizon", "member_batches", "pre_drop_weight", "normalizer_update",
    "known_targets", "exploration_kwargs",
)  # fmt: skip
_POLICY_COPIES = ("planner", "horizon", "n_samples", "ensemble_size")
#: The policy keywords of the flat settings, and MPCPolicy's defaults of then where
#: they differed from the agent's (a checkpoint without the key was built with it).
_FLAT_POLICY_KEYS = (
    "ensemble_size", "net_arch", "planner", "horizon", "n_samples", "planner_kwargs",
    "weight_init", "risk_aversion", "drop_risk_weight", "drop_risk_lookahead",
    "drop_risk_classifier", "drop_margin", "target_lead", "deterministic_planning",
)  # fmt: skip
_FLAT_POLICY_DEFAULTS = {"weight_init": "torch"}
#: The agent's attributes that hold its settings; a checkpoint saves them as plain
#: values under ``grouped_settings`` instead (see :meth:`PTLAgent.save`).
_SETTINGS_ATTRIBUTES = ("model_settings", "fitting", "planner_settings", "evaluation_planner",
                        "collection", "experimental", "termination_penalty")  # fmt: skip


def _plain_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def describe_action_noise(noise: Any) -> tuple[float, float] | None:
    """``(std, correlation)`` of a noise that ``collection.action_noise`` and
    ``experimental.action_noise_correlation`` build (zero-mean Gaussian, or the
    Ornstein-Uhlenbeck process with dt 1), else None (an ActionNoise of one's own)."""
    if isinstance(noise, VectorizedActionNoise):
        noise = noise.base_noise
    if isinstance(noise, OrnsteinUhlenbeckActionNoise):
        sigma = np.asarray(noise._sigma, dtype=float)
        if noise._dt != 1.0 or np.any(noise._mu != 0) or sigma.size == 0:
            return None
        rho = 1.0 - float(noise._theta)
        if not 0 < rho < 1 or np.any(sigma != sigma.flat[0]):
            return None
        std = float(sigma.flat[0]) / math.sqrt(1.0 - rho**2)
        return float(f"{std:.12g}"), float(f"{rho:.12g}")
    if type(noise) is NormalActionNoise:
        sigma = np.asarray(noise._sigma, dtype=float)
        if sigma.size and not np.any(noise._mu != 0) and np.all(sigma == sigma.flat[0]):
            return float(sigma.flat[0]), 0.0
    return None


class PTLAgent(OffPolicyAlgorithm):
    """Model-based RL with an ensemble dynamics model and MPPI (PDDM; PTL paper Alg. 2).

    The settings come in groups (:mod:`ptl_agents.settings`), each its dataclass or a
    dict of some of its fields (the others take their defaults); :meth:`settings`
    returns them all, and a transfer keeps them.

    :param policy: ``"MPCPolicy"`` or the class.
    :param env: the environment (a Gymnasium env, a VecEnv or an env id).
    :param learning_rate: Adam's learning rate (paper: 1e-3), or an SB3 schedule.
    :param batch_size: model minibatch size (paper: 512).
    :param buffer_size: replay capacity in steps (per env).
    :param model: :class:`~ptl_agents.settings.ModelSettings`: members, layers, init.
    :param fitting: :class:`~ptl_agents.settings.FittingSettings`: epochs, step cap,
        warm start or re-initialization, fresh fits, training noise, minibatches.
    :param planner: :class:`~ptl_agents.settings.PlannerSettings` of the training
        rollouts: kind, horizon, candidates, the planner's ``kwargs``, risk aversion,
        known targets, target lead.
    :param evaluation_planner: what ``predict(..., deterministic=True)`` plans with: a
        ``PlannerSettings``, a dict overlaying ``planner``'s fields (e.g. ``{"kwargs":
        {"kappa": 10.0}, "risk_aversion": 1.0}``), or None (as training).
    :param collection: :class:`~ptl_agents.settings.CollectionSettings`: random phase,
        rollouts per iteration, action noise, exploration, pre-drop restarts.
    :param experimental: :class:`~ptl_agents.experimental.ExperimentalSettings`.
    :param action_noise: an SB3 ``ActionNoise`` on the training rollouts' actions (reset
        at each episode's end), in place of ``collection.action_noise``'s Gaussian.
    :param reward_fn: batched ``reward_fn(obs, action, next_obs)`` returning ``reward``
        or ``(reward, terminated)`` on torch tensors; default: the env's task's
        (``env.get_attr("task")``) or the env's own ``reward_fn``.
    :param termination_penalty: planner penalty per step after a predicted termination;
        None: the task's ``drop_penalty``, else the terminating step's reward repeated.
    :param replay_buffer_class: a :class:`~ptl_agents.buffers.TrajectoryReplayBuffer`
        subclass; ``replay_buffer_kwargs``: its extra keywords.
    :param policy_kwargs: extra keywords of the policy (``optimizer_kwargs``, ...).
    :param precision: ``"float32"``, ``"bfloat16"`` or ``"auto"``: the dtype of the
        model's matmuls (:mod:`ptl_agents.precision`); the saved weights stay float32.
    :param tensorboard_log: TensorBoard log folder (None: no logging).
    :param verbose: 0 quiet, 1 per-iteration tables, 2 debug.
    :param seed: seed of everything random (envs, model init, planner, exploration).
    :param device: torch device ("auto": GPU if there is one).
    :param _init_setup_model: build the networks now (SB3's loading sets False).
    """

    policy_aliases = {"MPCPolicy": MPCPolicy}
    policy: MPCPolicy
    replay_buffer: TrajectoryReplayBuffer

    def __init__(
        self,
        policy: str | type[MPCPolicy],
        env: GymEnv | str | None,
        *,
        learning_rate: float | Schedule = 1e-3,
        batch_size: int = 512,
        buffer_size: int = 200_000,
        model: ModelSettings | dict[str, Any] | None = None,
        fitting: FittingSettings | dict[str, Any] | None = None,
        planner: PlannerSettings | dict[str, Any] | None = None,
        evaluation_planner: PlannerSettings | dict[str, Any] | None = None,
        collection: CollectionSettings | dict[str, Any] | None = None,
        experimental: ExperimentalSettings | dict[str, Any] | None = None,
        action_noise: ActionNoise | None = None,
        reward_fn: RewardFn | None = None,
        termination_penalty: float | None = None,
        replay_buffer_class: type[TrajectoryReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        precision: str = "float32",
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: torch.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        settings = AgentSettings(
            learning_rate=learning_rate, batch_size=batch_size, buffer_size=buffer_size,
            precision=precision, termination_penalty=termination_penalty, model=model,
            fitting=fitting, planner=planner, evaluation_planner=evaluation_planner,
            collection=collection, experimental=experimental,
        )  # fmt: skip
        if action_noise is not None and not isinstance(action_noise, ActionNoise):
            raise TypeError(
                f"action_noise must be an ActionNoise or None (a std goes to "
                f"collection.action_noise), got {type(action_noise).__name__}"
            )
        if action_noise is not None and settings.collection.action_noise:
            raise ValueError("give the action noise once: an ActionNoise as action_noise, or "
                             "a std as collection.action_noise")  # fmt: skip
        buffer_class = replay_buffer_class or TrajectoryReplayBuffer
        if not issubclass(buffer_class, TrajectoryReplayBuffer):
            raise TypeError(
                f"replay_buffer_class must subclass TrajectoryReplayBuffer, got {buffer_class}"
            )
        policy_settings = {"reward_fn": reward_fn, "planner_seed": seed, "precision": precision,
                           "termination_penalty": termination_penalty}  # fmt: skip
        super().__init__(
            policy,
            env,
            settings.learning_rate,
            buffer_size=settings.buffer_size,
            learning_starts=0,
            batch_size=settings.batch_size,
            train_freq=(1, "episode"),
            gradient_steps=-1,
            replay_buffer_class=buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs={**policy_settings, **(policy_kwargs or {})},
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
        )
        self.checkpoint_format = CHECKPOINT_FORMAT
        self._use_settings(settings)
        #: Rollouts restarted from pre-drop states so far (``collection.pre_drop_restarts``).
        self.restart_rollouts_done = 0
        #: Index permutations of the observation that map a transition to another valid
        #: one (the task's ``observation_symmetries``), used by ``symmetry_augmentation``.
        self.observation_symmetries: list[np.ndarray] = []
        self.action_noise = action_noise if action_noise is not None else self._make_action_noise()
        self.reward_threshold: float | None = None
        self.score_threshold: float | None = None
        self.random_rollouts_done = 0
        self.random_steps_done = 0
        self.n_trainings = 0
        #: Wall-clock seconds spent in ``learn()`` so far (the paper's training time).
        self.training_seconds = 0.0
        #: Wall-clock seconds of the last periodic fresh fit (``fitting.refit_every``); 0 before
        #: the first. A wall-clock budget uses it to start no fit it cannot finish.
        self.last_fresh_fit_seconds = 0.0
        #: Set by :meth:`transfer`: its settings, the source and the selected trajectories.
        self.transfer_config: dict[str, Any] | None = None
        self._train_rng = np.random.default_rng(seed)
        self._exploration: VelocityExploration | None = None
        self._mpc_state: np.ndarray | None = None
        self._pre_drop_states: PreDropStates | None = None
        self._restart_noise_rng: np.random.Generator | None = None
        self._iteration_episodes: list[EpisodeMetrics] = []
        #: Sums over every training rollout ended so far (random and MPC, not the partial
        #: restarted ones): how training went between two evaluations, without the buffer.
        self.training_episode_totals = EpisodeTotals()
        self._timers = {"collect": 0.0, "plan": 0.0, "plan_calls": 0}
        if _init_setup_model:
            self._setup_model()

    # --- settings ----------------------------------------------------------------------
    def settings(self) -> AgentSettings:
        """Every setting this agent plans and learns with, checked (a transfer keeps them)."""
        return AgentSettings(
            learning_rate=self.learning_rate, batch_size=self.batch_size,
            buffer_size=self.buffer_size, precision=self.precision,
            termination_penalty=self.termination_penalty, model=self.model_settings,
            fitting=self.fitting, planner=self.planner_settings,
            evaluation_planner=self.evaluation_planner, collection=self.collection,
            experimental=self.experimental,
        )  # fmt: skip

    def _use_settings(self, settings: AgentSettings) -> None:
        """Keep ``settings``' groups, and give the policy its share (``policy_kwargs``)."""
        self.model_settings: ModelSettings = settings.model
        self.fitting: FittingSettings = settings.fitting
        self.planner_settings: PlannerSettings = settings.planner
        self.evaluation_planner: PlannerSettings | None = settings.evaluation_planner
        self.collection: CollectionSettings = settings.collection
        self.experimental: ExperimentalSettings = settings.experimental
        #: The termination penalty given (None: the task's, which the policy plans with).
        self.termination_penalty: float | None = settings.termination_penalty
        evaluation = settings.evaluation_planner
        self.policy_kwargs.update(
            model=settings.model.to_dict(),
            planner=settings.planner.to_dict(),
            evaluation_planner=None if evaluation is None else evaluation.to_dict(),
            experimental=settings.experimental.to_dict(),
        )

    def _restore_settings(self) -> None:
        """A loaded checkpoint's settings: its ``grouped_settings``, or the flat
        attributes and policy keywords of a checkpoint written before the groups."""
        saved = self.__dict__.pop("grouped_settings", None)
        top = {"learning_rate": self.learning_rate, "batch_size": self.batch_size,
               "buffer_size": self.buffer_size, "precision": self.precision}  # fmt: skip
        if saved is not None:
            self._use_settings(AgentSettings.from_dict({**top, **saved}))
            return
        pk = self.policy_kwargs
        if not isinstance(pk.get("planner"), str):
            return  # built here (the policy's planner is a group's dict), not loaded
        # a checkpoint of the flat settings: the policy's planner was its kind's name
        removed = tuple(REMOVED)  # read too: set to another value than theirs, refused
        flat = {k: self.__dict__.pop(k) for k in (*_FLAT_ATTRIBUTES, *removed)
                if k in self.__dict__}  # fmt: skip
        flat_policy = {k: pk.pop(k) for k in (*_FLAT_POLICY_KEYS, *removed) if k in pk}
        for key in _POLICY_COPIES:
            flat.pop(key, None)
        flat_policy = {**_FLAT_POLICY_DEFAULTS, **flat_policy}
        grouped = regroup({**flat, **flat_policy})
        described = describe_action_noise(self.action_noise)
        if described is not None:  # the noise object stays as loaded (its state too)
            grouped.setdefault("collection", {})["action_noise"] = described[0]
            grouped.setdefault("experimental", {})["action_noise_correlation"] = described[1]
        top["termination_penalty"] = pk.get("termination_penalty")
        self._use_settings(AgentSettings(**top, **grouped))

    # --- set-up ------------------------------------------------------------------------
    def _setup_model(self) -> None:
        self._restore_settings()
        if self.env is not None:
            self._read_task(self.env)
        if self.policy_kwargs.get("reward_fn") is None:
            raise ValueError(
                "PTLAgent needs a batched reward function for planning: pass reward_fn=... "
                "(reward_fn(obs, action, next_obs) -> reward or (reward, terminated), on torch "
                "tensors), or use an env whose `task` (via env.get_attr('task')) or the env "
                "itself has a `reward_fn`, as the ptl_gym envs do"
            )
        super()._setup_model()
        if self.verbose >= 1:
            print(f"PTLAgent: {self.precision_description()}")
        if self._exploration is None or self._exploration.n_envs != self.n_envs:
            self._exploration = VelocityExploration(
                self.action_space.shape[0], self.n_envs, seed=self.seed,
                **self.collection.exploration_kwargs,
            )  # fmt: skip
        self._tracker = EpisodeTracker(self.n_envs)
        self._pre_drop_states = None
        if self.collection.pre_drop_restarts:
            self._check_snapshots(self.env)
            # a seed of its own: the draws leave every other random stream as it was
            seed = None if self.seed is None else [int(self.seed), 1]
            lookback = self.collection.pre_drop_lookback
            self._pre_drop_states = PreDropStates(self.n_envs, lookback, seed=seed)
            noise_seed = None if self.seed is None else [int(self.seed), 2]
            self._restart_noise_rng = np.random.default_rng(noise_seed)

    @staticmethod
    def _check_snapshots(env: VecEnv | None) -> None:
        if env is not None and not env.has_attr("snapshot"):
            raise ValueError(
                "collection.pre_drop_restarts > 0 restarts rollouts from recorded states, "
                "which needs envs with a snapshot() method and reset(options={'snapshot': "
                "...}), as the ptl_gym envs have; this env has none (use pre_drop_restarts=0)"
            )

    @property
    def precision(self) -> str:
        """The requested precision (``"auto"``, ``"float32"`` or ``"bfloat16"``)."""
        return self.policy_kwargs.get("precision", "float32")

    def precision_description(self) -> str:
        """Which dtype planning and training use on this device, and why (for the log)."""
        return describe_precision(self.precision, self.device)

    def set_precision(self, precision: str) -> None:
        """Plan and train in ``precision`` from now on; the weights are unchanged."""
        self.policy.set_precision(precision)  # checks the value
        self.policy_kwargs["precision"] = precision

    def set_planning(
        self,
        planner: PlannerSettings | dict[str, Any] | None = None,
        *,
        evaluation_planner: PlannerSettings | dict[str, Any] | str | None = KEEP,
        experimental: dict[str, Any] | None = None,
    ) -> None:
        """Plan with other settings from now on (e.g. to evaluate a trained model with
        another kappa, or without its learned drop risk); the model is unchanged, and a
        saved agent keeps the new settings.

        :param planner: fields of the training planner to change (a dict, or a
            ``PlannerSettings`` whose differing fields are taken); they apply to the
            evaluation planner too. The kind and horizon stay.
        :param evaluation_planner: a dict overlays the evaluation planner (the training
            planner where there is none); a ``PlannerSettings`` replaces it; None plans
            evaluation as training does; ``"keep"`` (default) leaves it.
        :param experimental: the experimental drop terms to change
            (:data:`~ptl_agents.experimental.PLANNING_FIELDS`).
        """
        training, evaluation = self.planner_settings, self.evaluation_planner
        if planner is not None:
            changes = (planner.changes_from(training) if isinstance(planner, PlannerSettings)
                       else dict(planner))  # fmt: skip
            training = training.overlay(changes)
            evaluation = None if evaluation is None else evaluation.overlay(changes)
        if not (isinstance(evaluation_planner, str) and evaluation_planner == KEEP):
            evaluation = evaluation_settings(evaluation_planner, training, evaluation)
        drop_terms = self.experimental
        if experimental:
            others = sorted(set(experimental) - set(PLANNING_FIELDS))
            if others:
                raise ValueError(f"set_planning changes the planning settings of experimental "
                                 f"({', '.join(PLANNING_FIELDS)}), not {others}")  # fmt: skip
            drop_terms = drop_terms.overlay(experimental)
        settings = dataclasses.replace(
            self.settings(), planner=training, evaluation_planner=evaluation,
            experimental=drop_terms,
        )  # fmt: skip
        if self.env is not None:  # a planner may have been given the known targets
            self._read_task(self.env, settings)
            self.policy.state_correction = self.policy_kwargs["state_correction"]
        self.policy.set_planning(settings.planner, settings.evaluation_planner,
                                 settings.experimental)  # fmt: skip
        # the policy keeps its classifier whatever the weights: a saved agent loads with it
        self._use_settings(dataclasses.replace(settings, experimental=self.policy.experimental))

    def _read_task(self, env: VecEnv, settings: AgentSettings | None = None) -> None:
        """Take the reward function, thresholds and drop penalty from the env, once."""
        settings = settings or self.settings()
        task = first_env_attr(env, "task")
        if self.policy_kwargs.get("reward_fn") is None:
            owner = task if task is not None and hasattr(task, "reward_fn") else None
            reward_fn = owner.reward_fn if owner is not None else first_env_attr(env, "reward_fn")
            self.policy_kwargs["reward_fn"] = reward_fn
            if task is not None and self.policy_kwargs.get("termination_penalty") is None:
                self.policy_kwargs["termination_penalty"] = getattr(task, "drop_penalty", None)
        self.reward_threshold, self.score_threshold = success_thresholds(env)
        symmetries = getattr(task, "observation_symmetries", None)
        self.observation_symmetries = [np.asarray(p) for p in symmetries()] if symmetries else []
        correction = None
        exact = getattr(task, "known_target_states", None)
        known = settings.planner.known_targets or settings.evaluation.known_targets
        if known and exact is not None and task.known_targets_available:
            correction = exact
        self.policy_kwargs["state_correction"] = correction

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            *_SETTINGS_ATTRIBUTES,  # saved as plain values, under grouped_settings
            "_iteration_episodes",
            "_mpc_state",
            "_tracker",
            "_learn_start",
            # env snapshots, refilled from the next drops: an agent loaded on another env
            # must not restart in this one's states
            "_pre_drop_states",
            "_restart_noise_rng",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    # --- learning ----------------------------------------------------------------------
    def learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "PTL",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> PTLAgent:
        """Collect data and train the model (Algorithm 2) until ``total_timesteps`` steps.

        :param total_timesteps: environment steps to take (random rollouts included).
        :param callback: SB3 callback(s); one returning False stops training.
        :param log_interval: iterations between two log dumps.
        :param tb_log_name: name of the TensorBoard run.
        :param reset_num_timesteps: start counting from zero (False continues a run).
        :param progress_bar: show a progress bar (tqdm and rich).
        """
        env_will_reset = reset_num_timesteps or self._last_obs is None
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        if env_will_reset:
            self.replay_buffer.end_open_trajectories()
            self._mpc_state = None
            self._tracker.reset()
        callback.on_training_start(locals(), globals())
        self._learn_start: float | None = time.perf_counter()
        while self.num_timesteps < total_timesteps:
            random_phase = not self.random_phase_done
            start = time.perf_counter()
            if random_phase:
                keep_going = self._collect_random_rollouts(callback, total_timesteps)
            else:
                keep_going = self._collect_iteration(callback, total_timesteps)
            self._timers["collect"] += time.perf_counter() - start
            if not keep_going:
                break
            if random_phase and not self.random_phase_done and self.num_timesteps < total_timesteps:
                continue
            if not random_phase:
                self._remove_outdated_source()
            self.train()
            if self.n_trainings % max(1, log_interval) == 0:
                self.dump_logs()
        self.bank_training_time()
        self._learn_start = None
        callback.on_training_end()
        return self

    def _step_env(
        self,
        buffer_actions: np.ndarray,
        callback: BaseCallback,
        truncate: bool = False,
        episode_statistics: bool = True,
        record_pre_drop: bool = False,
    ) -> bool:
        """One vectorized env step: store it, track episodes, call the callback.

        :param truncate: end every env's episode with this step (a time limit).
        :param episode_statistics: count the episodes it ends in the rollout statistics
            (False for restarted rollouts, which are partial episodes).
        :param record_pre_drop: keep the envs' states before drops
            (``collection.pre_drop_restarts``).
        """
        env_actions = buffer_actions
        if self.policy.squash_output:
            env_actions = self.policy.unscale_action(buffer_actions)
        pre_drop = self._pre_drop_states if record_pre_drop else None
        if pre_drop is not None:
            pre_drop.record(self.env.env_method("snapshot"))
        new_obs, rewards, dones, infos = self.env.step(env_actions)
        if pre_drop is not None:
            drops = np.array([bool(info.get("is_drop")) for info in infos])
            pre_drop.end_step(dones, drops)
        if truncate:
            for i in np.flatnonzero(~dones):
                dones[i] = True
                infos[i]["TimeLimit.truncated"] = True
                infos[i]["terminal_observation"] = np.array(new_obs[i])
        self.num_timesteps += self.env.num_envs
        if episode_statistics:
            self._episode_num += int(dones.sum())
            self._update_info_buffer(infos, dones)
        # Stored before the callback runs, so a checkpoint taken there holds this step.
        self._store_transition(self.replay_buffer, buffer_actions, new_obs, rewards, dones, infos)
        ended = self._tracker.update(rewards, dones, infos)
        if episode_statistics:
            self._iteration_episodes.extend(ended)
            self.training_episode_totals.add(ended)
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
        self._last_episode_starts = dones
        callback.update_locals(locals())
        return bool(callback.on_step())

    def _make_action_noise(self) -> ActionNoise | None:
        """``collection.action_noise`` as an :class:`ActionNoise`: Gaussian of that std,
        white or, at ``experimental.action_noise_correlation`` rho > 0, an
        Ornstein-Uhlenbeck process of that steady std; None without a std."""
        std = self.collection.action_noise
        correlation = self.experimental.action_noise_correlation
        if not std:
            return None
        shape = self.action_space.shape
        if correlation:
            # SB3's process with dt = 1 step: x' = (1 - theta) x + sigma eps, so theta is
            # 1 - rho and sigma scales the innovations to a steady std of action_noise
            innovation = float(std) * math.sqrt(1.0 - correlation**2)
            return OrnsteinUhlenbeckActionNoise(
                np.zeros(shape), np.full(shape, innovation), theta=1.0 - correlation, dt=1.0
            )
        return NormalActionNoise(np.zeros(shape), np.full(shape, float(std)))

    def _fresh_action_noise(self) -> ActionNoise | None:
        """A restarted copy of the training noise, for one env: a transfer's target may
        run another number of envs, and its agent vectorizes the copy again."""
        noise = self.action_noise
        if isinstance(noise, VectorizedActionNoise):
            noise = noise.base_noise
        if noise is None:
            return None
        noise = copy.deepcopy(noise)
        noise.reset()
        return noise

    def _noised(self, actions: np.ndarray) -> np.ndarray:
        """Training actions with the exploration noise added, clipped to [-1, 1]."""
        if self.action_noise is None:
            return actions
        noise = np.asarray(self.action_noise(), dtype=actions.dtype).reshape(actions.shape)
        return np.clip(actions + noise, -1.0, 1.0)

    def _reset_action_noise(self, dones: np.ndarray) -> None:
        """Restart the noise process of every env whose episode ended (SB3's order)."""
        ended = np.flatnonzero(dones).tolist()
        if self.action_noise is None or not ended:
            return
        if isinstance(self.action_noise, VectorizedActionNoise):
            self.action_noise.reset(indices=ended)
        else:
            self.action_noise.reset()

    def _restart_envs(self) -> None:
        self._last_obs = self.env.reset()
        self._last_episode_starts = np.ones(self.env.num_envs, dtype=bool)
        self._reset_action_noise(self._last_episode_starts)
        self.replay_buffer.end_open_trajectories()
        self._tracker.reset()
        self._mpc_state = None
        if self._pre_drop_states is not None:
            self._pre_drop_states.forget_recent()

    @property
    def random_phase_done(self) -> bool:
        """Whether the random phase before the first training is over.

        With ``experimental.random_phase_in_steps`` it lasts ``n_random_rollouts *
        random_rollout_length`` steps, a rollout that drops early restarting (PDDM's
        sampler); otherwise ``collection.n_random_rollouts`` rollouts, however short.
        """
        if self.n_trainings > 0:  # the phase ends with the first training
            return True
        if self.experimental.random_phase_in_steps:
            return (
                self.random_steps_done
                >= self.collection.n_random_rollouts * self.collection.random_rollout_length
            )
        return self.random_rollouts_done >= self.collection.n_random_rollouts

    def _collect_random_rollouts(
        self, callback: BaseCallback, total_timesteps: int, n_steps: int | None = None
    ) -> bool:
        """One block of ``n_envs`` random rollouts (an early drop starts a new one).

        :param n_steps: steps of the block in all (default:
            ``collection.random_rollout_length`` per env).
        """
        callback.on_rollout_start()
        self._restart_envs()
        starts = np.ones(self.env.num_envs, dtype=bool)
        length = self.collection.random_rollout_length
        if n_steps is not None:
            length = min(length, -(-n_steps // self.env.num_envs))
        for t in range(length):
            if self.num_timesteps >= total_timesteps:
                break
            actions = self._exploration(starts).astype(np.float32)
            last = t == length - 1
            keep_going = self._step_env(actions, callback, truncate=last)
            if n_steps is None:
                self.random_rollouts_done += int(self._last_episode_starts.sum())
                self.random_steps_done += self.env.num_envs
            if not keep_going:
                return False
            starts = self._last_episode_starts
        else:
            self._restart_envs()  # the block ended by truncation: MPC starts from a reset
        callback.on_rollout_end()
        return True

    def _collect_iteration(self, callback: BaseCallback, total_timesteps: int) -> bool:
        """An iteration's data: ``random_steps_per_iteration`` random steps, then MPC."""
        remaining = self.collection.random_steps_per_iteration
        while remaining > 0 and self.num_timesteps < total_timesteps:
            before = self.num_timesteps
            if not self._collect_random_rollouts(callback, total_timesteps, remaining):
                return False
            remaining -= self.num_timesteps - before
        if not self._collect_pre_drop_restarts(callback, total_timesteps):
            return False
        return self._collect_mpc_rollouts(callback, total_timesteps)

    def _mpc_step(
        self, callback: BaseCallback, noise_std: float | None = None, **step_kwargs: Any
    ) -> bool:
        """Plan for every env as training does (noised: ``collection.action_noise``, or Gaussian
        noise of ``noise_std`` in its place), take the step."""
        start = time.perf_counter()
        obs = torch.as_tensor(np.asarray(self._last_obs), device=self.device)
        actions, self._mpc_state = self.policy.plan(
            obs, self._mpc_state, self._last_episode_starts, deterministic=False
        )
        self._timers["plan"] += time.perf_counter() - start
        self._timers["plan_calls"] += 1
        planned = actions.cpu().numpy()
        if noise_std is None:
            noised = self._noised(planned)
        else:
            noise = self._restart_noise_rng.normal(0.0, noise_std, planned.shape)
            noised = np.clip(planned + noise.astype(planned.dtype), -1.0, 1.0)
        if not self._step_env(noised, callback, record_pre_drop=True, **step_kwargs):
            return False
        self._reset_action_noise(self._last_episode_starts)
        return True

    def _collect_mpc_rollouts(self, callback: BaseCallback, total_timesteps: int) -> bool:
        """Step the envs with MPC until ``collection.rollouts_per_iteration`` rollouts
        have ended."""
        callback.on_rollout_start()
        finished = 0
        while (
            finished < self.collection.rollouts_per_iteration
            and self.num_timesteps < total_timesteps
        ):
            if not self._mpc_step(callback):
                return False
            finished += int(self._last_episode_starts.sum())
        callback.on_rollout_end()
        return True

    def _collect_pre_drop_restarts(self, callback: BaseCallback, total_timesteps: int) -> bool:
        """``collection.pre_drop_restarts`` MPC rollouts from recorded pre-drop states (none before
        the training rollouts have dropped); the envs then start afresh."""
        pool = self._pre_drop_states
        if pool is None or not len(pool):
            return True
        callback.on_rollout_start()
        spec = first_env_attr(self.env, "spec")
        step_limit = getattr(spec, "max_episode_steps", None)
        n_envs = self.env.num_envs
        for _ in range(-(-self.collection.pre_drop_restarts // n_envs)):
            if self.num_timesteps >= total_timesteps:
                break
            snapshots = pool.draw(n_envs)
            length = self.collection.pre_drop_restart_steps
            if step_limit is not None:  # the episode's own limit, which reset() cannot carry
                length = min(length, *(step_limit - s.step for s in snapshots))
            self.env.set_options([{"snapshot": s} for s in snapshots])
            self._restart_envs()
            ended = np.zeros(n_envs, dtype=bool)
            for t in range(length):  # >= 1: a step was taken from every kept state
                if self.num_timesteps >= total_timesteps or ended.all():
                    break
                keep_going = self._mpc_step(
                    callback,
                    noise_std=self.collection.pre_drop_restart_noise,
                    truncate=t == length - 1,
                    episode_statistics=False,
                )
                if not keep_going:
                    return False
                ended |= self._last_episode_starts
            self.restart_rollouts_done += n_envs
        self._restart_envs()
        callback.on_rollout_end()
        return True

    # --- model training ----------------------------------------------------------------
    def train(self, gradient_steps: int | None = None, batch_size: int | None = None) -> None:
        """Fit the dynamics model on every valid transition of the buffer (eq. 7).

        Each epoch shuffles the data once and walks it in minibatches shared by all
        members (PDDM's scheme; see ``fitting.member_batches``), with the one-step or the
        multi-step loss (``experimental.loss_horizon``). Every tenth trajectory is held out for
        validation (always the one-step loss).

        With ``fitting.refit_every = k`` the trainings numbered k, 2k, ... (the first is 0) are
        fresh fits of ``fitting.refit_epochs`` epochs instead, capped only by an explicit
        ``gradient_steps``. :meth:`refit_model` counts as a training too.

        :param gradient_steps: cap on gradient steps (default: ``fitting.max_gradient_steps``).
        :param batch_size: minibatch size (default: ``batch_size``).
        """
        if self.next_training_is_fresh_fit:
            start = time.perf_counter()
            self._fit_model(
                gradient_steps, batch_size, afresh=True, epochs=self.fitting.refit_epochs
            )
            self.last_fresh_fit_seconds = time.perf_counter() - start
            return
        self._fit_model(gradient_steps, batch_size, afresh=False)

    @property
    def next_training_is_fresh_fit(self) -> bool:
        """Whether the next :meth:`train` is a periodic fresh fit (``fitting.refit_every``)."""
        every = self.fitting.refit_every
        return bool(every and self.n_trainings and self.n_trainings % every == 0)

    def _check_fit_after_learn(self, method: str, gradient_steps: Any, why: str = "") -> None:
        """The checks of a fit called after :meth:`learn` (``refit_model``,
        ``fit_drop_risk``), and a logger for a loaded agent that has not learned here."""
        if (
            isinstance(gradient_steps, bool)
            or int(gradient_steps) != gradient_steps
            or gradient_steps < 1
        ):
            raise ValueError(f"gradient_steps must be a whole number >= 1, got {gradient_steps}")
        if getattr(self, "_learn_start", None) is not None:
            raise RuntimeError(f"{method}() is for after learn(), not inside it (a callback){why}")
        if not hasattr(self, "_logger"):
            # A silent logger, not marked as the user's own, so a later learn() still
            # sets up its stdout/TensorBoard logging.
            self._logger = Logger(folder=None, output_formats=[])

    def refit_model(self, gradient_steps: int, batch_size: int | None = None) -> None:
        """Re-initialize the model and fit it afresh on the whole buffer.

        Exactly ``gradient_steps`` steps (as many epochs as that takes), the normalizer
        refitted, the optimizer new; otherwise as :meth:`train`. A model warm-started
        through a long run with capped trainings fits its own buffer worse than a fresh
        one trained on it once: on the ``cpu`` preset's 120-minute Baoding-Big runs a
        fresh fit planned with more rotation (docs/results.md, "The model on the
        same data"). Call it after :meth:`learn`, before evaluating or saving; its
        time is added to :attr:`training_seconds`. The learning rate is the
        schedule's start value; the drop-risk classifier, if any, trains on as in
        :meth:`train`.

        :param gradient_steps: gradient steps of the fresh fit (>= 1).
        :param batch_size: minibatch size (default: ``batch_size``).
        """
        self._check_fit_after_learn("refit_model", gradient_steps,
                                    ": learn() would count its time twice")  # fmt: skip
        start = time.perf_counter()
        # every epoch takes at least one step, so the cap is what stops it
        self._fit_model(int(gradient_steps), batch_size, afresh=True, epochs=int(gradient_steps))
        self.training_seconds += time.perf_counter() - start
        self.logger.dump(self.num_timesteps)

    def _fit_model(
        self,
        gradient_steps: int | None,
        batch_size: int | None,
        afresh: bool,
        epochs: int | None = None,
    ) -> None:
        start = time.perf_counter()
        data = self.replay_buffer.transitions()
        if data["obs"].shape[0] < 2:
            raise RuntimeError("the replay buffer holds fewer than 2 transitions to train on")
        held_out = held_out_rows(data["trajectory"])

        def tensors(mask: np.ndarray) -> tuple[torch.Tensor, ...]:
            return tuple(
                torch.as_tensor(data[k][mask].reshape(int(mask.sum()), -1),
                                dtype=torch.float32, device=self.device)
                for k in ("obs", "action", "next_obs")
            )  # fmt: skip

        train_obs, train_act, train_next = self._augmented(*tensors(~held_out))
        successor = None
        if self.experimental.loss_horizon > 1:
            # Held-out trajectories leave whole, so every chain stays inside the training
            # rows; each symmetry image of a trajectory is its own trajectory.
            train_rows = ~held_out
            chain = successor_index(data["trajectory"][train_rows], data["step"][train_rows])
            copies = train_obs.shape[0] // chain.shape[0]
            size = chain.shape[0]
            images = [np.where(chain >= 0, chain + k * size, -1) for k in range(copies)]
            successor = torch.as_tensor(np.concatenate(images), device=self.device)
        dynamics = self.policy.dynamics
        update = self.model_settings.normalizer_update or (
            "refit" if self.fitting.reinitialize_model else "preserve"
        )
        # fresh weights owe nothing to the old statistics
        dynamics.refit_normalizer(train_obs, train_act, train_next, "refit" if afresh else update)
        first = self.n_trainings == 0
        if afresh:
            if epochs is None:
                raise ValueError("a fresh fit needs its number of epochs")
            dynamics.reset_parameters()
            # Fresh weights start at the schedule's start, also inside learn(): a
            # schedule decayed to about 0 would leave them untrained.
            self.policy.reset_optimizer(self.lr_schedule(1.0))
            self.logger.record("train/learning_rate", self.lr_schedule(1.0))
            cap = gradient_steps  # the caller sets the epochs and the cap (None: no cap)
        else:
            if epochs is not None:
                raise ValueError("only a fresh fit takes its number of epochs")
            if self.fitting.reinitialize_model and not first:
                dynamics.reset_parameters()
                self.policy.reset_optimizer(self.lr_schedule(self._current_progress_remaining))
            every = self.experimental.shrink_perturb_every
            shrink = bool(every) and not first and self.n_trainings % every == 0
            if shrink:
                dynamics.shrink_perturb(self.experimental.shrink_perturb_mix)
            self.logger.record("train/shrink_perturb", int(shrink))
            self._update_learning_rate(self.policy.optimizer)
            cap = gradient_steps if gradient_steps is not None else self.fitting.max_gradient_steps
            epochs = self.fitting.first_epochs if first else self.fitting.n_epochs
        optimizer = self.policy.optimizer
        row_weight = self._pre_drop_weights(data, ~held_out, train_obs.shape[0])
        fit = fit_dynamics(dynamics, optimizer, train_obs, train_act, train_next, epochs,
                           batch_size or self.batch_size, self._train_rng, cap,
                           compute_dtype=self.policy.compute_dtype,
                           noise_to_signal=self.fitting.train_noise,
                           horizon=self.experimental.loss_horizon,
                           successor=successor, member_batches=self.fitting.member_batches,
                           row_weight=row_weight)  # fmt: skip
        size, steps, epochs_done, epoch_losses = train_obs.shape[0], *fit
        self.n_trainings += 1
        self._n_updates += steps
        log = self.logger.record
        log("train/model_loss", float(np.mean(epoch_losses)))
        if held_out.any():
            log("train/model_val_loss", self._validation_loss(*tensors(held_out)))
        log("train/iteration", self.n_trainings - 1)
        log("train/epochs", epochs_done)
        log("train/fresh_fit", int(afresh))
        log("train/gradient_steps", steps)
        log("train/datapoints", size + int(held_out.sum()))
        log("train/n_updates", self._n_updates, exclude="tensorboard")
        if self.policy.drop_risk is not None:
            self._fit_drop_risk(data, ~held_out)
        log("time/train_s", time.perf_counter() - start)

    def fit_drop_risk(
        self,
        gradient_steps: int = 20_000,
        lookahead: int | None = None,
        batch_size: int | None = None,
    ) -> float:
        """Learn the drop-risk classifier afresh from the replay buffer's real drops.

        Gives a trained agent the learned drop risk without retraining its model: the
        dynamics model is untouched, and so is every planning setting (plan with it by
        ``set_planning(drop_risk_weight=w)`` or ``ptl evaluate --plan
        drop_risk_weight=w`` on the saved agent). An agent without a classifier gets one
        (saved with it from now on); one with a classifier gets a new one. It trains on
        the model's training trajectories (the held-out tenth left out), with the same
        labels and symmetry images as during :meth:`learn`. Call it after :meth:`learn`
        and a loaded agent's :meth:`load_replay_buffer`.

        :param gradient_steps: class-balanced minibatch steps (>= 1); :meth:`learn`
            gives each training 300, so a long run's classifier has seen about 100,000.
        :param lookahead: steps ahead within which a drop counts; None: the agent's (5).
        :param batch_size: minibatch size (default: ``batch_size``).
        :return: the last minibatch's loss.
        :raises RuntimeError: the buffer has no drop, or nothing but drops, to learn from.
        """
        self._check_fit_after_learn("fit_drop_risk", gradient_steps)
        data = self.replay_buffer.transitions()
        if data["obs"].shape[0] < 2:
            raise RuntimeError(
                "the replay buffer holds fewer than 2 transitions to learn from "
                "(load the agent's buffer with load_replay_buffer first)"
            )
        lookahead = check_lookahead(
            self.policy.drop_risk_lookahead if lookahead is None else lookahead
        )
        held_out = held_out_rows(data["trajectory"])
        labels = drop_labels(data["done"], data["trajectory"], lookahead)[~held_out]
        if labels.min() == labels.max():
            kind = "drops only" if labels.min() else "no drop"
            raise RuntimeError(f"the replay buffer's training trajectories hold {kind}: the "
                               "classifier has nothing to tell apart, and the agent was left "
                               "as it was")  # fmt: skip
        with torch.random.fork_rng():
            # the classifier's initial weights follow the agent's seed, not the global RNG
            torch.manual_seed(0 if self.seed is None else int(self.seed))
            self.policy.add_drop_risk_classifier(lookahead)
        # the classifier is saved with the agent from now on
        self._use_settings(dataclasses.replace(self.settings(),
                                               experimental=self.policy.experimental))  # fmt: skip
        loss = self._fit_drop_risk(data, ~held_out, int(gradient_steps), batch_size)
        self.logger.dump(self.num_timesteps)
        return loss

    def _fit_drop_risk(
        self,
        data: dict[str, np.ndarray],
        mask: np.ndarray,
        steps: int = DROP_RISK_STEPS,
        batch_size: int | None = None,
    ) -> float:
        """Fit the drop-risk classifier on the real drops of the training trajectories."""
        policy = self.policy
        labels = drop_labels(data["done"], data["trajectory"], policy.drop_risk.lookahead)
        states = torch.as_tensor(data["next_obs"][mask].reshape(int(mask.sum()), -1),
                                 dtype=torch.float32, device=self.device)  # fmt: skip
        targets = torch.as_tensor(labels[mask], device=self.device)
        states, copies = self._with_images(states)
        targets = targets.repeat(copies)
        loss = policy.drop_risk.fit(states, targets, policy.drop_risk_optimizer, steps,
                                    batch_size or self.batch_size, self._train_rng)  # fmt: skip
        if math.isfinite(loss):
            policy.drop_risk_fitted.fill_(True)
        self.logger.record("train/drop_risk_loss", loss)
        self.logger.record("train/drop_fraction", float(targets.mean()))
        return loss

    def _pre_drop_weights(
        self, data: dict[str, np.ndarray], mask: np.ndarray, rows: int
    ) -> torch.Tensor | None:
        """The weights in the model's loss (``experimental.pre_drop_weight``) of the
        ``rows`` training rows (the transitions of ``mask`` and their symmetry images),
        or None."""
        if self.experimental.pre_drop_weight == 1.0:
            return None
        lookahead = self.experimental.drop_risk_lookahead
        soon = drop_labels(data["done"], data["trajectory"], lookahead)[mask]
        weight = torch.as_tensor(
            1.0 + (self.experimental.pre_drop_weight - 1.0) * soon, device=self.device
        )
        # the symmetry images follow the rows in the same order (see _augmented)
        return weight.repeat(rows // weight.shape[0])

    def _augmented(
        self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The transitions plus their images under the task's symmetries (PDDM's ball swap)."""
        obs_all, copies = self._with_images(obs)
        next_all, _ = self._with_images(next_obs)
        return obs_all, actions.repeat(copies, 1), next_all

    def _with_images(self, states: torch.Tensor) -> tuple[torch.Tensor, int]:
        """States (N, obs) followed by their images under the symmetries, and the copy count."""
        if not self.fitting.symmetry_augmentation or not self.observation_symmetries:
            return states, 1
        perms = [torch.as_tensor(p, device=states.device) for p in self.observation_symmetries]
        return torch.cat([states, *(states[:, p] for p in perms)]), len(perms) + 1

    @torch.no_grad()
    def _validation_loss(
        self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor
    ) -> float:
        dynamics = self.policy.dynamics
        total = 0.0
        for i in range(0, obs.shape[0], _EVAL_CHUNK):
            chunk = slice(i, i + _EVAL_CHUNK)
            n = obs[chunk].shape[0]
            total += dynamics.loss(obs[chunk], actions[chunk], next_obs[chunk]).item() * n
        return total / obs.shape[0] / dynamics.ensemble_size

    def bank_training_time(self) -> None:
        """Add the time of the running ``learn()`` so far to ``training_seconds``.

        Called before logs and checkpoints written during ``learn()``, so a run resumed
        from a per-iteration checkpoint counts its time from where it stopped.
        """
        start = getattr(self, "_learn_start", None)
        if start is not None:
            now = time.perf_counter()
            self.training_seconds += now - start
            self._learn_start = now

    def dump_logs(self) -> None:
        """Record this iteration's rollout metrics and timings, then write the logs."""
        summary = summarize(self._iteration_episodes, self.reward_threshold, self.score_threshold)
        for key, value in summary.items():
            self.logger.record(f"rollout/{key}", value)
        calls = self._timers["plan_calls"]
        self.logger.record("time/collect_s", self._timers["collect"])
        self.logger.record("time/plan_s", self._timers["plan"])
        if calls:
            self.logger.record("time/plan_ms_per_step", 1000 * self._timers["plan"] / calls)
        self.logger.record("rollout/random_rollouts", self.random_rollouts_done)
        if self.collection.pre_drop_restarts:
            self.logger.record("rollout/restart_rollouts", self.restart_rollouts_done)
        # cumulative over resumed learn() calls (SB3's time_elapsed restarts with each)
        self.bank_training_time()
        self.logger.record("time/training_minutes", self.training_seconds / 60.0)
        self.logger.record("train/precision", str(self.policy.compute_dtype).removeprefix("torch."),
                           exclude=("tensorboard", "csv"))  # fmt: skip
        if self.transfer_config is not None:
            self._record_transfer()
        self._iteration_episodes = []
        self._timers = {"collect": 0.0, "plan": 0.0, "plan_calls": 0}
        super().dump_logs()

    # --- transfer (paper Sec. III-C/D, Algorithms 1-2) ------------------------------------
    @classmethod
    def transfer(
        cls,
        source: str | pathlib.Path | PTLAgent,
        env: GymEnv | str,
        transfer: TransferSettings | dict[str, Any] | None = None,
        *,
        source_replay_buffer: str | pathlib.Path | TrajectoryReplayBuffer | None = None,
        **agent_kwargs: Any,
    ) -> PTLAgent:
        """A target agent built from a trained source agent; it does not step the env.

        The model is built per ``transfer.method`` (see
        :class:`~ptl_agents.models.ProgressiveDynamics`): ``"ptl"``, ``"pnn"``,
        ``"pnn_v1"`` (frozen source column plus a new target column), ``"finetune"``
        (the source weights, all trained) or ``"scratch"`` (random init). The source's
        replay buffer goes into the target's
        :class:`~ptl_agents.buffers.PriorityTrajectoryReplayBuffer` tagged ``"source"``,
        and only the trajectories that ``transfer.selection`` picks are kept
        (``"priority"``: Algorithm 1; ``"uniform"``; ``"none"``: no source experience,
        Table IV's "Scratch"). ``learn()`` then collects random target rollouts and
        iterates as Algorithm 2; after each MPC iteration the lowest-priority
        ``source_removal_fraction`` of the selected source trajectories is deleted (so
        with 0.05 the source data is gone after 20 iterations).

        :param source: a :class:`PTLAgent`, the path of its checkpoint, or the name of a
            shipped pretrained agent (``"baoding-big"``; see :mod:`ptl_agents.pretrained`),
            whose replay buffer is then the default ``source_replay_buffer``.
        :param env: the target env (or its id).
        :param transfer: :class:`~ptl_agents.settings.TransferSettings` (or its dict):
            method, selection, sample ratio, removal, priorities.
        :param source_replay_buffer: the source's buffer or the path of its file (``.npz``
            arrays, or a pickle, read with a warning); None uses no source data.
        :param agent_kwargs: other :class:`PTLAgent` keywords. Every setting not given
            is the source's (:meth:`settings`), except :data:`TRANSFER_RESETS`
            (``fitting.reinitialize_model`` False, ``fitting.refit_every`` and
            ``experimental.shrink_perturb_every`` 0: given, they re-initialize the
            target's own weights, so ``"finetune"`` refuses them). A group given as a
            dict overlays the source's group; as a settings object it replaces it. The
            target's training rollouts get a restarted copy of the source's action
            noise; ``collection={"action_noise": 0}`` turns it off (and its correlation).
        """
        config = TransferSettings.coerce(transfer)
        keywords = inspect.signature(cls.__init__).parameters
        old = sorted(k for k in agent_kwargs if k in FLAT_KEYS and k not in keywords)
        if old:
            raise TypeError(f"PTLAgent.transfer got the flat keyword {old[0]!r}: "
                            f"{flat_key_error(old[0])}")  # fmt: skip
        for key in ("method", "selection", "sample_ratio", "source_removal_fraction",
                    "priority_formula", "lambda1", "rho"):  # fmt: skip
            if key in agent_kwargs:
                raise TypeError(f"PTLAgent.transfer got {key!r}: it is a field of the "
                                f"transfer settings now, transfer={{{key!r}: ...}}")  # fmt: skip
        method, selection = config.method, config.selection
        device = agent_kwargs.get("device", "auto")
        if is_pretrained_name(source):
            files = pretrained_files(source)  # checked against the recorded hashes
            if source_replay_buffer is None and selection != "none":
                source_replay_buffer = files["buffer"]
            source = files["agent"]
        src = source if isinstance(source, PTLAgent) else cls.load(source, device=device)
        kwargs = src._transfer_kwargs(agent_kwargs)
        if method in (*PROGRESSIVE_METHODS, "finetune"):
            for key in SOURCE_NETWORK_KEYS:
                theirs = getattr(src.model_settings, key)
                ours = getattr(kwargs["model"], key)
                if ours != theirs:
                    raise ValueError(
                        f"method {method!r} reuses the source's networks, so model.{key} must "
                        f"be the source's {_plain_value(theirs)}, got {_plain_value(ours)}"
                    )
        fitting, experimental = kwargs["fitting"], kwargs["experimental"]
        if method == "finetune" and (fitting.reinitialize_model or fitting.refit_every
                                     or experimental.shrink_perturb_every):  # fmt: skip
            raise ValueError("method 'finetune' cannot use fitting.reinitialize_model=True, "
                             "fitting.refit_every > 0 or experimental.shrink_perturb_every > "
                             "0: each discards (some of) the source's weights")  # fmt: skip
        policy_kwargs = {**kwargs.pop("policy_kwargs", {}), "model_method": method}
        buffer_kwargs = {
            **kwargs.pop("replay_buffer_kwargs", {}),
            "lambda1": config.lambda1,
            "rho": config.rho,
            "priority_formula": config.priority_formula,
            "selection": selection,
        }
        agent = cls(
            "MPCPolicy",
            env,
            replay_buffer_class=kwargs.pop("replay_buffer_class", PriorityTrajectoryReplayBuffer),
            replay_buffer_kwargs=buffer_kwargs,
            policy_kwargs=policy_kwargs,
            **kwargs,
        )
        _check_same_spaces(src, agent)
        dynamics, src_dynamics = agent.policy.dynamics, src.policy.dynamics
        if method in PROGRESSIVE_METHODS:
            dynamics.source.load_state_dict(src_dynamics.state_dict())
        elif method == "finetune":
            dynamics.load_state_dict(src_dynamics.state_dict())
        agent.policy.reset_optimizer(agent.lr_schedule(1))
        n_selected = 0
        if source_replay_buffer is not None and selection != "none":
            n_selected = agent._take_source_data(source_replay_buffer, config.sample_ratio)
        agent.transfer_config = {
            **config.to_dict(),
            "source": str(source) if not isinstance(source, PTLAgent) else "PTLAgent",
            "selected_source_trajectories": n_selected,
        }
        return agent

    def _transfer_kwargs(self, given: dict[str, Any]) -> dict[str, Any]:
        """The keywords of a target built from this agent: its settings, then
        :data:`TRANSFER_RESETS`, then what the call gives (see :meth:`transfer`)."""
        kwargs = dict(given)
        base = self.settings()
        for name in ("model", "fitting", "planner", "collection", "experimental"):
            group = getattr(base, name).overlay(TRANSFER_RESETS.get(name))
            value = kwargs.get(name)
            if isinstance(value, Settings):
                group = value
            elif value is not None:
                group = group.overlay(value)
            kwargs[name] = group
        # the evaluation planner keeps what it changed of the source's planner
        evaluation = base.evaluation_planner
        carried = None if evaluation is None else kwargs["planner"].overlay(
            evaluation.changes_from(base.planner)
        )  # fmt: skip
        value = kwargs.get("evaluation_planner", KEEP)
        if isinstance(value, Mapping):
            carried = (carried or kwargs["planner"]).overlay(value)
        elif not (isinstance(value, str) and value == KEEP):
            carried = value  # None or a PlannerSettings
        kwargs["evaluation_planner"] = carried
        for name in TOP_LEVEL_KEYS:
            kwargs.setdefault(name, getattr(base, name))
        noise_given = "action_noise" in kwargs or "action_noise" in (given.get("collection") or {})
        correlation_given = "action_noise_correlation" in (given.get("experimental") or {})
        if not kwargs["collection"].action_noise and not correlation_given:
            # noise turned off: its correlation goes with it
            kwargs["experimental"] = kwargs["experimental"].overlay({"action_noise_correlation": 0})
        if not noise_given and self.action_noise is not None and not self.collection.action_noise:
            kwargs["action_noise"] = self._fresh_action_noise()  # an ActionNoise of one's own
        return kwargs

    def _take_source_data(self, source_buffer: Any, sample_ratio: float) -> int:
        """Copy the source trajectories in (tagged "source"), keep the selected ones."""
        if not isinstance(source_buffer, TrajectoryReplayBuffer):
            source_buffer = read_replay_buffer(source_buffer, self.observation_space,
                                               self.action_space, self.device)  # fmt: skip
        if not isinstance(source_buffer, TrajectoryReplayBuffer):
            raise TypeError(
                f"source_replay_buffer must be a TrajectoryReplayBuffer (or its pickle), got "
                f"{type(source_buffer).__name__}"
            )
        if source_buffer.obs_shape != self.replay_buffer.obs_shape:
            raise ValueError(
                f"the source replay buffer holds observations of shape {source_buffer.obs_shape}, "
                f"the target env's are {self.replay_buffer.obs_shape}"
            )
        buffer = self.replay_buffer
        source_ids = [int(t) for t in source_buffer.valid_trajectory_ids()]
        if not isinstance(buffer, PriorityTrajectoryReplayBuffer) or not source_ids:
            buffer.origin = "source"
            for tid in source_ids:
                buffer.insert_trajectory(source_buffer.trajectory_steps(tid))
            buffer.origin = "target"
            return len(source_ids)
        # Select in a staging buffer with the same selection settings, then copy in only
        # the selected: the target buffer (and each checkpoint of it) then holds the 10 %
        # that is trained on, not every source step with 90 % of them marked removed.
        staging = PriorityTrajectoryReplayBuffer(
            max(1, int(sum(source_buffer._traj["length"][t] for t in source_ids))),
            self.observation_space, self.action_space, "cpu",
            final_steps=buffer.final_steps, lambda1=buffer.lambda1, rho=buffer.rho,
            priority_formula=buffer.priority_formula, selection=buffer.selection,
            hand_obs_indices=buffer.hand_obs_indices,
        )  # fmt: skip
        staging.origin = "source"
        for tid in source_ids:
            staging.insert_trajectory(source_buffer.trajectory_steps(tid))
        selected = staging.select(sample_ratio, rng=np.random.default_rng(self.seed))
        buffer.origin = "source"
        for tid in np.sort(selected):  # in the source's order
            buffer.insert_trajectory(staging.trajectory_steps(int(tid)))
        buffer.origin = "target"
        return int(selected.size)

    def _remove_outdated_source(self) -> None:
        """Algorithm 2's deletion of source data: a fixed share per iteration, lowest PV first."""
        config = self.transfer_config
        if config is None or config["source_removal_fraction"] == 0:
            return
        summaries = self.replay_buffer.trajectory_summaries()
        is_source = summaries["origin"] == "source"
        if not is_source.any():
            return
        n_remove = math.ceil(
            config["source_removal_fraction"] * config["selected_source_trajectories"]
        )
        ids = summaries["id"][is_source]
        if isinstance(self.replay_buffer, PriorityTrajectoryReplayBuffer):
            order = np.argsort(self.replay_buffer.priority_values()[is_source], kind="stable")
        else:
            order = np.arange(ids.size)  # oldest first
        self.replay_buffer.remove_trajectories(ids[order[:n_remove]])

    def _record_transfer(self) -> None:
        summaries = self.replay_buffer.trajectory_summaries()
        is_source = summaries["origin"] == "source"
        lengths = summaries["length"]
        self.logger.record("transfer/source_transitions", int(lengths[is_source].sum()))
        self.logger.record("transfer/target_transitions", int(lengths[~is_source].sum()))
        self.logger.record("transfer/source_trajectories", int(is_source.sum()))
        alphas = getattr(self.policy.dynamics, "alphas", None)
        if alphas is not None:
            for i, alpha in enumerate(alphas.detach().cpu().tolist()):
                self.logger.record(f"transfer/alpha_{i + 1}", alpha)

    # --- saving ------------------------------------------------------------------------
    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Any = None,
        include: Any = None,
    ) -> None:
        """SB3's ``save``, written atomically: a crash mid-write keeps the previous file.

        The settings groups are saved as plain values (``grouped_settings`` in the zip's
        ``data``, readable JSON), not as pickles of the dataclasses.
        """
        settings = self.settings().to_dict()
        kept_by_sb3 = ("learning_rate", "batch_size", "buffer_size", "precision")
        grouped = {k: v for k, v in settings.items() if k not in kept_by_sb3}
        self.__dict__["grouped_settings"] = grouped  # read back by _restore_settings
        try:
            if isinstance(path, io.BufferedIOBase):
                return super().save(path, exclude=exclude, include=include)
            with _atomic_file(path, ".zip") as handle:
                super().save(handle, exclude=exclude, include=include)
        finally:
            self.__dict__.pop("grouped_settings", None)
        return None

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Save the replay buffer, written atomically.

        A path ending in ``.npz`` gets plain arrays (:meth:`TrajectoryReplayBuffer.
        save_arrays`: safe to load, as it holds no pickle); any other path SB3's pickle.
        """
        if isinstance(path, io.BufferedIOBase):
            return super().save_replay_buffer(path)
        if pathlib.Path(path).suffix == ".npz":
            with _atomic_file(path, ".npz") as handle:
                self.replay_buffer.save_arrays(handle)
            return None
        with _atomic_file(path, ".pkl") as handle:
            super().save_replay_buffer(handle)
        return None

    def load_replay_buffer(
        self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True
    ) -> None:
        """Load a replay buffer: ``.npz`` plain arrays (no code runs), or SB3's pickle.

        A pickle runs code when loaded, so it is read with a warning: load only pickles
        you trust, and re-save them with a ``.npz`` path.
        """
        if not isinstance(path, io.BufferedIOBase) and pathlib.Path(path).suffix == ".npz":
            self.replay_buffer = TrajectoryReplayBuffer.load_arrays(
                path, self.observation_space, self.action_space, self.device
            )
            return
        _warn_pickle(path)
        super().load_replay_buffer(path, truncate_last_traj)

    @classmethod
    def load(  # type: ignore[override]
        cls,
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: torch.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        precision: str | None = None,
        **kwargs: Any,
    ) -> PTLAgent:
        """SB3's ``load``, after checking that ``path`` is a PTLAgent checkpoint.

        :param precision: plan and train in this precision instead of the saved one.
        """
        check_checkpoint(path)
        if precision is not None:
            check_precision(precision)
        agent = super().load(
            path, env=env, device=device, custom_objects=custom_objects,
            print_system_info=print_system_info, force_reset=force_reset, **kwargs,
        )  # fmt: skip
        if precision is not None:
            agent.set_precision(precision)
        return agent


def merge_agents(
    agents: Sequence[PTLAgent | str | pathlib.Path], device: torch.device | str = "auto"
) -> PTLAgent:
    """One agent that plans with the pooled ensembles of several trained agents.

    Two runs trained side by side (``ptl train --seeds 2``, one core each) give two
    ensembles of E members; the merged agent plans with all 2E, each member computing
    exactly what it computed in its own agent (:func:`~ptl_agents.models.pool_ensembles`),
    so its risk aversion sees the runs disagree. Planning is about E_total / E times
    as costly per step. Everything but the model (planner and evaluation settings,
    task, seed) is the first agent's; its env steps are the sum of the agents' (the
    data behind the model) and its training time the longest run's (the wall time of
    runs that trained side by side). The replay buffer is empty, as after any load.

    :param agents: two or more :class:`PTLAgent` (or checkpoint paths) with the same
        spaces and network layout, plain (not progressive) models and no learned drop
        risk. The inputs are not changed.
    :param device: where a loaded agent lives (as :meth:`PTLAgent.load`).
    :return: a new agent; :meth:`PTLAgent.save` writes it as a usual checkpoint.
    """
    from ptl_agents.models import EnsembleDynamics, pool_ensembles

    if isinstance(agents, str | pathlib.Path) or len(agents) < 2:
        raise ValueError("merge_agents needs a sequence of at least two agents or paths")
    loaded = [a if isinstance(a, PTLAgent) else PTLAgent.load(a, device=device) for a in agents]
    names = [a if not isinstance(a, PTLAgent) else f"agent {k}" for k, a in enumerate(agents)]
    first = loaded[0]
    for name, agent in zip(names, loaded, strict=True):
        for space in ("observation_space", "action_space"):
            ours, theirs = getattr(first, space), getattr(agent, space)
            if ours.shape != theirs.shape:
                raise ValueError(
                    f"{name} has the {space} shape {theirs.shape}, {names[0]} has "
                    f"{ours.shape}: only agents of one task layout can be merged"
                )
        if type(agent.policy.dynamics) is not EnsembleDynamics:
            raise ValueError(
                f"{name} has a {agent.policy_kwargs.get('model_method')!r} model "
                f"({type(agent.policy.dynamics).__name__}); merge_agents pools plain "
                f"ensembles only (a progressive model's source column is shared by its "
                f"members)"
            )
        if agent.policy.drop_risk is not None:
            raise ValueError(
                f"{name} has a learned drop-risk classifier, which merge_agents cannot "
                f"pool; merge agents trained with drop_risk_weight=0"
            )
    pooled = pool_ensembles([agent.policy.dynamics for agent in loaded])
    merged = first
    if isinstance(agents[0], PTLAgent):  # a copy, so the caller's agent keeps its model
        buffer = io.BytesIO()
        first.save(buffer)
        buffer.seek(0)
        merged = PTLAgent.load(buffer, device=first.device)
    size = pooled.ensemble_size
    merged.policy.dynamics = pooled.to(merged.device)
    merged.policy.set_ensemble_size(size)
    merged._use_settings(dataclasses.replace(merged.settings(), model=merged.policy.model_settings))
    merged.policy.reset_optimizer(merged.lr_schedule(1.0))
    merged.num_timesteps = sum(int(agent.num_timesteps) for agent in loaded)
    merged.training_seconds = max(float(agent.training_seconds) for agent in loaded)
    return merged


@contextlib.contextmanager
def _atomic_file(path: str | pathlib.Path, suffix: str) -> Iterator[io.BufferedWriter]:
    """A temporary file beside ``path`` that replaces it only once fully written."""
    final = pathlib.Path(path)
    if final.suffix == "":
        final = final.with_suffix(suffix)  # as SB3 names it
    final.parent.mkdir(parents=True, exist_ok=True)
    temporary = final.with_name(f".{final.name}.{os.getpid()}.tmp")
    try:
        with open(temporary, "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, final)
    finally:
        temporary.unlink(missing_ok=True)


def _warn_pickle(path: Any) -> None:
    warnings.warn(
        f"reading the replay buffer {path} from a pickle, which runs code when loaded: "
        "load only pickles you trust, and re-save buffers with a .npz path "
        "(PTLAgent.save_replay_buffer('buffer.npz')), which hold plain arrays",
        UserWarning,
        stacklevel=3,
    )


def read_replay_buffer(
    path: str | pathlib.Path | io.BufferedIOBase,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    device: torch.device | str = "auto",
) -> TrajectoryReplayBuffer:
    """A replay buffer from a ``.npz`` file (plain arrays) or, with a warning, a pickle."""
    if not isinstance(path, io.BufferedIOBase) and pathlib.Path(path).suffix == ".npz":
        return TrajectoryReplayBuffer.load_arrays(path, observation_space, action_space, device)
    _warn_pickle(path)
    return load_from_pkl(path)


def _check_same_spaces(source: PTLAgent, target: PTLAgent) -> None:
    for name in ("observation_space", "action_space"):
        src, tgt = getattr(source, name), getattr(target, name)
        same = src.shape == tgt.shape and np.array_equal(src.low, tgt.low)
        if not (same and np.array_equal(src.high, tgt.high)):
            raise ValueError(
                f"the source agent's {name} {src} does not match the target env's {tgt}: a "
                f"transfer needs the same observation and action layout"
            )


def check_checkpoint(path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """Raise ``ValueError`` unless ``path`` is a zip written by :meth:`PTLAgent.save`."""
    if isinstance(path, str | pathlib.Path):
        path = pathlib.Path(path)
        if not path.exists() and path.with_suffix(".zip").exists():
            path = path.with_suffix(".zip")
        if not path.exists():
            raise FileNotFoundError(f"no checkpoint at {path}")
    position = path.tell() if isinstance(path, io.BufferedIOBase) else None
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data")) if "data" in archive.namelist() else {}
    except (zipfile.BadZipFile, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not a PTLAgent checkpoint (not an SB3 zip: {err})") from err
    finally:
        if position is not None:
            path.seek(position)
    found = data.get("checkpoint_format")
    if found != CHECKPOINT_FORMAT:
        kind = data.get("policy_class", {}).get(":type:", "unknown") if data else "no SB3 data"
        raise ValueError(
            f"{path} is not a PTLAgent checkpoint: expected the marker "
            f"checkpoint_format={CHECKPOINT_FORMAT!r}, found {found!r} (policy: {kind}). "
            f"Load other SB3 models with their own class."
        )


__all__ = ["PTLAgent", "check_checkpoint", "merge_agents"]
