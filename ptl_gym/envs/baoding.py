"""Baoding balls: rotate two balls around each other in the palm."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from ptl_gym.envs.base import COMMAND_RATE_LIMIT, HandEnv, Scene, settled_scene
from ptl_gym.hand import (
    DEFAULT_PHYSICS,
    N_HAND_JOINTS,
    PhysicsOptions,
    add_palm_camera,
    compile_scene,
    hand_spec,
    set_hand_pose,
)
from ptl_gym.tasks.baoding import (
    BALL1_POS,
    BALL1_VEL,
    BALL2_POS,
    BALL2_VEL,
    OBS_DIM,
    TARGET1_XY,
    TARGET2_XY,
    BaodingTask,
    ChainBody,
    Hinge,
    PalmKinematics,
)

#: PDDM's big ball: radius (m) and mass (kg).
BIG_BALL_RADIUS = 0.028
BIG_BALL_MASS = 0.043
#: Our small ball (see docs/baoding.md for why this size).
SMALL_BALL_RADIUS = 0.022
#: Ball radii for which the rest pose holds both balls for 10 s (tested at both ends).
BALL_RADIUS_RANGE = (0.021, 0.036)
#: A ball whose centre is this far (m) below its rest height has left the hand.
DROP_DEPTH = 0.10
#: PDDM's Baoding rest pose of the hand (its keyframe), before settling.
PDDM_REST_POSE = np.array([
    0.0126, -0.398, 0.379, 0.0564, 1.167, 0.0407, 0.265, -0.136, 1.144, 0.045,
    0.074, 0.139, 1.112, 0.234, -0.022, -0.368, -0.000, 1.25, 0.152, -0.021,
    0.374, 0.0939, -0.126, -0.536,
])  # fmt: skip
#: Actions reach this fraction of the control range around the rest pose (PDDM).
ACTION_RANGE_FRACTION = 0.9
_SETTLE_SECONDS = 2.0
_BALL_COLOURS = ((1.0, 0.8, 0.31, 1.0), (0.84, 0.59, 0.53, 1.0))


def default_ball_mass(radius: float) -> float:
    """PDDM's 0.043 kg at 0.028 m, scaled with volume."""
    return BIG_BALL_MASS * (radius / BIG_BALL_RADIUS) ** 3


#: PDDM's target sites sit 0.07 m off the palm (palm-frame y), so with the wrist
#: flexed their world xy is that of a point above the finger cup the balls rest in.
TARGET_PALM_HEIGHT = -0.07
#: Where PDDM's keyframe puts the balls (world xy, m): the cup of the curled fingers.
BALL_DROP_CENTRE_XY = (0.0005, 0.0045)
BALL_DROP_Z = 0.22
#: A ball resting in the hand has its centre at least this high (palm cup ~0.14 m).
MIN_REST_HEIGHT = 0.1
#: A resting object moves less than this (m) in a further second of holding still.
MAX_REST_DRIFT = 0.002


def check_ball_radii(radii: Sequence[float]) -> tuple[float, float]:
    """Validate two ball radii against :data:`BALL_RADIUS_RANGE`."""
    values = tuple(float(r) for r in np.asarray(radii, dtype=float).ravel())
    if len(values) != 2:
        raise ValueError(f"ball_radii must hold two radii (metres), got {radii!r}")
    low, high = BALL_RADIUS_RANGE
    for r in values:
        if not np.isfinite(r) or not low <= r <= high:
            raise ValueError(
                f"ball radius {r} m is outside the allowed range [{low}, {high}] m "
                "(the range where both balls rest in the palm)"
            )
    return values  # type: ignore[return-value]


def _check_masses(
    masses: Sequence[float] | None, radii: tuple[float, float]
) -> tuple[float, float]:
    if masses is None:
        return default_ball_mass(radii[0]), default_ball_mass(radii[1])
    values = tuple(float(m) for m in np.asarray(masses, dtype=float).ravel())
    if len(values) != 2 or not all(np.isfinite(m) and 0 < m <= 1.0 for m in values):
        raise ValueError(f"ball_masses must be two masses in (0, 1] kg, got {masses!r}")
    return values  # type: ignore[return-value]


def palm_kinematics(
    model: mujoco.MjModel,
    hand_qpos: Sequence[int],
    sites: Sequence[str] = ("target1", "target2"),
) -> PalmKinematics:
    """The kinematic chain from the world to the body carrying the target ``sites``.

    :param model: the compiled scene.
    :param hand_qpos: ``qpos`` address of each observed hand joint, in observation
        order (obs[i] = qpos[hand_qpos[i]]), to map each hinge to its obs entry.
    :param sites: the target sites; they must share one body and one body-frame y.
    :raises ValueError: if the chain has a mocap body or a joint other than a hinge on
        an observed coordinate, or the sites disagree.
    """
    site_ids = [model.site(name).id for name in sites]
    bodies = {int(model.site_bodyid[s]) for s in site_ids}
    if len(bodies) != 1:
        raise ValueError(f"target sites {tuple(sites)} are on different bodies")
    heights = model.site_pos[site_ids, 1]
    if not np.all(heights == heights[0]):
        raise ValueError(f"target sites {tuple(sites)} sit at different palm heights {heights}")
    obs_of_qpos = {int(adr): i for i, adr in enumerate(hand_qpos)}
    chain = []
    body = bodies.pop()
    while body != 0:  # the world body is the identity frame
        name = model.body(body).name
        if model.body_mocapid[body] >= 0:
            raise ValueError(f"body {name!r} on the palm's chain is a mocap body")
        hinges = []
        for j in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
            qpos_adr = int(model.jnt_qposadr[j])
            if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE or qpos_adr not in obs_of_qpos:
                raise ValueError(
                    f"joint {model.joint(j).name!r} on the palm's chain is not a hinge "
                    "on an observed joint angle"
                )
            hinges.append(
                Hinge(
                    axis=tuple(float(v) for v in model.jnt_axis[j]),
                    anchor=tuple(float(v) for v in model.jnt_pos[j]),
                    obs_index=obs_of_qpos[qpos_adr],
                    ref=float(model.qpos0[qpos_adr]),
                )
            )
        chain.append(
            ChainBody(
                pos=tuple(float(v) for v in model.body_pos[body]),
                quat=tuple(float(v) for v in model.body_quat[body]),
                hinges=tuple(hinges),
            )
        )
        body = int(model.body_parentid[body])
    return PalmKinematics(chain=tuple(reversed(chain)), target_palm_y=float(heights[0]))


@functools.lru_cache(maxsize=16)
def baoding_scene(
    radii: tuple[float, float], masses: tuple[float, float], physics: PhysicsOptions
) -> Scene:
    """Compile the Baoding scene for these balls and let it settle into its rest state."""
    spec = hand_spec(physics)
    palm = spec.body("palm")
    task = BaodingTask(drop_heights=(0.0, 0.0))
    start_xz = task.target_palm_xz(0)
    for i, (radius, mass) in enumerate(zip(radii, masses, strict=True), start=1):
        material = spec.add_material()
        material.name = f"MatBall{i}"
        material.rgba = list(_BALL_COLOURS[i - 1])
        material.specular, material.shininess = 0.1, 0.1
        ball = spec.worldbody.add_body()
        ball.name = f"ball{i}"
        ball.add_freejoint().name = f"ball{i}_free"
        geom = ball.add_geom()
        geom.name = f"ball{i}_geom"
        geom.type = mujoco.mjtGeom.mjGEOM_SPHERE
        geom.size = [radius, 0.0, 0.0]
        geom.mass = mass
        geom.condim = 4
        geom.friction = list(physics.object_friction)
        geom.material = material.name
        site = palm.add_site()
        site.name = f"target{i}"
        site.type = mujoco.mjtGeom.mjGEOM_SPHERE
        site.size = [0.007, 0.0, 0.0]
        site.rgba = list(_BALL_COLOURS[i - 1][:3]) + [0.6]
        site.pos = [start_xz[i - 1, 0], TARGET_PALM_HEIGHT, start_xz[i - 1, 1]]
    add_palm_camera(spec)
    model = compile_scene(spec)

    data = mujoco.MjData(model)
    pose = set_hand_pose(model, data, PDDM_REST_POSE)
    # Drop the balls side by side (ball 1 on the little-finger side, as PDDM) into
    # the finger cup, 1.5 mm apart, and let them roll into place.
    cx, cy = BALL_DROP_CENTRE_XY
    sides = (-(radii[0] + 0.0015), radii[1] + 0.0015)
    for i, dx in enumerate(sides):
        adr = model.joint(f"ball{i + 1}_free").qposadr[0]
        data.qpos[adr : adr + 3] = (cx + dx, cy, BALL_DROP_Z)
        data.qpos[adr + 3 : adr + 7] = (1.0, 0.0, 0.0, 0.0)
    balls = [(f"ball {i} (radius {radii[i - 1]} m)", model.joint(f"ball{i}_free").qposadr[0])
             for i in (1, 2)]  # fmt: skip
    return settled_scene(model, data, pose, balls, settle_seconds=_SETTLE_SECONDS,
                         min_rest_height=MIN_REST_HEIGHT, max_rest_drift=MAX_REST_DRIFT,
                         action_fraction=ACTION_RANGE_FRACTION,
                         allowed=f"allowed radii are {BALL_RADIUS_RANGE} m")  # fmt: skip


class BaodingEnv(HandEnv):
    """Baoding balls on the 24-DoF Adroit hand (PDDM's task, PTL paper Sec. IV).

    ## Description
    Two balls lie in the palm of a palm-up hand. Two targets move on an ellipse in
    the palm frame (radii 0.02 m across and 0.036 m along the palm, centre
    (0.005, 0.055) m), half a turn apart, one revolution every ``period`` steps.
    The hand must keep each ball under its target and never drop one.

    ## Action Space
    ``Box(-1, 1, (24,), float32)``: one position target per actuator, in the joint
    order WRJ1, WRJ0, FFJ3..0, MFJ3..0, RFJ3..0, LFJ4..0, THJ4..0. 0 holds the rest
    pose; +1 / -1 reach 0.9 of the way to the top / bottom of each control range.
    Finite out-of-range actions are clipped; NaN, infinite or misshaped ones raise
    ``ValueError``.

    ## Observation Space
    ``Box(-inf, inf, (40,), float64)``, the same for every ball size:

    | index | observation | unit |
    |---|---|---|
    | 0-23 | hand joint positions (action order) | rad |
    | 24-26 | ball 1 position (world) | m |
    | 27-29 | ball 1 linear velocity (world) | m/s |
    | 30-32 | ball 2 position (world) | m |
    | 33-35 | ball 2 linear velocity (world) | m/s |
    | 36-37 | target 1 xy (world) | m |
    | 38-39 | target 2 xy (world) | m |

    ## Rewards
    Eq. 8 of the paper on the next observation: ``-5 * d1 - 5 * d2 - 500 * drop -
    500 * wrist``, where ``d_i`` is the xy distance of ball i to target i, ``drop``
    is 1 when a ball's centre is more than 0.10 m below its rest height and
    ``wrist`` is 1 when WRJ0 (obs[1]) exceeds 0.15 rad. The score (eq. 9) is
    ``-(d1 + d2)``. ``info`` has ``score``, ``is_drop``, ``is_success`` (score >= ST
    = -0.02), the four reward terms, ``rotation`` (angle the line from ball 1 to
    ball 2 has turned in the commanded sense, rad) and ``target_rotation`` (angle
    the targets turned); their ratio is the rotation progress.

    ## Starting State
    The settled rest state: PDDM's rest pose let settle under the Adroit coupling
    tendons, balls at the targets' start angles (3pi/4 and -pi/4). With
    ``reset_noise_scale > 0`` the hand joints get uniform noise of that half-width
    (rad) and each ball's xy uniform noise of that fraction of its radius.

    ## Episode End
    Terminated when a ball drops; truncated after 100 steps by ``gym.make``.

    ## Arguments
    :param ball_radii: radii of ball 1 and ball 2 (m), each in [0.021, 0.036].
    :param ball_masses: masses (kg); default scales PDDM's 0.043 kg at 0.028 m with volume.
    :param direction: ``"ccw"`` (default) or ``"cw"``.
    :param period: control steps per revolution of the targets (default 60).
    :param reset_noise_scale: see Starting State (default 0).
    :param command_rate_limit: PDDM's rate limit: each commanded joint target within this
        many radians of the joint's position (default 0.3); ``None`` turns it off.
    :param render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
    :param width: frame width for ``"rgb_array"``.
    :param height: frame height for ``"rgb_array"``.
    :param physics: :class:`ptl_gym.hand.PhysicsOptions` (the documented defaults).

    ## Version History
    * v0: first version; since 2026-12-15 with PDDM's commanded-position rate limit
      (``command_rate_limit=0.3``) on by default.
    """

    def __init__(
        self,
        ball_radii: Sequence[float] = (BIG_BALL_RADIUS, BIG_BALL_RADIUS),
        ball_masses: Sequence[float] | None = None,
        direction: str = "ccw",
        period: int = 60,
        reset_noise_scale: float = 0.0,
        command_rate_limit: float | None = COMMAND_RATE_LIMIT,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        physics: PhysicsOptions = DEFAULT_PHYSICS,
    ) -> None:
        radii = check_ball_radii(ball_radii)
        masses = _check_masses(ball_masses, radii)
        scene = baoding_scene(radii, masses, physics)
        super().__init__(
            scene, OBS_DIM, render_mode, width, height, reset_noise_scale=reset_noise_scale,
            physics=physics, command_rate_limit=command_rate_limit,
        )  # fmt: skip
        self.ball_radii, self.ball_masses = radii, masses
        self._target_sites = [self.model.site(f"target{i}").id for i in (1, 2)]
        # Gather indices, resolved once: named lookups per step cost more than the copy.
        ball_qpos = [self._ball_qpos(i) for i in (0, 1)]
        ball_qvel = [self.model.joint(f"ball{i}_free").dofadr[0] for i in (1, 2)]
        self._qpos_index = np.r_[0:N_HAND_JOINTS, ball_qpos[0], ball_qpos[1]]
        self._qvel_index = np.r_[ball_qvel[0] : ball_qvel[0] + 3, ball_qvel[1] : ball_qvel[1] + 3]
        ball_z = [self.rest_qpos[self._ball_qpos(i)][2] for i in (0, 1)]
        self.task = BaodingTask(
            drop_heights=(ball_z[0] - DROP_DEPTH, ball_z[1] - DROP_DEPTH),
            direction=direction,
            period=period,
            palm_kinematics=palm_kinematics(self.model, self._qpos_index[:N_HAND_JOINTS]),
            interchangeable_balls=radii[0] == radii[1] and masses[0] == masses[1],
        )
        self._rotation = 0.0

    def _ball_qpos(self, i: int) -> slice:
        adr = self.model.joint(f"ball{i + 1}_free").qposadr[0]
        return slice(adr, adr + 3)

    def _place_targets(self, model: mujoco.MjModel | None = None, step: int | None = None) -> None:
        model = self.model if model is None else model
        xz = self.task.target_palm_xz(self._step_count if step is None else step)
        for i, site in enumerate(self._target_sites):
            model.site_pos[site] = (xz[i, 0], TARGET_PALM_HEIGHT, xz[i, 1])

    def _prepare_obs_model(self, model: mujoco.MjModel, step: int) -> None:
        self._place_targets(model, step)

    def _perturb_rest(self, qpos: np.ndarray) -> np.ndarray:
        qpos = super()._perturb_rest(qpos)
        for i, radius in enumerate(self.ball_radii):
            xy = self.np_random.uniform(-1.0, 1.0, size=2) * self.reset_noise_scale * radius
            qpos[self._ball_qpos(i)][:2] += xy
        return qpos

    def _reset_task(self) -> None:
        self._place_targets()
        self._rotation = 0.0

    def _task_state(self) -> dict[str, Any]:
        return {"rotation": self._rotation}

    def _restore_task(self, state: dict[str, Any]) -> None:
        self._rotation = float(state["rotation"])
        self._place_targets()

    def _before_substeps(self) -> None:
        self._place_targets()

    def _after_substeps(self) -> None:
        # mj_step leaves kinematics one substep old; targets are read in world frame.
        mujoco.mj_kinematics(self.model, self.data)

    def _get_obs(self, data: mujoco.MjData | None = None) -> np.ndarray:
        data = self.data if data is None else data
        obs = np.empty(OBS_DIM)
        qpos = data.qpos[self._qpos_index]
        qvel = data.qvel[self._qvel_index]
        obs[:N_HAND_JOINTS] = qpos[:N_HAND_JOINTS]
        obs[BALL1_POS], obs[BALL2_POS] = qpos[24:27], qpos[27:30]
        obs[BALL1_VEL], obs[BALL2_VEL] = qvel[0:3], qvel[3:6]
        obs[TARGET1_XY] = data.site_xpos[self._target_sites[0], :2]
        obs[TARGET2_XY] = data.site_xpos[self._target_sites[1], :2]
        return obs

    def _step_info(self, obs: np.ndarray, next_obs: np.ndarray, dropped: bool) -> dict[str, Any]:
        self._rotation += float(self.task.rotation_increment(obs, next_obs))
        info = self._common_info(next_obs, dropped)
        info["rotation"] = self._rotation
        info["target_rotation"] = self.task.target_rotation(self._step_count)
        return info
