"""Cube reorientation: turn a die in the palm to a goal orientation."""

from __future__ import annotations

import functools
from typing import Any

import mujoco
import numpy as np

from ptl_gym.envs.base import (
    COMMAND_RATE_LIMIT,
    EPISODE_STEPS,
    HandEnv,
    Scene,
    settled_scene,
)
from ptl_gym.hand import (
    DEFAULT_PHYSICS,
    N_HAND_JOINTS,
    PhysicsOptions,
    add_palm_camera,
    compile_scene,
    hand_spec,
    set_hand_pose,
)
from ptl_gym.tasks.cube import CUBE_GOALS, OBS_DIM, CubeTask

#: PDDM's die: edge (m) and mass (kg); its inertia 6.48e-5 kg m^2 scales as mass x edge^2.
BIG_CUBE_SIZE = 0.067
BIG_CUBE_MASS = 0.05
BIG_CUBE_INERTIA = 6.48e-5
#: Our small cube (see docs/cube.md for why this size).
SMALL_CUBE_SIZE = 0.055
#: Cube edges for which the rest pose holds the cube for 10 s (tested at both ends).
CUBE_SIZE_RANGE = (0.045, 0.08)
#: How a drop is charged in the episode return (see :class:`CubeEnv`).
DROP_CHARGES = ("remaining", "once")
#: The cube has dropped when its centre is this far (m) below its rest height (PDDM: 0.1).
DROP_DEPTH = 0.10
#: A cube resting on the palm has its centre at least this high.
MIN_REST_HEIGHT = 0.15
#: A resting cube moves less than this (m) in a further second of holding still.
MAX_REST_DRIFT = 0.002
#: PDDM's cube rest pose of the hand (its keyframe), before settling.
PDDM_REST_POSE = np.array([
    0.0, 0.0, 0.31828, 0.212085, 1.06828, 0.45559, 0.16132, 0.1571, 0.699095, 0.61269,
    -0.03052, 0.10997, 0.91118, 0.56556, 0.09074, -0.22236, 0.10997, 0.746225, 0.589125,
    -0.71196, 0.477785, -0.262, -0.524, -0.80121,
])  # fmt: skip
#: Where PDDM spawns the die (world, m); smaller cubes spawn with the same bottom height.
CUBE_SPAWN = (0.0, -0.02, 0.24)
#: Where the translucent goal die floats, beside the hand (world, m).
GOAL_DISPLAY_POS = (0.085, -0.07, 0.27)
#: Actions reach the whole control range around the rest pose (PDDM's cube).
ACTION_RANGE_FRACTION = 1.0
_SETTLE_SECONDS = 2.0
CUBE_JOINTS = ("OBJTx", "OBJTy", "OBJTz", "OBJRx", "OBJRy", "OBJRz")


def check_cube_size(size: float) -> float:
    """Validate a cube edge against :data:`CUBE_SIZE_RANGE`."""
    low, high = CUBE_SIZE_RANGE
    value = float(size)
    if not np.isfinite(value) or not low <= value <= high:
        raise ValueError(
            f"cube_size {size} m is outside the allowed range [{low}, {high}] m "
            "(the range where the cube rests in the palm)"
        )
    return value


def hinge_quat(angles: np.ndarray) -> np.ndarray:
    """Quaternion of three nested hinges about x, then y, then z (the cube's joint chain)."""
    result = np.array([1.0, 0.0, 0.0, 0.0])
    for axis, angle in zip(np.eye(3), angles, strict=True):
        q = np.zeros(4)
        mujoco.mju_axisAngle2Quat(q, axis, float(angle))
        mujoco.mju_mulQuat(result, result.copy(), q)
    return result


def _add_die(body: mujoco.MjsBody, size: float, material: str, friction: Any, solid: bool) -> None:
    # PDDM's die: three crossing boxes plus twelve edge capsules give rounded edges.
    k = size / BIG_CUBE_SIZE
    long_half, short_half, edge, radius = 0.0334 * k, 0.0286 * k, 0.0285 * k, 0.005 * k
    for axis in range(3):
        geom = body.add_geom()
        geom.type = mujoco.mjtGeom.mjGEOM_BOX
        half = [short_half] * 3
        half[axis] = long_half
        geom.size = half
        geom.material = material
        if solid:
            geom.friction = list(friction)
            geom.condim = 4
        else:
            geom.contype = geom.conaffinity = 0
            geom.rgba = [1.0, 1.0, 1.0, 0.35]
    if not solid:
        return
    for axis in range(3):
        for s1 in (-1.0, 1.0):
            for s2 in (-1.0, 1.0):
                start, end = np.zeros(3), np.zeros(3)
                others = [a for a in range(3) if a != axis]
                start[others[0]] = end[others[0]] = s1 * edge
                start[others[1]] = end[others[1]] = s2 * edge
                start[axis], end[axis] = -edge, edge
                geom = body.add_geom()
                geom.type = mujoco.mjtGeom.mjGEOM_CAPSULE
                geom.fromto = np.concatenate([start, end])
                geom.size = [radius, 0.0, 0.0]
                geom.rgba = [1.0, 1.0, 1.0, 1.0]
                geom.friction = list(friction)
                geom.condim = 4


@functools.lru_cache(maxsize=16)
def cube_scene(size: float, physics: PhysicsOptions) -> Scene:
    """Compile the cube scene for this edge length and let it settle into its rest state."""
    spec = hand_spec(physics)
    texture = spec.add_texture()
    texture.name = "dice"
    texture.type = mujoco.mjtTexture.mjTEXTURE_CUBE
    texture.file = "dice.png"
    texture.gridsize = [3, 4]
    texture.gridlayout = "..U.LFRB..D."
    material = spec.add_material()
    material.name = "MatDice"
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "dice"
    material.specular, material.shininess = 0.3, 1.0

    k = size / BIG_CUBE_SIZE
    cube = spec.worldbody.add_body()
    cube.name = "cube"
    # The body frame is the world's, so the slide joints read world coordinates.
    cube.explicitinertial = True
    cube.mass = BIG_CUBE_MASS * k**3
    cube.inertia = [BIG_CUBE_INERTIA * k**5] * 3
    for name in CUBE_JOINTS:
        joint = cube.add_joint()
        joint.name = name
        axis = "xyz".index(name[-1])
        joint.type = mujoco.mjtJoint.mjJNT_SLIDE if name[3] == "T" else mujoco.mjtJoint.mjJNT_HINGE
        joint.axis = np.eye(3)[axis]
        joint.damping = [0.001, 0.0, 0.0]
        joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    _add_die(cube, size, material.name, physics.object_friction, solid=True)

    goal = spec.worldbody.add_body()
    goal.name = "goal"
    goal.mocap = True
    goal.pos = list(GOAL_DISPLAY_POS)
    _add_die(goal, size, material.name, physics.object_friction, solid=False)
    add_palm_camera(spec)
    model = compile_scene(spec)

    data = mujoco.MjData(model)
    pose = set_hand_pose(model, data, PDDM_REST_POSE)
    adr = model.joint("OBJTx").qposadr[0]
    x, y, z = CUBE_SPAWN
    data.qpos[adr : adr + 3] = (x, y, z - (BIG_CUBE_SIZE - size) / 2)
    return settled_scene(model, data, pose, [(f"a cube of edge {size} m", adr)],
                         settle_seconds=_SETTLE_SECONDS, min_rest_height=MIN_REST_HEIGHT,
                         max_rest_drift=MAX_REST_DRIFT, action_fraction=ACTION_RANGE_FRACTION,
                         allowed=f"allowed edges are {CUBE_SIZE_RANGE} m")  # fmt: skip


class CubeEnv(HandEnv):
    """Cube reorientation on the 24-DoF Adroit hand (PDDM's task, PTL paper Sec. IV).

    ## Description
    A die lies on the palm of a palm-up hand. Each episode draws one goal
    orientation (left, right, up or down: +-1.5 rad about z or x) with the env's
    seed and keeps it for the whole rollout; the hand must turn the die to it
    without dropping it. The die is moved by 3 slide and 3 hinge joints (as in
    PDDM), so its orientation is three hinge angles and the paper's rpy distance
    is well defined. A translucent die beside the hand shows the goal.

    ## Action Space
    ``Box(-1, 1, (24,), float32)``: one position target per actuator (joint order
    as :class:`~ptl_gym.envs.baoding.BaodingEnv`). 0 holds the rest pose; +1 / -1
    reach the top / bottom of each control range (PDDM's cube uses the whole
    range). Finite out-of-range actions are clipped; others raise ``ValueError``.

    ## Observation Space
    ``Box(-inf, inf, (39,), float64)``, PDDM's layout (the paper says 36 without a
    layout; we keep PDDM's 39, which include the goal):

    | index | observation | unit |
    |---|---|---|
    | 0-23 | hand joint positions | rad |
    | 24-26 | cube position (world) | m |
    | 27-29 | cube hinge angles about x, y, z | rad |
    | 30-32 | cube linear velocity (world) | m/s |
    | 33-35 | cube hinge velocities | rad/s |
    | 36-38 | goal hinge angles | rad |

    ## Rewards
    Eq. 10 on the next observation: ``-7 * |rpy - goal| - 100 * drop`` (PDDM used
    -1000 for a drop; the paper -100), ``drop`` being 1 when the cube centre is more
    than 0.10 m below its rest height. The score (eq. 11) is ``-|rpy - goal|``;
    ``info["is_success"]`` is ``score >= ST = -0.5``.

    A drop ends the episode, so with eq. 10 charged once a policy that drops at
    once out-scores one that holds the cube (-100 against about -10 a step for
    100 steps), and a learner maximizing the return learns to drop. By default
    (``drop_charge="remaining"``) the dropping step therefore also costs the
    penalty for every step the drop cuts off: a drop at step t of T costs
    ``-100 * (T - t + 1)``, as the planner's termination penalty already counts
    it. ``drop_charge="once"`` is the paper's eq. 10 as written.

    ## Starting State
    The settled rest state (PDDM's cube rest pose settled under the coupling
    tendons, the die dropped on the palm). With ``reset_noise_scale > 0`` the hand
    joints get uniform noise of that half-width (rad).

    ## Episode End
    Terminated when the cube drops; truncated after 100 steps by ``gym.make``.

    ## Arguments
    :param cube_size: edge length (m) in [0.045, 0.08]; 0.067 is PDDM's die.
    :param reset_noise_scale: see Starting State (default 0).
    :param drop_charge: ``"remaining"`` (default: a drop costs the penalty for every
        step it cuts off too) or ``"once"`` (the paper's eq. 10); see Rewards.
    :param episode_steps: the episode's step budget T that a drop is charged against
        (default 100, the registered ids' ``max_episode_steps``; pass the same value
        when ``gym.make(..., max_episode_steps=...)`` changes it).
    :param command_rate_limit: PDDM's rate limit: each commanded joint target within this
        many radians of the joint's position (default 0.3); ``None`` turns it off.
    :param render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
    :param width: frame width for ``"rgb_array"``.
    :param height: frame height for ``"rgb_array"``.
    :param physics: :class:`ptl_gym.hand.PhysicsOptions` (the documented defaults).

    ## Version History
    * v0: first version; since 2026-12-15 with PDDM's commanded-position rate limit
      (``command_rate_limit=0.3``) on by default, and a drop charged for the steps it
      cuts off (``drop_charge="remaining"``).
    """

    def __init__(
        self,
        cube_size: float = BIG_CUBE_SIZE,
        reset_noise_scale: float = 0.0,
        drop_charge: str = "remaining",
        episode_steps: int = EPISODE_STEPS,
        command_rate_limit: float | None = COMMAND_RATE_LIMIT,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        physics: PhysicsOptions = DEFAULT_PHYSICS,
    ) -> None:
        if drop_charge not in DROP_CHARGES:
            raise ValueError(f"drop_charge must be one of {DROP_CHARGES}, got {drop_charge!r}")
        if int(episode_steps) != episode_steps or episode_steps < 1:
            raise ValueError(f"episode_steps must be a whole number >= 1, got {episode_steps}")
        self.drop_charge, self.episode_steps = drop_charge, int(episode_steps)
        self.cube_size = check_cube_size(cube_size)
        scene = cube_scene(self.cube_size, physics)
        super().__init__(
            scene, OBS_DIM, render_mode, width, height, reset_noise_scale=reset_noise_scale,
            physics=physics, command_rate_limit=command_rate_limit,
        )  # fmt: skip
        self._qpos_adr = self.model.joint("OBJTx").qposadr[0]
        self._qvel_adr = self.model.joint("OBJTx").dofadr[0]
        self.task = CubeTask(drop_height=float(self.rest_qpos[self._qpos_adr + 2] - DROP_DEPTH))
        self._goal_mocap = self.model.body("goal").mocapid[0]
        self.goal_name = "left"
        self.goal = np.asarray(CUBE_GOALS[self.goal_name])

    def _reset_task(self) -> None:
        names = list(CUBE_GOALS)
        self.goal_name = names[int(self.np_random.integers(len(names)))]
        self.goal = np.asarray(CUBE_GOALS[self.goal_name], dtype=np.float64)
        self.data.mocap_quat[self._goal_mocap] = hinge_quat(self.goal)

    def _task_state(self) -> dict[str, Any]:
        return {"goal_name": self.goal_name}

    def _restore_task(self, state: dict[str, Any]) -> None:
        # the goal's marker (a mocap body) is in the physics state already
        self.goal_name = str(state["goal_name"])
        self.goal = np.asarray(CUBE_GOALS[self.goal_name], dtype=np.float64)

    def _get_obs(self, data: mujoco.MjData | None = None) -> np.ndarray:
        data = self.data if data is None else data
        q = data.qpos[self._qpos_adr : self._qpos_adr + 6]
        v = data.qvel[self._qvel_adr : self._qvel_adr + 6]
        return np.concatenate([data.qpos[:N_HAND_JOINTS], q, v, self.goal])

    def _step_info(self, obs: np.ndarray, next_obs: np.ndarray, dropped: bool) -> dict[str, Any]:
        info = self._common_info(next_obs, dropped)
        info["goal"] = self.goal_name
        return info

    def _charge_termination(self, reward: float, info: dict[str, Any]) -> float:
        if self.drop_charge == "once":
            return reward
        cut_off = max(0, self.episode_steps - self._step_count)
        charge = -self.task.drop_penalty * cut_off
        info["reward_drop"] += charge
        return reward + charge
