"""PTLAgent: PDDM's model-based agent (paper Sec. III-D/E) with the stable-baselines3 interface.

``learn()`` runs Algorithm 2 of the paper without the transfer parts: first
``collection.n_random_rollouts`` rollouts of ``collection.random_rollout_length``
steps with PDDM's random velocity exploration (stored as truncated), then model
training, then iterations of ``collection.rollouts_per_iteration`` MPC rollouts, each
followed by training the model on all the data. The settings are grouped by concept
(:mod:`ptl_agents.settings`).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.noise import (
    ActionNoise,
)
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecEnv

from ptl_agents.buffers import TrajectoryReplayBuffer
from ptl_agents.checkpoints import (
    CHECKPOINT_FORMAT,
    CheckpointIO,
    check_checkpoint,
    merge_agents,
)
from ptl_agents.collection import RolloutCollection, describe_action_noise
from ptl_agents.experimental import PLANNING_FIELDS, ExperimentalSettings
from ptl_agents.exploration import VelocityExploration
from ptl_agents.fitting import ModelFitting
from ptl_agents.legacy_settings import (
    FLAT_AGENT_ATTRIBUTES,
    FLAT_POLICY_COPIES,
    FLAT_POLICY_DEFAULTS,
    FLAT_POLICY_KEYS,
)
from ptl_agents.metrics import (
    EpisodeMetrics,
    EpisodeTotals,
    EpisodeTracker,
    first_env_attr,
    success_thresholds,
    summarize,
)
from ptl_agents.planners import RewardFn
from ptl_agents.policies import KEEP, MPCPolicy
from ptl_agents.precision import describe_precision
from ptl_agents.restarts import PreDropStates
from ptl_agents.settings import (
    REMOVED,
    AgentSettings,
    CollectionSettings,
    FittingSettings,
    ModelSettings,
    PlannerSettings,
    evaluation_settings,
    regroup,
)
from ptl_agents.transfer import ProgressiveTransfer

#: The agent's attributes that hold its settings; a checkpoint saves them as plain
#: values under ``grouped_settings`` instead (see :meth:`PTLAgent.save`).
_SETTINGS_ATTRIBUTES = ("model_settings", "fitting", "planner_settings", "evaluation_planner",
                        "collection", "experimental", "termination_penalty")  # fmt: skip


class PTLAgent(  # the concepts' parts, each in its module, then SB3's algorithm
    RolloutCollection, ModelFitting, ProgressiveTransfer, CheckpointIO, OffPolicyAlgorithm
):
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
        flat = {k: self.__dict__.pop(k) for k in (*FLAT_AGENT_ATTRIBUTES, *removed)
                if k in self.__dict__}  # fmt: skip
        flat_policy = {k: pk.pop(k) for k in (*FLAT_POLICY_KEYS, *removed) if k in pk}
        for key in FLAT_POLICY_COPIES:
            flat.pop(key, None)
        flat_policy = {**FLAT_POLICY_DEFAULTS, **flat_policy}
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
            "_continues_run_state",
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
        # SB3 resets the action noise at every learn(); a restored run state carries on
        kept_noise = self.action_noise if self.__dict__.pop("_continues_run_state", False) else None
        if kept_noise is not None:
            kept_noise = copy.deepcopy(kept_noise)
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        if kept_noise is not None and not reset_num_timesteps:
            self.action_noise = kept_noise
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

    # --- model training ----------------------------------------------------------------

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

    # --- saving ------------------------------------------------------------------------


__all__ = ["PTLAgent", "check_checkpoint", "merge_agents"]
