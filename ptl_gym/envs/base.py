"""HandEnv: what every task on the 24-DoF hand shares.

Gymnasium's ``MujocoEnv`` insists on a model file path, and our scenes are built
in code, so :class:`HandEnv` subclasses :class:`gymnasium.Env` directly and owns
its ``MjModel``/``MjData``: a copy of a cached compiled scene, never a shared one.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from ptl_gym.hand import (
    DEFAULT_PHYSICS,
    N_HAND_JOINTS,
    PhysicsOptions,
    drift_while_holding,
    settle_into_rest,
)


@dataclass(frozen=True)
class Scene:
    """A compiled scene and its settled rest state (shared, read-only: copy before use).

    :param model: compiled model; environments deep-copy it.
    :param rest_qpos: full ``qpos`` of the settled rest state.
    :param act_mid: actuator targets that hold the rest pose (the zero action).
    :param act_upper: how far +1 moves each actuator target above ``act_mid``.
    :param act_lower: how far -1 moves each actuator target below ``act_mid``.
    """

    model: mujoco.MjModel
    rest_qpos: np.ndarray
    act_mid: np.ndarray
    act_upper: np.ndarray
    act_lower: np.ndarray


#: What a snapshot holds of MuJoCo's state: the physics with the solver's warm start and
#: the controls, so that a restored episode continues bit for bit.
SNAPSHOT_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


@dataclass(frozen=True)
class HandSnapshot:
    """A hand env's whole state at one step (:meth:`HandEnv.snapshot`).

    ``env.reset(options={"snapshot": s})`` puts an env of the same class and scene back
    in this state: the same actions then give the same observations, rewards and infos
    as the episode the snapshot was taken in. Picklable, so it crosses process-based
    vector envs.

    :param env_class: the class of the env it was taken from.
    :param physics: ``mj_getState`` of :data:`SNAPSHOT_STATE`.
    :param step: control steps the episode had taken.
    :param task_state: what the task keeps beyond the physics (Baoding: the rotation so
        far; cube: the goal).
    """

    env_class: str
    physics: np.ndarray
    step: int
    task_state: dict[str, Any]


#: PDDM's commanded-position rate limit: each joint target within this many radians of
#: the joint's position when the command is given (its ``vel_bounds`` of 3 rad/s x 0.1 s).
COMMAND_RATE_LIMIT = 0.3


def action_ranges(
    model: mujoco.MjModel, act_mid: np.ndarray, fraction: float
) -> tuple[np.ndarray, np.ndarray]:
    """Upper/lower reach of a [-1, 1] action around ``act_mid``: ``fraction`` of the range."""
    low, high = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    return fraction * (high - act_mid), fraction * (act_mid - low)


def settled_scene(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    pose: np.ndarray,
    objects: Sequence[tuple[str, int]],
    *,
    settle_seconds: float,
    min_rest_height: float,
    max_rest_drift: float,
    action_fraction: float,
    allowed: str,
) -> Scene:
    """The scene once the hand has settled holding its objects, or a clear refusal.

    Each ``(name, qpos address)`` object must rest in the hand: its centre at least
    ``min_rest_height`` high and moving less than ``max_rest_drift`` m/s in a further
    second of holding still; ``allowed`` says which sizes do (for the message).
    """
    act_mid = settle_into_rest(model, data, pose, settle_seconds)
    rest_qpos = data.qpos.copy()
    for name, adr in objects:
        drift = drift_while_holding(model, data, act_mid, np.arange(adr, adr + 3))
        if rest_qpos[adr + 2] < min_rest_height or drift > max_rest_drift:
            raise ValueError(
                f"{name} does not rest in the hand (centre at z={rest_qpos[adr + 2]:.3f} m, "
                f"moving {drift:.4f} m/s); {allowed}"
            )
    upper, lower = action_ranges(model, act_mid, action_fraction)
    return Scene(model, rest_qpos, act_mid, upper, lower)


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


#: Steps per rollout (T in the paper); the registered ids' ``max_episode_steps``.
EPISODE_STEPS = 100


class HandEnv(gym.Env[np.ndarray, np.ndarray]):
    """Base class of the hand tasks: action scaling, substeps, input checks, rendering.

    Subclasses set ``self.task`` and implement ``_get_obs``, ``_reset_task`` and
    ``_step_info``; they may override ``_before_substeps`` to move targets.

    :param scene: the compiled scene and rest state (copied, not shared).
    :param render_mode: ``None``, ``"rgb_array"`` (offscreen) or ``"human"`` (viewer).
    :param width: image width of ``"rgb_array"`` frames.
    :param height: image height of ``"rgb_array"`` frames.
    :param camera: name of the camera that renders.
    :param reset_noise_scale: half-width of the uniform noise added at reset.
    :param physics: physics options the scene was built with.
    :param command_rate_limit: each commanded joint target is clipped to within this
        many radians of the joint's present position (PDDM's rate limit, 0.3 per
        0.1 s step); ``None`` writes the targets as mapped.
    """

    # "human" is offered only where a display exists, so that checkers which try
    # every listed mode (gymnasium's check_env) pass on headless machines.
    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": (["human"] if _has_display() else []) + ["rgb_array"],
        "render_fps": 10,
    }

    def __init__(
        self,
        scene: Scene,
        obs_dim: int,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        camera: str = "palm_view",
        reset_noise_scale: float = 0.0,
        physics: PhysicsOptions = DEFAULT_PHYSICS,
        command_rate_limit: float | None = COMMAND_RATE_LIMIT,
    ) -> None:
        if command_rate_limit is not None and not (
            np.isfinite(command_rate_limit) and command_rate_limit > 0
        ):
            raise ValueError(
                f"command_rate_limit must be a number of radians > 0, or None for no limit; "
                f"got {command_rate_limit}"
            )
        if render_mode not in (None, "human", "rgb_array"):
            raise ValueError(
                f"render_mode must be 'rgb_array', 'human' or None, got {render_mode!r}"
            )
        if render_mode == "human" and not _has_display():
            raise RuntimeError(
                "render_mode='human' opens the MuJoCo viewer, which needs a display, and "
                "neither DISPLAY nor WAYLAND_DISPLAY is set. Use render_mode='rgb_array' "
                "(offscreen, MUJOCO_GL=egl) to get frames without a display."
            )
        if not np.isfinite(reset_noise_scale) or reset_noise_scale < 0:
            raise ValueError(f"reset_noise_scale must be finite and >= 0, got {reset_noise_scale}")
        self.physics = physics
        self.frame_skip = physics.frame_skip
        self.model = copy.deepcopy(scene.model)
        self.data = mujoco.MjData(self.model)
        self.rest_qpos = scene.rest_qpos.copy()
        self.act_mid = scene.act_mid.copy()
        self._act_upper = scene.act_upper.copy()
        self._act_lower = scene.act_lower.copy()
        self.reset_noise_scale = float(reset_noise_scale)
        self.command_rate_limit = None if command_rate_limit is None else float(command_rate_limit)
        # the qpos entry each actuator drives (all hand actuators act on one joint each)
        self._actuated_qpos = self.model.jnt_qposadr[self.model.actuator_trnid[:, 0]]
        self.render_mode = render_mode
        self.width, self.height, self.camera = int(width), int(height), camera
        self._renderer: mujoco.Renderer | None = None
        self._viewer: Any = None
        self._step_count = 0
        self._last_obs: np.ndarray | None = None
        self._sim_datas: list[mujoco.MjData] = []
        self._obs_model: mujoco.MjModel | None = None
        self._obs_data: mujoco.MjData | None = None

        self.action_space = spaces.Box(-1.0, 1.0, shape=(N_HAND_JOINTS,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float64)

    # --- the planner-facing task interface ------------------------------------------
    task: Any

    def reward_fn(
        self, obs: Any, action: Any, next_obs: Any, drop_margin: float = 0.0
    ) -> tuple[Any, Any]:
        """Batched reward and termination of the task (numpy or torch, any batch shape).

        :param drop_margin: a planner's safety margin (m) on the task's drop height.
        """
        return self.task.reward_fn(obs, action, next_obs, drop_margin)

    def score_fn(self, obs: Any) -> Any:
        """Batched score of the task (numpy or torch, any batch shape)."""
        return self.task.score_fn(obs)

    @property
    def score_threshold(self) -> float:
        """The paper's success threshold ST on the mean final score."""
        return self.task.score_threshold

    @property
    def hand_obs_indices(self) -> tuple[int, ...]:
        """Indices of the hand joint coordinates in the observation."""
        return self.task.hand_obs_indices

    @property
    def dt(self) -> float:
        """Seconds of simulated time per control step."""
        return self.model.opt.timestep * self.frame_skip

    # --- actions --------------------------------------------------------------------
    def _check_action(self, action: Any) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(
                f"action must have shape {self.action_space.shape} (one target per hand "
                f"actuator), got shape {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            bad = np.flatnonzero(~np.isfinite(a)).tolist()
            raise ValueError(f"action must be finite; entries {bad} are NaN or infinite")
        return np.clip(a, -1.0, 1.0)

    def action_to_ctrl(self, action: np.ndarray) -> np.ndarray:
        """Map a clipped [-1, 1] action to actuator targets around the rest pose."""
        return np.where(
            action > 0,
            self.act_mid + action * self._act_upper,
            self.act_mid + action * self._act_lower,
        )

    def command(self, action: np.ndarray, joint_positions: np.ndarray) -> np.ndarray:
        """The actuator targets written for ``action`` when the joints are at ``joint_positions``.

        :meth:`action_to_ctrl`, then PDDM's rate limit if ``command_rate_limit`` is set.
        Batched: any leading shape shared by both arguments.
        """
        ctrl = self.action_to_ctrl(action)
        if self.command_rate_limit is None:
            return ctrl
        limit = self.command_rate_limit
        return np.clip(ctrl, joint_positions - limit, joint_positions + limit)

    # --- gymnasium API --------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """The hand at its rest pose (perturbed by ``reset_noise_scale``) and a new task.

        ``options={"snapshot": s}`` instead restores a :class:`HandSnapshot` taken by
        :meth:`snapshot`, mid-episode: its step count and task carry on from there
        (a ``TimeLimit`` wrapper counts its steps anew).
        """
        super().reset(seed=seed)
        snapshot = (options or {}).get("snapshot")
        if snapshot is not None:
            self._check_snapshot(snapshot)  # before anything is overwritten
        mujoco.mj_resetData(self.model, self.data)
        if snapshot is not None:
            mujoco.mj_setState(self.model, self.data, snapshot.physics, SNAPSHOT_STATE)
            self._step_count = int(snapshot.step)
            self._restore_task(snapshot.task_state)
        else:
            qpos = self.rest_qpos.copy()
            if self.reset_noise_scale > 0:
                qpos = self._perturb_rest(qpos)
            self.data.qpos[:] = qpos
            self.data.ctrl[:] = self.act_mid
            self._step_count = 0
            self._reset_task()
        mujoco.mj_forward(self.model, self.data)
        obs = self._get_obs()
        self._last_obs = obs
        self._on_reset(obs)
        if self.render_mode == "human":
            self.render()
        return obs, {}

    def snapshot(self) -> HandSnapshot:
        """The env's state now, for ``reset(options={"snapshot": ...})`` (:class:`HandSnapshot`)."""
        if self._last_obs is None:
            raise gym.error.ResetNeeded("Call reset() before snapshot().")
        physics = np.empty(mujoco.mj_stateSize(self.model, SNAPSHOT_STATE))
        mujoco.mj_getState(self.model, self.data, physics, SNAPSHOT_STATE)
        return HandSnapshot(type(self).__name__, physics, self._step_count, self._task_state())

    def _check_snapshot(self, snapshot: Any) -> None:
        if not isinstance(snapshot, HandSnapshot):
            raise TypeError(f"options['snapshot'] must be a HandSnapshot (from env.snapshot()), "
                            f"got {type(snapshot).__name__}")  # fmt: skip
        size = mujoco.mj_stateSize(self.model, SNAPSHOT_STATE)
        if snapshot.env_class != type(self).__name__ or np.shape(snapshot.physics) != (size,):
            raise ValueError(
                f"this snapshot is of a {snapshot.env_class} with a state of "
                f"{np.size(snapshot.physics)} numbers; this env is a {type(self).__name__} "
                f"whose state has {size}: restore a snapshot of the same env and scene"
            )
        if not np.all(np.isfinite(snapshot.physics)) or snapshot.step < 0:
            raise ValueError("this snapshot's state is not finite or its step is negative")

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply one action in [-1, 1]^24 for ``frame_skip`` substeps (Gymnasium's 5-tuple)."""
        if self._last_obs is None:
            raise gym.error.ResetNeeded("Call reset() before step().")
        a = self._check_action(action)
        self.data.ctrl[:] = self.command(a, self.data.qpos[self._actuated_qpos])
        self._step_count += 1
        self._before_substeps()
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
        self._after_substeps()
        obs = self._get_obs()
        reward, terminated = self.task.reward_fn(self._last_obs, a, obs)
        info = self._step_info(self._last_obs, obs, bool(terminated))
        # why an episode ends: a drop terminates it here; the time limit (Gymnasium's
        # TimeLimit wrapper) truncates it with no reason of the env's
        info["termination_reason"] = "drop" if terminated else None
        if terminated:
            reward = self._charge_termination(float(reward), info)
        self._last_obs = obs
        if self.render_mode == "human":
            self.render()
        return obs, float(reward), bool(terminated), False, info

    def _charge_termination(self, reward: float, info: dict[str, Any]) -> float:
        """The reward of a terminating step (a task may charge the steps it cuts off)."""
        del info
        return reward

    def _common_info(self, next_obs: np.ndarray, dropped: bool) -> dict[str, Any]:
        score = float(self.task.score_fn(next_obs))
        info: dict[str, Any] = {
            "score": score,
            "is_drop": dropped,
            "is_success": bool(score >= self.task.score_threshold),
        }
        info.update({k: float(v) for k, v in self.task.reward_terms(next_obs).items()})
        return info

    # --- the simulator as a model (ground-truth planning) ------------------------------
    def simulate(self, actions: np.ndarray, n_threads: int | None = None) -> np.ndarray:
        """Observations after each step of N action sequences from the current state.

        The ground truth a learned model approximates (PDDM's
        ``use_ground_truth_dynamics``): every sequence of ``actions`` (N, H, 24) in
        [-1, 1] is simulated from the env's present full physics state with
        ``mujoco.rollout`` (``n_threads`` threads, default: the usable cores), as
        ``step`` would (bit for bit without the rate limit; to the solver's tolerance
        with it), and the observation after each of its H steps is returned, shape
        (N, H, obs_dim). The env itself is left as it was.
        """
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim != 3 or a.shape[-1] != self.action_space.shape[0] or 0 in a.shape[:2]:
            raise ValueError(
                f"actions must have shape (N, H, {self.action_space.shape[0]}) with N, H >= 1, "
                f"got {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError("actions must be finite; got NaN or infinite entries")
        if self._last_obs is None:
            raise gym.error.ResetNeeded("Call reset() before simulate().")
        from mujoco import rollout

        n, horizon = a.shape[:2]
        a = np.clip(a, -1.0, 1.0)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        start = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, start, spec)
        threads = n_threads or usable_cores()
        if len(self._sim_datas) != threads:
            self._sim_datas = [mujoco.MjData(self.model) for _ in range(threads)]
        warmstart = self.data.qacc_warmstart[None].copy()
        if self.command_rate_limit is None:  # open loop: every step's targets known now
            control = np.repeat(self.action_to_ctrl(a), self.frame_skip, axis=1)
            states, _ = rollout.rollout(self.model, self._sim_datas, start[None], control,
                                        initial_warmstart=warmstart)  # fmt: skip
            step_ends = states[:, self.frame_skip - 1 :: self.frame_skip]  # (N, H, nstate)
            return self._observe_states(step_ends, spec)
        # The rate limit depends on the joints' positions when each command is given: one
        # rollout per control step, each from the states the previous one reached. Later
        # steps start from the first step's solver warm start, so they match env.step to
        # the solver's tolerance rather than bit for bit.
        qpos_in_state = 1 + self._actuated_qpos  # FULLPHYSICS: time, qpos, qvel, act
        step_ends = np.empty((n, horizon, start.size))
        current = np.repeat(start[None], n, axis=0)
        for t in range(horizon):
            ctrl = self.command(a[:, t], current[:, qpos_in_state])
            control = np.repeat(ctrl[:, None], self.frame_skip, axis=1)
            states, _ = rollout.rollout(self.model, self._sim_datas, current, control,
                                        initial_warmstart=warmstart)  # fmt: skip
            current = step_ends[:, t] = states[:, -1]
        return self._observe_states(step_ends, spec)

    def _observe_states(self, states: np.ndarray, spec: int) -> np.ndarray:
        """Observations of full physics states (N, H, nstate) reached at steps 1..H from now."""
        if self._obs_model is None:
            self._obs_model = copy.deepcopy(self.model)
            self._obs_data = mujoco.MjData(self._obs_model)
        model, data = self._obs_model, self._obs_data
        n, horizon = states.shape[:2]
        out = np.empty((n, horizon, self.observation_space.shape[0]))
        for t in range(horizon):
            self._prepare_obs_model(model, self._step_count + t + 1)
            for i in range(n):
                mujoco.mj_setState(model, data, states[i, t], spec)
                mujoco.mj_kinematics(model, data)
                out[i, t] = self._get_obs(data)
        return out

    def _prepare_obs_model(self, model: mujoco.MjModel, step: int) -> None:
        """Set what the observation at ``step`` depends on beyond the state (Baoding: targets)."""

    # --- hooks ----------------------------------------------------------------------
    def _perturb_rest(self, qpos: np.ndarray) -> np.ndarray:
        noise = self.np_random.uniform(-1.0, 1.0, size=N_HAND_JOINTS) * self.reset_noise_scale
        qpos[:N_HAND_JOINTS] += noise
        low, high = self.model.jnt_range[:N_HAND_JOINTS].T
        qpos[:N_HAND_JOINTS] = np.clip(qpos[:N_HAND_JOINTS], low, high)
        return qpos

    def _before_substeps(self) -> None:
        """Called after the step counter advanced and before simulating."""

    def _after_substeps(self) -> None:
        """Called after simulating and before the observation is read."""

    def _on_reset(self, obs: np.ndarray) -> None:
        """Called with the first observation of an episode."""

    def _reset_task(self) -> None:
        raise NotImplementedError

    def _task_state(self) -> dict[str, Any]:
        """What the task keeps beyond MuJoCo's state, for a snapshot."""
        raise NotImplementedError

    def _restore_task(self, state: dict[str, Any]) -> None:
        """Set the task back to a snapshot's ``_task_state`` (the step count already is)."""
        raise NotImplementedError

    def _get_obs(self) -> np.ndarray:
        raise NotImplementedError

    def _step_info(self, obs: np.ndarray, next_obs: np.ndarray, dropped: bool) -> dict[str, Any]:
        raise NotImplementedError

    # --- rendering ------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """An RGB frame for ``render_mode='rgb_array'``; ``'human'`` syncs a viewer."""
        if self.render_mode is None:
            gym.logger.warn(
                "render() was called without a render_mode; pass render_mode='rgb_array' "
                "or 'human' to gym.make."
            )
            return None
        if self.render_mode == "rgb_array":
            if self._renderer is None:
                self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            self._renderer.update_scene(self.data, camera=self.camera)
            return self._renderer.render()
        if self._viewer is None:
            from mujoco import viewer as mujoco_viewer

            self._viewer = mujoco_viewer.launch_passive(self.model, self.data)
        self._viewer.sync()
        return None

    def close(self) -> None:
        """Release the renderer and the viewer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
