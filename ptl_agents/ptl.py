"""PTLAgent: PDDM's model-based agent (paper Sec. III-D/E) with the stable-baselines3 interface.

``learn()`` runs Algorithm 2 of the paper without the transfer parts: first
``n_random_rollouts`` rollouts of ``random_rollout_length`` steps with PDDM's
random velocity exploration (stored as truncated), then model training, then
iterations of ``rollouts_per_iteration`` MPC rollouts, each followed by
training the model on all the data.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import os
import pathlib
import time
import warnings
import zipfile
from collections.abc import Iterator, Sequence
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
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.vec_env import VecEnv

from ptl_agents.buffers import PriorityTrajectoryReplayBuffer, TrajectoryReplayBuffer
from ptl_agents.drop_risk import check_lookahead, drop_labels
from ptl_agents.exploration import VelocityExploration
from ptl_agents.metrics import (
    EpisodeMetrics,
    EpisodeTotals,
    EpisodeTracker,
    first_env_attr,
    success_thresholds,
    summarize,
)
from ptl_agents.models import (
    MEMBER_BATCHES,
    NORMALIZER_UPDATES,
    PROGRESSIVE_METHODS,
    TRANSFER_METHODS,
    WEIGHT_INITS,
    fit_dynamics,
    successor_index,
)
from ptl_agents.planners import RewardFn
from ptl_agents.policies import KEEP, MPCPolicy, check_planning, check_target_lead
from ptl_agents.precision import check_precision, describe_precision
from ptl_agents.pretrained import is_pretrained_name, pretrained_files
from ptl_agents.restarts import PreDropStates, check_lookback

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


#: The keywords a transfer that reuses the source's networks (ptl, pnn, pnn_v1,
#: finetune) must share with the source.
SOURCE_NETWORK_KEYS = ("ensemble_size", "net_arch")


class PTLAgent(OffPolicyAlgorithm):
    """Model-based RL with an ensemble dynamics model and MPPI (PDDM; PTL paper Alg. 2).

    :param policy: ``"MPCPolicy"`` or the class.
    :param env: the environment (a Gymnasium env, a VecEnv or an env id).
    :param planner: ``"mppi"`` (paper), ``"cem"`` or ``"random"``.
    :param horizon: planning horizon H (paper: 7).
    :param n_samples: candidate sequences N per step (paper: 700 Baoding, 1000 cube).
    :param planner_kwargs: MPPI: ``kappa`` (20), ``sigma`` (0.9), ``beta`` (0.6);
        CEM: ``n_elites``, ``n_iterations``, ``sigma``, ``alpha``.
    :param ensemble_size: ensemble members E (paper: 3).
    :param net_arch: hidden layers of each member (paper: [250, 250]).
    :param learning_rate: Adam's learning rate (paper: 1e-3), or an SB3 schedule.
    :param batch_size: model minibatch size (paper: 512).
    :param n_epochs: training epochs per iteration (paper: 40).
    :param n_initial_epochs: epochs of the first training (after the random rollouts);
        ``None`` means ``n_epochs``.
    :param max_gradient_steps: cap on the gradient steps of one training; ``None``: no cap.
    :param reinitialize_model: re-initialize the model (and optimizer) before each
        training, as PDDM does by default; False warm-starts from the last model.
    :param refit_every: k > 0: with a warm-started model the trainings numbered k, 2k,
        ... (the first is 0) are fresh fits instead (re-initialized weights, refitted
        normalizer, new optimizer at the learning-rate schedule's start,
        ``refit_epochs`` epochs of the whole buffer, no step cap), as
        :meth:`refit_model` does after a run; 0 never refits. A periodic reset: a
        warm model fits its buffer worse than a fresh one (docs/results.md).
    :param refit_epochs: epochs of each periodic fresh fit (``refit_every``).
    :param shrink_perturb_every: k > 0: before the warm-started trainings numbered k,
        2k, ... the model's weights move a share ``shrink_perturb_mix`` of the way to
        a fresh initialization (shrink and perturb, Ash & Adams 2020), then train as
        usual: a partial reset at no extra gradient steps, where ``refit_every``'s
        fresh fits cost a full fit each; 0 never does.
    :param shrink_perturb_mix: share of fresh weights mixed in, in (0, 1] (0.2).
    :param n_random_rollouts: random-exploration rollouts before the first training (100).
    :param random_rollout_length: steps of each random rollout (30).
    :param rollouts_per_iteration: MPC rollouts between two trainings (paper: 30).
    :param random_phase_in_steps: the random phase lasts ``n_random_rollouts *
        random_rollout_length`` steps, a dropped rollout restarting (PDDM's sampler);
        False counts rollouts, so early drops shorten it (the old behaviour).
    :param random_steps_per_iteration: random-exploration steps added to every
        iteration before its MPC rollouts (PDDM adds a few; default 0).
    :param pre_drop_restarts: rollouts added to every iteration (before its MPC
        rollouts) that start again from a state the training rollouts passed through a
        few steps before one of their real drops (``env.reset(options={"snapshot":
        ...})``, see :mod:`ptl_agents.restarts`), and plan from there as training does
        for at most ``pre_drop_restart_steps`` steps: data on what other actions do where
        the drops are decided. Needs envs with ``snapshot()`` (the ``ptl_gym`` envs).
        Their steps count as env steps; their partial episodes stay out of the rollout
        statistics. 0: none (PDDM).
    :param pre_drop_lookback: ``(nearest, farthest)`` steps before a drop from which a
        restart may start, drawn uniformly ((3, 8): the window where recoveries exist).
    :param pre_drop_restart_steps: steps of a restart rollout at most (it ends earlier
        at a drop or at the episode's step limit).
    :param pre_drop_restart_noise: the std of the Gaussian noise on the restarts'
        executed actions (on [-1, 1], clipped), in place of ``action_noise``: the
        planner's choices plus wider deviations of the size of its candidates' (sigma),
        so the model sees from those states what actions other than the plan do. None:
        the restarts explore as the training rollouts do.
    :param symmetry_augmentation: train on each transition and its images under the
        task's ``observation_symmetries`` (Baoding with equal balls: the ball swap,
        which doubles the data; none for the cube or unequal balls).
    :param train_noise: Gaussian noise added to each minibatch's observations, actions
        and state changes, as a fraction of each dimension's std (PDDM: 0.01).
    :param loss_horizon: steps of the training loss: 1 is eq. 7 (each transition
        predicted from its true state); H > 1 also rolls the model open-loop from each
        transition through the next H - 1 of its trajectory and charges every
        predicted step, so the model is trained on the compounding errors that
        planning over a horizon meets. A gradient step costs about H times as much.
    :param member_batches: ``"shared"`` (PDDM: every member trains on the same
        minibatches, so the members differ only by their initial weights) or
        ``"independent"`` (each member shuffles the data on its own, PETS-like).
    :param pre_drop_weight: weight in the model's loss of the transitions that end
        within ``drop_risk_lookahead`` steps of a real drop (the last one included),
        against 1 for every other: they are a few percent of the buffer, and the states
        where the planner most needs the model to rank a recovery (1: all alike, eq. 7).
    :param weight_init: ``"xavier"`` (PDDM: Glorot-uniform weights, zero biases) or
        ``"torch"`` (``nn.Linear``'s default).
    :param normalizer_update: how each training updates the normalizer: ``"refit"``,
        ``"preserve"`` (refit, and re-express the warm-started weights so the model
        computes the same function) or ``"freeze"`` (keep the first fit, or the last
        fresh fit's); ``None``:
        ``"refit"`` with ``reinitialize_model``, else ``"preserve"``.
    :param known_targets: score planned states against the targets the task knows
        exactly (Baoding: from the step and the predicted wrist), not the model's
        predicted targets; False scores the prediction (the paper's PDDM).
    :param risk_aversion: k of the planner's ``mean - k * std`` over members' returns
        (0: the paper's mean).
    :param drop_risk_weight: w > 0 learns a drop-risk classifier on the buffer's real
        drops at every training and adds ``-w * termination_penalty * p(drop within
        drop_risk_lookahead steps)`` per predicted state (see :mod:`ptl_agents.drop_risk`).
    :param drop_risk_lookahead: steps ahead within which a drop counts (5).
    :param drop_risk_classifier: keep the classifier at ``drop_risk_weight=0`` (an agent
        set to plan without its learned drop risk); None: iff ``drop_risk_weight > 0``.
    :param drop_margin: the planner's safety margin (m): a predicted ball (or cube) this
        far above the task's drop height already counts as dropped; 0: the env's own
        reward (see :class:`~ptl_agents.MPCPolicy`).
    :param target_lead: None (default): the planner scores against the task's targets.
        A number (rad): against targets that start this far ahead of where the balls
        have turned to and move at the task's pace (Baoding with ``known_targets``):
        balls that fell behind go on turning instead of making up the lost angle.
        The env's reward, score and rotation are unchanged. Needs ``known_targets``;
        no effect on a task without known targets (the cube), like ``known_targets``.
    :param deterministic_planning: what ``predict(..., deterministic=True)`` (evaluation)
        plans with instead: ``n_samples``, ``planner_kwargs`` (merged), ``risk_aversion``,
        ``drop_risk_weight``, ``drop_margin`` and ``target_lead``; training rollouts keep
        the settings above. E.g. the ``cpu`` preset explores with kappa 20 and evaluates
        risk-averse (see :class:`~ptl_agents.MPCPolicy`). None: the same settings in both.
    :param exploration_kwargs: keywords of :class:`~ptl_agents.VelocityExploration`.
    :param action_noise: noise added to the planned actions of the training rollouts
        (SB3's convention: an :class:`~stable_baselines3.common.noise.ActionNoise`, reset
        at each episode's end), then clipped to the action box; a number s > 0 is
        Gaussian noise of std s on every coordinate of the [-1, 1] actions. The planner
        plans from the real states either way; evaluation (``deterministic=True``) and
        the random phase are never noised. None or 0: none (PDDM).
    :param action_noise_correlation: with a number ``action_noise`` s, the noise's
        correlation from one step to the next, rho in [0, 1): an Ornstein-Uhlenbeck
        (AR(1)) process ``x' = rho x + s sqrt(1 - rho^2) eps`` whose steady std is s,
        restarted at 0 each episode. 0: white Gaussian noise.
    :param reward_fn: batched ``reward_fn(obs, action, next_obs)`` returning ``reward`` or
        ``(reward, terminated)`` on torch tensors. Default: the env's task's, taken once
        through ``env.get_attr("task")`` (or the env's own ``reward_fn``).
    :param termination_penalty: planner penalty per step after a predicted termination;
        default: the task's ``drop_penalty`` if it has one, else the terminating
        step's reward is repeated.
    :param buffer_size: replay capacity in steps (per env).
    :param replay_buffer_class: a :class:`~ptl_agents.buffers.TrajectoryReplayBuffer`
        subclass.
    :param replay_buffer_kwargs: its extra keywords.
    :param policy_kwargs: extra keywords of the policy.
    :param precision: ``"float32"`` (default), ``"bfloat16"`` or ``"auto"``: the dtype of
        the model's matmuls in planning and training (see :mod:`ptl_agents.precision`).
        ``"auto"`` picks bfloat16 where the hardware multiplies it natively (AMX or
        AVX512-BF16 CPUs, bf16-capable CUDA devices). States, rewards, returns, the MPPI
        weights and the saved weights stay float32, so an agent trained in one
        precision loads and plans in the other (``PTLAgent.load(..., precision=...)``).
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
        planner: str = "mppi",
        horizon: int = 7,
        n_samples: int = 700,
        planner_kwargs: dict[str, Any] | None = None,
        ensemble_size: int = 3,
        net_arch: Sequence[int] = (250, 250),
        learning_rate: float | Any = 1e-3,
        batch_size: int = 512,
        n_epochs: int = 40,
        n_initial_epochs: int | None = None,
        max_gradient_steps: int | None = None,
        reinitialize_model: bool = True,
        refit_every: int = 0,
        refit_epochs: int = 40,
        shrink_perturb_every: int = 0,
        shrink_perturb_mix: float = 0.2,
        n_random_rollouts: int = 100,
        random_rollout_length: int = 30,
        rollouts_per_iteration: int = 30,
        random_phase_in_steps: bool = True,
        random_steps_per_iteration: int = 0,
        pre_drop_restarts: int = 0,
        pre_drop_lookback: tuple[int, int] = (3, 8),
        pre_drop_restart_steps: int = 15,
        pre_drop_restart_noise: float | None = None,
        symmetry_augmentation: bool = True,
        train_noise: float = 0.01,
        loss_horizon: int = 1,
        member_batches: str = "shared",
        pre_drop_weight: float = 1.0,
        weight_init: str = "xavier",
        normalizer_update: str | None = None,
        known_targets: bool = True,
        risk_aversion: float = 0.0,
        drop_risk_weight: float = 0.0,
        drop_risk_lookahead: int = 5,
        drop_risk_classifier: bool | None = None,
        drop_margin: float = 0.0,
        target_lead: float | None = None,
        deterministic_planning: dict[str, Any] | None = None,
        exploration_kwargs: dict[str, Any] | None = None,
        action_noise: ActionNoise | float | None = None,
        action_noise_correlation: float = 0.0,
        reward_fn: RewardFn | None = None,
        termination_penalty: float | None = None,
        buffer_size: int = 200_000,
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
        checks = {
            "horizon": horizon,
            "n_samples": n_samples,
            "ensemble_size": ensemble_size,
            "batch_size": batch_size,
            "n_epochs": n_epochs,
            "random_rollout_length": random_rollout_length,
            "rollouts_per_iteration": rollouts_per_iteration,
            "buffer_size": buffer_size,
            "loss_horizon": loss_horizon,
            "refit_epochs": refit_epochs,
            "pre_drop_restart_steps": pre_drop_restart_steps,
        }
        # a bool is an int to Python, but True is no count of anything
        bad = {k: v for k, v in checks.items()
               if isinstance(v, bool) or int(v) != v or v < 1}  # fmt: skip
        for name, value in (
            ("n_random_rollouts", n_random_rollouts),
            ("random_steps_per_iteration", random_steps_per_iteration),
            ("refit_every", refit_every),
            ("shrink_perturb_every", shrink_perturb_every),
            ("pre_drop_restarts", pre_drop_restarts),
        ):
            if isinstance(value, bool) or int(value) != value or value < 0:
                bad[name] = value
        if bad:
            raise ValueError(f"these settings must be whole numbers >= 1 (>= 0 for "
                             f"n_random_rollouts, random_steps_per_iteration, "
                             f"refit_every, shrink_perturb_every, pre_drop_restarts): "
                             f"{bad}")  # fmt: skip
        for name, every in (("refit_every", refit_every),
                            ("shrink_perturb_every", shrink_perturb_every)):  # fmt: skip
            if every and reinitialize_model:
                raise ValueError(f"{name} > 0 needs reinitialize_model=False: a model "
                                 "re-initialized at every training is always fresh")  # fmt: skip
        if (
            isinstance(shrink_perturb_mix, bool)
            or not isinstance(shrink_perturb_mix, int | float)
            or not 0 < shrink_perturb_mix <= 1
        ):
            raise ValueError(f"shrink_perturb_mix must be a number in (0, 1], "
                             f"got {shrink_perturb_mix!r}")  # fmt: skip
        lookback = check_lookback(pre_drop_lookback)
        if pre_drop_restart_noise is not None and (
            isinstance(pre_drop_restart_noise, bool)
            or not isinstance(pre_drop_restart_noise, int | float)
            or not math.isfinite(pre_drop_restart_noise)
            or pre_drop_restart_noise < 0
        ):
            raise ValueError(f"pre_drop_restart_noise must be None (the training noise) or a "
                             f"finite number >= 0 (the std on the [-1, 1] actions), "
                             f"got {pre_drop_restart_noise!r}")  # fmt: skip
        if not math.isfinite(train_noise) or train_noise < 0:
            raise ValueError(f"train_noise must be a finite number >= 0, got {train_noise}")
        if (
            isinstance(pre_drop_weight, bool)
            or not isinstance(pre_drop_weight, int | float)
            or not math.isfinite(pre_drop_weight)
            or pre_drop_weight <= 0
        ):
            raise ValueError(f"pre_drop_weight must be a finite number > 0 (1: every "
                             f"transition weighs the same), got {pre_drop_weight!r}")  # fmt: skip
        if weight_init not in WEIGHT_INITS:
            raise ValueError(f"weight_init must be one of {WEIGHT_INITS}, got {weight_init!r}")
        if member_batches not in MEMBER_BATCHES:
            raise ValueError(f"member_batches must be one of {MEMBER_BATCHES}, "
                             f"got {member_batches!r}")  # fmt: skip
        if normalizer_update is not None and normalizer_update not in NORMALIZER_UPDATES:
            raise ValueError(f"normalizer_update must be None or one of {NORMALIZER_UPDATES}, "
                             f"got {normalizer_update!r}")  # fmt: skip
        check_precision(precision)
        buffer_class = replay_buffer_class or TrajectoryReplayBuffer
        if not issubclass(buffer_class, TrajectoryReplayBuffer):
            raise TypeError(
                f"replay_buffer_class must subclass TrajectoryReplayBuffer, got {buffer_class}"
            )
        model_kwargs = {
            "ensemble_size": int(ensemble_size),
            "net_arch": [int(h) for h in net_arch],
            "planner": planner,
            "horizon": int(horizon),
            "n_samples": int(n_samples),
            "planner_kwargs": dict(planner_kwargs or {}),
            "termination_penalty": termination_penalty,
            "reward_fn": reward_fn,
            "planner_seed": seed,
            "precision": precision,
            "weight_init": weight_init,
            "risk_aversion": float(risk_aversion),
            "drop_risk_weight": float(drop_risk_weight),
            "drop_risk_lookahead": int(drop_risk_lookahead),
            "drop_risk_classifier": drop_risk_classifier,
            "drop_margin": float(drop_margin),
            "target_lead": check_target_lead(target_lead),
            "deterministic_planning": check_planning(deterministic_planning),
        }
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size=int(buffer_size),
            learning_starts=0,
            batch_size=int(batch_size),
            train_freq=(1, "episode"),
            gradient_steps=-1,
            replay_buffer_class=buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs={**model_kwargs, **(policy_kwargs or {})},
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
        )
        self.checkpoint_format = CHECKPOINT_FORMAT
        self.planner, self.horizon, self.n_samples = planner, int(horizon), int(n_samples)
        self.ensemble_size = int(ensemble_size)
        self.n_epochs = int(n_epochs)
        self.n_initial_epochs = int(n_epochs if n_initial_epochs is None else n_initial_epochs)
        self.max_gradient_steps = max_gradient_steps
        self.reinitialize_model = bool(reinitialize_model)
        self.refit_every = int(refit_every)
        self.refit_epochs = int(refit_epochs)
        self.shrink_perturb_every = int(shrink_perturb_every)
        self.shrink_perturb_mix = float(shrink_perturb_mix)
        self.n_random_rollouts = int(n_random_rollouts)
        self.random_rollout_length = int(random_rollout_length)
        self.rollouts_per_iteration = int(rollouts_per_iteration)
        self.random_phase_in_steps = bool(random_phase_in_steps)
        self.random_steps_per_iteration = int(random_steps_per_iteration)
        self.pre_drop_restarts = int(pre_drop_restarts)
        self.pre_drop_lookback = lookback
        self.pre_drop_restart_steps = int(pre_drop_restart_steps)
        self.pre_drop_restart_noise = (
            None if pre_drop_restart_noise is None else float(pre_drop_restart_noise)
        )
        #: Rollouts restarted from pre-drop states so far (``pre_drop_restarts``).
        self.restart_rollouts_done = 0
        self.symmetry_augmentation = bool(symmetry_augmentation)
        self.train_noise = float(train_noise)
        self.loss_horizon = int(loss_horizon)
        self.member_batches = member_batches
        self.pre_drop_weight = float(pre_drop_weight)
        self.normalizer_update = normalizer_update
        self.known_targets = bool(known_targets)
        self._check_lead_needs_known_targets(target_lead, deterministic_planning)
        #: Index permutations of the observation that map a transition to another valid
        #: one (the task's ``observation_symmetries``), used when ``symmetry_augmentation``.
        self.observation_symmetries: list[np.ndarray] = []
        self.exploration_kwargs = dict(exploration_kwargs or {})
        self.action_noise = self._make_action_noise(action_noise, action_noise_correlation)
        self.reward_threshold: float | None = None
        self.score_threshold: float | None = None
        self.random_rollouts_done = 0
        self.random_steps_done = 0
        self.n_trainings = 0
        #: Wall-clock seconds spent in ``learn()`` so far (the paper's training time).
        self.training_seconds = 0.0
        #: Wall-clock seconds of the last periodic fresh fit (``refit_every``); 0 before
        #: the first. A wall-clock budget uses it to start no fit it cannot finish.
        self.last_fresh_fit_seconds = 0.0
        #: Set by :meth:`transfer`: method, selection, source, removal schedule.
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

    # --- set-up ------------------------------------------------------------------------
    def _setup_model(self) -> None:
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
                self.action_space.shape[0], self.n_envs, seed=self.seed, **self.exploration_kwargs
            )
        self._tracker = EpisodeTracker(self.n_envs)
        self._pre_drop_states = None
        self.pre_drop_lookback = check_lookback(self.pre_drop_lookback)  # a list once loaded
        if self.pre_drop_restarts:
            self._check_snapshots(self.env)
            # a seed of its own: the draws leave every other random stream as it was
            seed = None if self.seed is None else [int(self.seed), 1]
            self._pre_drop_states = PreDropStates(self.n_envs, self.pre_drop_lookback, seed=seed)
            noise_seed = None if self.seed is None else [int(self.seed), 2]
            self._restart_noise_rng = np.random.default_rng(noise_seed)

    @staticmethod
    def _check_snapshots(env: VecEnv | None) -> None:
        if env is not None and not env.has_attr("snapshot"):
            raise ValueError(
                "pre_drop_restarts > 0 restarts rollouts from recorded states, which needs "
                "envs with a snapshot() method and reset(options={'snapshot': ...}), as the "
                "ptl_gym envs have; this env has none (use pre_drop_restarts=0)"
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
        n_samples: int | None = None,
        planner_kwargs: dict[str, Any] | None = None,
        risk_aversion: float | None = None,
        deterministic_only: bool = False,
        drop_risk_weight: float | None = None,
        drop_margin: float | None = None,
        target_lead: float | None | str = KEEP,
    ) -> None:
        """Plan with other settings from now on (e.g. to evaluate a trained model with
        another sigma, or without its learned drop risk); the model is unchanged, and a
        saved agent keeps the new settings.

        See :meth:`MPCPolicy.set_planning`.
        """
        self._check_lead_needs_known_targets(target_lead)
        self.policy.set_planning(n_samples, planner_kwargs, risk_aversion, deterministic_only,
                                 drop_risk_weight, drop_margin, target_lead)  # fmt: skip
        self.policy_kwargs["planner_kwargs"] = dict(self.policy.planner_kwargs)
        self.policy_kwargs["n_samples"] = self.n_samples = self.policy.n_samples
        self.policy_kwargs["risk_aversion"] = self.policy.risk_aversion
        self.policy_kwargs["drop_risk_weight"] = self.policy.drop_risk_weight
        self.policy_kwargs["drop_margin"] = self.policy.drop_margin
        self.policy_kwargs["target_lead"] = self.policy.target_lead
        # a weight of 0 keeps the classifier, so the saved agent loads with it
        self.policy_kwargs["drop_risk_classifier"] = self.policy.drop_risk is not None
        self.policy_kwargs["deterministic_planning"] = dict(self.policy.deterministic_planning)

    def _check_lead_needs_known_targets(
        self, lead: Any, planning: dict[str, Any] | None = None
    ) -> None:
        leads = [lead, (planning or {}).get("target_lead")]
        given = [v for v in leads if v is not None and not (isinstance(v, str) and v == KEEP)]
        if given and not self.known_targets:
            raise ValueError(
                f"target_lead={given[0]} leads the known targets, and this agent has "
                "known_targets=False (it scores the model's predicted targets); set "
                "known_targets=True or leave target_lead None"
            )

    def set_deterministic_planning(self, planning: dict[str, Any] | None) -> None:
        """Replace what ``predict(..., deterministic=True)`` plans with: ``n_samples``,
        ``planner_kwargs`` (merged into the training ones), ``risk_aversion``,
        ``drop_risk_weight``, ``drop_margin``, ``target_lead``; None plans
        as training does. The model is unchanged; a saved agent keeps it."""
        self._check_lead_needs_known_targets(None, planning if isinstance(planning, dict) else None)
        self.policy.set_deterministic_planning(planning)
        self.policy_kwargs["deterministic_planning"] = dict(self.policy.deterministic_planning)

    def _read_task(self, env: VecEnv) -> None:
        """Take the reward function, thresholds and drop penalty from the env, once."""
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
        if self.known_targets and exact is not None and task.known_targets_available:
            correction = exact
        self.policy_kwargs["state_correction"] = correction

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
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
        :param record_pre_drop: keep the envs' states before drops (``pre_drop_restarts``).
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

    def _make_action_noise(
        self, action_noise: ActionNoise | float | None, correlation: float = 0.0
    ) -> ActionNoise | None:
        """``action_noise`` as an :class:`ActionNoise` (a number: Gaussian of that std,
        white or, at ``correlation`` rho > 0, an Ornstein-Uhlenbeck process)."""
        if (
            isinstance(correlation, bool)
            or not isinstance(correlation, int | float)
            or not 0 <= correlation < 1
        ):  # also rejects NaN
            raise ValueError(f"action_noise_correlation must be a number in [0, 1), "
                             f"got {correlation!r}")  # fmt: skip
        if correlation and not (isinstance(action_noise, int | float) and action_noise > 0):
            raise ValueError("action_noise_correlation needs a number action_noise > 0 (the "
                             f"noise's std), got action_noise={action_noise!r}")  # fmt: skip
        if action_noise is None or isinstance(action_noise, ActionNoise):
            return action_noise
        if isinstance(action_noise, bool) or not isinstance(action_noise, int | float):
            raise TypeError(f"action_noise must be an ActionNoise, a number >= 0 or None, "
                            f"got {type(action_noise).__name__}")  # fmt: skip
        if not math.isfinite(action_noise) or action_noise < 0:
            raise ValueError(f"action_noise must be a finite number >= 0 (the std on the "
                             f"[-1, 1] actions), got {action_noise}")  # fmt: skip
        if action_noise == 0:
            return None
        shape = self.action_space.shape
        if correlation:
            # SB3's process with dt = 1 step: x' = (1 - theta) x + sigma eps, so theta is
            # 1 - rho and sigma scales the innovations to a steady std of action_noise
            innovation = float(action_noise) * math.sqrt(1.0 - correlation**2)
            return OrnsteinUhlenbeckActionNoise(
                np.zeros(shape), np.full(shape, innovation), theta=1.0 - correlation, dt=1.0
            )
        return NormalActionNoise(np.zeros(shape), np.full(shape, float(action_noise)))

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

        With ``random_phase_in_steps`` it lasts ``n_random_rollouts *
        random_rollout_length`` steps, a rollout that drops early restarting (PDDM's
        sampler); otherwise ``n_random_rollouts`` rollouts, however short.
        """
        if self.n_trainings > 0:  # the phase ends with the first training
            return True
        if self.random_phase_in_steps:
            return self.random_steps_done >= self.n_random_rollouts * self.random_rollout_length
        return self.random_rollouts_done >= self.n_random_rollouts

    def _collect_random_rollouts(
        self, callback: BaseCallback, total_timesteps: int, n_steps: int | None = None
    ) -> bool:
        """One block of ``n_envs`` random rollouts (an early drop starts a new one).

        :param n_steps: steps of the block in all (default: ``random_rollout_length`` per env).
        """
        callback.on_rollout_start()
        self._restart_envs()
        starts = np.ones(self.env.num_envs, dtype=bool)
        length = self.random_rollout_length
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
        remaining = self.random_steps_per_iteration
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
        """Plan for every env as training does (noised: ``action_noise``, or Gaussian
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
        """Step the envs with MPC until ``rollouts_per_iteration`` rollouts have ended."""
        callback.on_rollout_start()
        finished = 0
        while finished < self.rollouts_per_iteration and self.num_timesteps < total_timesteps:
            if not self._mpc_step(callback):
                return False
            finished += int(self._last_episode_starts.sum())
        callback.on_rollout_end()
        return True

    def _collect_pre_drop_restarts(self, callback: BaseCallback, total_timesteps: int) -> bool:
        """``pre_drop_restarts`` MPC rollouts from recorded pre-drop states (none before
        the training rollouts have dropped); the envs then start afresh."""
        pool = self._pre_drop_states
        if pool is None or not len(pool):
            return True
        callback.on_rollout_start()
        spec = first_env_attr(self.env, "spec")
        step_limit = getattr(spec, "max_episode_steps", None)
        n_envs = self.env.num_envs
        for _ in range(-(-self.pre_drop_restarts // n_envs)):
            if self.num_timesteps >= total_timesteps:
                break
            snapshots = pool.draw(n_envs)
            length = self.pre_drop_restart_steps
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
                    noise_std=self.pre_drop_restart_noise,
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
        members (PDDM's scheme; see ``member_batches``), with the one-step or the
        multi-step loss (``loss_horizon``). Every tenth trajectory is held out for
        validation (always the one-step loss).

        With ``refit_every = k`` the trainings numbered k, 2k, ... (the first is 0) are
        fresh fits of ``refit_epochs`` epochs instead, capped only by an explicit
        ``gradient_steps``. :meth:`refit_model` counts as a training too.

        :param gradient_steps: cap on gradient steps (default: ``max_gradient_steps``).
        :param batch_size: minibatch size (default: ``batch_size``).
        """
        if self.next_training_is_fresh_fit:
            start = time.perf_counter()
            self._fit_model(gradient_steps, batch_size, afresh=True, epochs=self.refit_epochs)
            self.last_fresh_fit_seconds = time.perf_counter() - start
            return
        self._fit_model(gradient_steps, batch_size, afresh=False)

    @property
    def next_training_is_fresh_fit(self) -> bool:
        """Whether the next :meth:`train` is a periodic fresh fit (``refit_every``)."""
        every = self.refit_every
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
        if self.loss_horizon > 1:
            # Held-out trajectories leave whole, so every chain stays inside the training
            # rows; each symmetry image of a trajectory is its own trajectory.
            train_rows = ~held_out
            chain = successor_index(data["trajectory"][train_rows], data["step"][train_rows])
            copies = train_obs.shape[0] // chain.shape[0]
            size = chain.shape[0]
            images = [np.where(chain >= 0, chain + k * size, -1) for k in range(copies)]
            successor = torch.as_tensor(np.concatenate(images), device=self.device)
        dynamics = self.policy.dynamics
        update = self.normalizer_update or ("refit" if self.reinitialize_model else "preserve")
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
            if self.reinitialize_model and not first:
                dynamics.reset_parameters()
                self.policy.reset_optimizer(self.lr_schedule(self._current_progress_remaining))
            every = self.shrink_perturb_every
            shrink = bool(every) and not first and self.n_trainings % every == 0
            if shrink:
                dynamics.shrink_perturb(self.shrink_perturb_mix)
            self.logger.record("train/shrink_perturb", int(shrink))
            self._update_learning_rate(self.policy.optimizer)
            cap = gradient_steps if gradient_steps is not None else self.max_gradient_steps
            epochs = self.n_initial_epochs if first else self.n_epochs
        optimizer = self.policy.optimizer
        row_weight = self._pre_drop_weights(data, ~held_out, train_obs.shape[0])
        fit = fit_dynamics(dynamics, optimizer, train_obs, train_act, train_next, epochs,
                           batch_size or self.batch_size, self._train_rng, cap,
                           compute_dtype=self.policy.compute_dtype,
                           noise_to_signal=self.train_noise, horizon=self.loss_horizon,
                           successor=successor, member_batches=self.member_batches,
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
        self.policy_kwargs["drop_risk_classifier"] = True
        self.policy_kwargs["drop_risk_lookahead"] = self.policy.drop_risk_lookahead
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
        """The weights in the model's loss (``pre_drop_weight``) of the ``rows`` training
        rows (the transitions of ``mask`` and their symmetry images), or None."""
        if self.pre_drop_weight == 1.0:
            return None
        lookahead = self.policy_kwargs.get("drop_risk_lookahead", 5)
        soon = drop_labels(data["done"], data["trajectory"], lookahead)[mask]
        weight = torch.as_tensor(1.0 + (self.pre_drop_weight - 1.0) * soon, device=self.device)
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
        if not self.symmetry_augmentation or not self.observation_symmetries:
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
        if self.pre_drop_restarts:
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
        *,
        method: str = "ptl",
        selection: str = "priority",
        source_replay_buffer: str | pathlib.Path | TrajectoryReplayBuffer | None = None,
        sample_ratio: float = 0.1,
        source_removal_fraction: float = 0.05,
        priority_formula: str = "paper",
        lambda1: float = 0.4,
        rho: float = 0.1,
        **agent_kwargs: Any,
    ) -> PTLAgent:
        """A target agent built from a trained source agent; it does not step the env.

        The model is built per ``method`` (see :class:`~ptl_agents.models.ProgressiveDynamics`):
        ``"ptl"``, ``"pnn"``, ``"pnn_v1"`` (frozen source column plus a new target column),
        ``"finetune"`` (the source weights, all trained) or ``"scratch"`` (random init).
        The source's replay buffer goes into the target's
        :class:`~ptl_agents.buffers.PriorityTrajectoryReplayBuffer` tagged ``"source"``,
        and only the trajectories that ``selection`` picks are kept (``"priority"``:
        Algorithm 1; ``"uniform"``; ``"none"``: no source experience, Table IV's
        "Scratch"). ``learn()`` then collects random target rollouts and iterates as
        Algorithm 2; after each MPC iteration the
        lowest-priority ``source_removal_fraction`` of the selected source trajectories
        is deleted (so with 0.05 the source data is gone after 20 iterations).

        :param source: a :class:`PTLAgent`, the path of its checkpoint, or the name of a
            shipped pretrained agent (``"baoding-big"``; see :mod:`ptl_agents.pretrained`),
            whose replay buffer is then the default ``source_replay_buffer``.
        :param env: the target env (or its id).
        :param method: how the target model is built.
        :param selection: how source trajectories are selected.
        :param source_replay_buffer: the source's buffer or the path of its file (``.npz``
            arrays, or a pickle, read with a warning);
            None uses no source data.
        :param sample_ratio: share of source trajectories selected (paper: 0.1).
        :param source_removal_fraction: share of the selected source trajectories
            removed after each MPC iteration (0 keeps them all).
        :param priority_formula: ``"paper"`` (eq. 1) or ``"standardized"``.
        :param lambda1: reward weight of eq. 1 (paper: 0.4).
        :param rho: probability spread of eq. 3 (paper: 0.1).
        :param agent_kwargs: other :class:`PTLAgent` keywords; by default the source's
            hyperparameters are kept (``reinitialize_model`` defaults to False,
            ``refit_every`` and ``shrink_perturb_every`` to 0; given, they re-initialize
            the target's own weights, the target column of a progressive model, so
            ``"finetune"`` refuses them). The target's training rollouts get a restarted
            copy of the source's ``action_noise``; ``action_noise=0`` turns it off.
        """
        if method not in TRANSFER_METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {TRANSFER_METHODS}")
        if not 0 < sample_ratio <= 1 or not 0 <= source_removal_fraction <= 1:
            raise ValueError(
                f"need 0 < sample_ratio <= 1 and 0 <= source_removal_fraction <= 1, got "
                f"{sample_ratio} and {source_removal_fraction}"
            )
        device = agent_kwargs.get("device", "auto")
        if is_pretrained_name(source):
            files = pretrained_files(source)  # checked against the recorded hashes
            if source_replay_buffer is None and selection != "none":
                source_replay_buffer = files["buffer"]
            source = files["agent"]
        src = source if isinstance(source, PTLAgent) else cls.load(source, device=device)
        # a re-initialized target model would throw the transferred weights away
        kwargs = {**src._hyperparameters(), "reinitialize_model": False, "refit_every": 0,
                  "shrink_perturb_every": 0, **agent_kwargs}  # fmt: skip
        if method in (*PROGRESSIVE_METHODS, "finetune"):
            for key in SOURCE_NETWORK_KEYS:
                theirs = src.policy_kwargs[key]
                if list(np.atleast_1d(kwargs[key])) != list(np.atleast_1d(theirs)):
                    raise ValueError(
                        f"method {method!r} reuses the source's networks, so {key} must be the "
                        f"source's {theirs}, got {kwargs[key]}"
                    )
        if method == "finetune" and (
            kwargs["reinitialize_model"] or kwargs["refit_every"] or kwargs["shrink_perturb_every"]
        ):
            raise ValueError("method 'finetune' cannot use reinitialize_model=True, "
                             "refit_every > 0 or shrink_perturb_every > 0: each discards "
                             "(some of) the source's weights")  # fmt: skip
        policy_kwargs = {**kwargs.pop("policy_kwargs", {}), "model_method": method}
        buffer_kwargs = {
            **kwargs.pop("replay_buffer_kwargs", {}),
            "lambda1": lambda1,
            "rho": rho,
            "priority_formula": priority_formula,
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
            n_selected = agent._take_source_data(source_replay_buffer, sample_ratio)
        agent.transfer_config = {
            "method": method,
            "selection": selection,
            "source": str(source) if not isinstance(source, PTLAgent) else "PTLAgent",
            "sample_ratio": sample_ratio,
            "source_removal_fraction": source_removal_fraction,
            "selected_source_trajectories": n_selected,
        }
        return agent

    def _hyperparameters(self) -> dict[str, Any]:
        """The constructor keywords this agent was built with (for a transfer)."""
        pk = self.policy_kwargs
        return {
            "planner": pk["planner"],
            "horizon": pk["horizon"],
            "n_samples": pk["n_samples"],
            "planner_kwargs": dict(pk["planner_kwargs"]),
            "ensemble_size": pk["ensemble_size"],
            "net_arch": list(pk["net_arch"]),
            "learning_rate": self.learning_rate,
            "batch_size": self.batch_size,
            "n_epochs": self.n_epochs,
            "n_initial_epochs": self.n_initial_epochs,
            "max_gradient_steps": self.max_gradient_steps,
            "refit_every": self.refit_every,
            "refit_epochs": self.refit_epochs,
            "shrink_perturb_every": self.shrink_perturb_every,
            "shrink_perturb_mix": self.shrink_perturb_mix,
            "n_random_rollouts": self.n_random_rollouts,
            "random_rollout_length": self.random_rollout_length,
            "rollouts_per_iteration": self.rollouts_per_iteration,
            "random_phase_in_steps": self.random_phase_in_steps,
            "random_steps_per_iteration": self.random_steps_per_iteration,
            "pre_drop_restarts": self.pre_drop_restarts,
            "pre_drop_lookback": self.pre_drop_lookback,
            "pre_drop_restart_steps": self.pre_drop_restart_steps,
            "symmetry_augmentation": self.symmetry_augmentation,
            "train_noise": self.train_noise,
            "loss_horizon": self.loss_horizon,
            "member_batches": self.member_batches,
            "pre_drop_weight": self.pre_drop_weight,
            "weight_init": pk.get("weight_init", "torch"),
            "normalizer_update": self.normalizer_update,
            "known_targets": self.known_targets,
            "risk_aversion": pk.get("risk_aversion", 0.0),
            "drop_risk_weight": pk.get("drop_risk_weight", 0.0),
            "drop_risk_lookahead": pk.get("drop_risk_lookahead", 5),
            "drop_risk_classifier": pk.get("drop_risk_classifier"),
            "drop_margin": pk.get("drop_margin", 0.0),
            "target_lead": pk.get("target_lead"),
            "deterministic_planning": dict(pk.get("deterministic_planning") or {}) or None,
            "exploration_kwargs": dict(self.exploration_kwargs),
            "action_noise": self._fresh_action_noise(),
            "buffer_size": self.buffer_size,
            "precision": self.precision,
        }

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
        """SB3's ``save``, written atomically: a crash mid-write keeps the previous file."""
        if isinstance(path, io.BufferedIOBase):
            return super().save(path, exclude=exclude, include=include)
        with _atomic_file(path, ".zip") as handle:
            super().save(handle, exclude=exclude, include=include)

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
    merged.policy.ensemble_size = merged.ensemble_size = size
    merged.policy_kwargs["ensemble_size"] = size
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
