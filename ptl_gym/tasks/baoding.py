"""Baoding balls: eq. 8 (reward) and eq. 9 (score) of the PTL paper, batched."""

from __future__ import annotations

import functools
import math
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ptl_gym.tasks._array import as_float, euclidean_distance

N_HAND = 24
#: Observation layout (40): 24 hand joints, ball 1 pos/vel, ball 2 pos/vel, targets xy.
BALL1_POS = slice(24, 27)
BALL1_VEL = slice(27, 30)
BALL2_POS = slice(30, 33)
BALL2_VEL = slice(33, 36)
TARGET1_XY = slice(36, 38)
TARGET2_XY = slice(38, 40)
OBS_DIM = 40
WRIST_INDEX = 1  # WRJ0, the wrist's flexion joint
#: The wrist angles (WRJ1, WRJ0): the only observed joints between the world and the palm.
WRIST_OBS = slice(0, 2)


# --- numpy/torch dual helpers ----------------------------------------------------------
def _is_torch(x: Any) -> bool:
    # torch is only looked up, never imported: the task must not need it for numpy callers
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _float_array(x: Any, like: Any = None) -> Any:
    """``x`` as a float array of ``like``'s kind (torch dtype/device, or numpy dtype)."""
    if like is not None and _is_torch(like):
        import torch

        dtype = like.dtype if like.is_floating_point() else torch.get_default_dtype()
        return torch.as_tensor(x, dtype=dtype, device=like.device)
    if _is_torch(x):
        return x if x.is_floating_point() else x.to(sys.modules["torch"].get_default_dtype())
    x = np.asarray(x)
    if like is not None and np.issubdtype(np.asarray(like).dtype, np.floating):
        return x.astype(np.asarray(like).dtype, copy=False)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def _xp(x: Any) -> Any:
    if _is_torch(x):
        import torch

        return torch
    return np


def _quat_to_matrix(quat: tuple[float, float, float, float]) -> np.ndarray:
    w, x, y, z = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _trig_basis(wrist: Any) -> Any:
    """(..., 9): the products of (1, cos q, sin q) of the two wrist angles."""
    xp = _xp(wrist)
    if xp is not np:
        wrist = wrist.contiguous()  # torch's cos and sin run ~30x slower on strided views
    join = xp.concatenate if xp is np else xp.cat
    trig = join([xp.ones_like(wrist), xp.cos(wrist), xp.sin(wrist)], -1)  # (..., 6)
    a, b = trig[..., 0::2], trig[..., 1::2]  # (1, cos, sin) of each angle
    return (a[..., :, None] * b[..., None, :]).reshape(tuple(wrist.shape[:-1]) + (9,))


@dataclass(frozen=True)
class Hinge:
    """A hinge joint of a body: rotation about ``axis`` through ``anchor`` (MuJoCo's).

    :param axis: unit axis in the body frame.
    :param anchor: a point on the axis in the body frame (m).
    :param obs_index: observation entry that holds the joint angle (rad).
    :param ref: joint angle of the body's reference pose (MuJoCo's ``qpos0``).
    """

    axis: tuple[float, float, float]
    anchor: tuple[float, float, float]
    obs_index: int
    ref: float = 0.0


@dataclass(frozen=True)
class ChainBody:
    """One body of a kinematic chain: its pose in its parent's frame and its hinges."""

    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]  # MuJoCo order (w, x, y, z)
    hinges: tuple[Hinge, ...] = ()


@dataclass(frozen=True)
class PalmKinematics:
    """World pose of the palm as a function of the wrist angles, and where the targets sit.

    Built from the compiled model by :func:`ptl_gym.envs.baoding.palm_kinematics`;
    plain tuples, so a task holding it stays picklable, hashable and simulator-free.

    :param chain: the bodies from the world's child down to the palm, in order.
    :param target_palm_y: palm-frame y of both target sites (m).
    """

    chain: tuple[ChainBody, ...]
    target_palm_y: float

    def __post_init__(self) -> None:
        for body in self.chain:
            for hinge in body.hinges:
                if not WRIST_OBS.start <= hinge.obs_index < WRIST_OBS.stop:
                    raise ValueError(
                        f"a hinge between the world and the palm is driven by "
                        f"obs[{hinge.obs_index}]; known targets assume only the wrist "
                        f"angles obs[{WRIST_OBS.start}:{WRIST_OBS.stop}] move the palm"
                    )

    def palm_pose(self, wrist: Any) -> tuple[Any, Any]:
        """World rotation (..., 3, 3) and position (..., 3) of the palm.

        One product per element instead of the chain's small matrix products: every
        entry of the pose is bilinear in ``(1, cos q, sin q)`` of the two hinges
        (Rodrigues' formula is affine in them), so it is ``basis @ coefficients``
        with the 9 products as the basis; the coefficients are fitted once, exactly
        (to rounding), on the chain's own poses (:meth:`chain_pose`).

        :param wrist: wrist angles (..., 2) = ``obs[..., 0:2]``, numpy or torch.
        """
        wrist = _float_array(wrist)
        flat = _trig_basis(wrist) @ _float_array(self._pose_coefficients, wrist)
        lead = tuple(wrist.shape[:-1])
        return flat[..., :9].reshape(lead + (3, 3)), flat[..., 9:]

    @functools.cached_property
    def _pose_coefficients(self) -> np.ndarray:
        # (9, 12): rotation entries then position, from 32 random wrist poses
        wrist = np.random.default_rng(0).uniform(-np.pi, np.pi, size=(32, 2))
        rot, pos = self.chain_pose(wrist)
        targets = np.concatenate([rot.reshape(-1, 9), pos], axis=1)
        coefficients, *_ = np.linalg.lstsq(_trig_basis(wrist), targets, rcond=None)
        return coefficients

    def chain_pose(self, wrist: Any) -> tuple[Any, Any]:
        """:meth:`palm_pose` composed body by body, as MuJoCo's ``mj_kinematics`` does."""
        wrist = _float_array(wrist)
        xp = _xp(wrist)
        rot: Any = _float_array(np.eye(3), wrist)
        pos: Any = _float_array(np.zeros(3), wrist)
        # Composed as MuJoCo's mj_kinematics does, so the result matches it to rounding.
        for body in self.chain:
            pos = pos + rot @ _float_array(body.pos, wrist)
            rot = rot @ _float_array(_quat_to_matrix(body.quat), wrist)
            for hinge in body.hinges:
                anchor_local = _float_array(hinge.anchor, wrist)
                anchor = pos + rot @ anchor_local
                angle = wrist[..., hinge.obs_index - WRIST_OBS.start] - hinge.ref
                axis = np.asarray(hinge.axis, dtype=np.float64)
                axis = axis / np.linalg.norm(axis)
                k = np.array([
                    [0.0, -axis[2], axis[1]],
                    [axis[2], 0.0, -axis[0]],
                    [-axis[1], axis[0], 0.0],
                ])  # fmt: skip
                s = xp.sin(angle)[..., None, None]
                c = xp.cos(angle)[..., None, None]
                eye = _float_array(np.eye(3), wrist)
                # Rodrigues' formula
                turn = eye + s * _float_array(k, wrist) + (1 - c) * _float_array(k @ k, wrist)
                rot = rot @ turn
                pos = anchor - rot @ anchor_local
        return rot, pos


@dataclass(frozen=True)
class BaodingTask:
    """Constants and reward/score/termination of the Baoding task.

    Picklable and free of simulator state, so ``VecEnv.get_attr("task")`` can ship it.

    :param drop_heights: world height (m) of each ball's centre below which it has dropped.
    :param direction: ``"ccw"`` (targets turn with increasing angle) or ``"cw"``.
    :param period: control steps per revolution of the targets.
    :param palm_kinematics: the palm's kinematic chain, which :meth:`target_phase` and
        :meth:`targets_xy` need; :class:`~ptl_gym.envs.baoding.BaodingEnv` sets it.
    """

    drop_heights: tuple[float, float]
    direction: str = "ccw"
    period: int = 60
    distance_weight: float = 5.0
    drop_penalty: float = 500.0
    wrist_penalty: float = 500.0
    wrist_threshold: float = 0.15
    #: Target ellipse in the palm frame (x across the palm, z towards the fingers), m.
    ellipse_center: tuple[float, float] = (0.005, 0.055)
    ellipse_radii: tuple[float, float] = (0.02, 0.036)
    start_angles: tuple[float, float] = (3 * math.pi / 4, -math.pi / 4)
    #: Paper's success thresholds: RT on the rollout's total reward, ST on the mean final score.
    reward_threshold: float = -20.0
    score_threshold: float = -0.02
    hand_obs_indices: tuple[int, ...] = field(default=tuple(range(N_HAND)))
    #: Palm kinematics for exact target prediction; set by the env, ``None`` otherwise.
    palm_kinematics: PalmKinematics | None = None
    #: The two balls have the same radius and mass, so swapping them is a symmetry.
    interchangeable_balls: bool = False

    def __post_init__(self) -> None:
        if self.palm_kinematics is not None and not isinstance(
            self.palm_kinematics, PalmKinematics
        ):
            raise TypeError(
                f"palm_kinematics must be a PalmKinematics or None, got "
                f"{type(self.palm_kinematics).__name__}"
            )
        if self.direction not in ("ccw", "cw"):
            raise ValueError(f"direction must be 'ccw' or 'cw', got {self.direction!r}")
        if int(self.period) != self.period or self.period < 1:
            raise ValueError(f"period must be a positive whole number of steps, got {self.period}")

    @property
    def sign(self) -> float:
        """+1 for counter-clockwise, -1 for clockwise."""
        return 1.0 if self.direction == "ccw" else -1.0

    # --- goals -----------------------------------------------------------------------
    def target_angles(self, step: int) -> np.ndarray:
        """Angles (rad) on the ellipse of the two targets after ``step`` control steps."""
        turned = self.sign * 2.0 * math.pi * step / self.period
        return np.asarray(self.start_angles) + turned

    def target_palm_xz(self, step: int) -> np.ndarray:
        """Palm-frame (x, z) of the two targets after ``step`` steps, shape (2, 2)."""
        angles = self.target_angles(step)
        cx, cz = self.ellipse_center
        rx, rz = self.ellipse_radii
        return np.stack([cx + rx * np.cos(angles), cz + rz * np.sin(angles)], axis=-1)

    def target_rotation(self, step: int) -> float:
        """Angle (rad) the targets have turned after ``step`` steps, in the commanded sense."""
        return 2.0 * math.pi * step / self.period

    # --- known targets: exact future targets from the wrist angles --------------------
    @property
    def known_targets_available(self) -> bool:
        """Whether this task can compute exact targets (it holds the palm kinematics)."""
        return self.palm_kinematics is not None

    def _kinematics(self) -> PalmKinematics:
        if self.palm_kinematics is None:
            raise RuntimeError(
                "known targets need the env-built task: this BaodingTask has no palm "
                "kinematics (palm_kinematics=None). Use the task of a BaodingEnv "
                "(env.unwrapped.task or VecEnv.get_attr('task')), which reads them from "
                "its MuJoCo model."
            )
        return self.palm_kinematics

    def phase_step(self, steps: Any) -> Any:
        """Angle (rad) target 1 advances on the ellipse in ``steps`` control steps."""
        return self.sign * 2.0 * math.pi * steps / self.period

    def target_phase(self, obs: Any) -> Any:
        """Ellipse angle (rad, in [-pi, pi]) of target 1 in observations (..., 40).

        Inverts the observed world xy of target 1 through the palm pose of the same
        observation's wrist angles. numpy or torch, any leading shape.
        """
        kin = self._kinematics()
        obs = _float_array(obs)
        rot, pos = kin.palm_pose(obs[..., WRIST_OBS])
        # World xy = pos_xy + R[:2, 0] x + R[:2, 1] y + R[:2, 2] z with y known: solve
        # the 2x2 system for (x, z) by Cramer's rule, batched.
        u = obs[..., TARGET1_XY] - pos[..., :2] - rot[..., :2, 1] * kin.target_palm_y
        a, b = rot[..., 0, 0], rot[..., 0, 2]
        c, d = rot[..., 1, 0], rot[..., 1, 2]
        det = a * d - b * c
        x = (d * u[..., 0] - b * u[..., 1]) / det
        z = (a * u[..., 1] - c * u[..., 0]) / det
        (cx, cz), (rx, rz) = self.ellipse_center, self.ellipse_radii
        return _xp(obs).arctan2((z - cz) / rz, (x - cx) / rx)

    def targets_xy(self, phase: Any, wrist: Any) -> Any:
        """World xy (..., 4) = [t1x, t1y, t2x, t2y] of the targets, as in ``obs[..., 36:40]``.

        :param phase: ellipse angle of target 1 (...,), e.g.
            ``target_phase(obs0) + phase_step(k)``; target 2 keeps its start offset.
        :param wrist: wrist angles (..., 2) = ``obs[..., 0:2]`` at the same step.
            Leading shapes broadcast; numpy or torch, computed in ``wrist``'s float
            dtype (torch wins over numpy).
        """
        if _is_torch(phase) and not _is_torch(wrist):
            wrist = _float_array(wrist, phase)
        wrist = _float_array(wrist)
        phase = _float_array(phase, wrist)
        xp = _xp(wrist)
        lead = tuple(np.broadcast_shapes(tuple(phase.shape), tuple(wrist.shape[:-1])))
        # Element-major rows (one contiguous row per quantity): every op below is one
        # pass over contiguous memory (torch's trig runs ~30x slower on strided views).
        q = xp.broadcast_to(wrist, lead + (2,)).reshape(-1, 2).T
        q = q.contiguous() if xp is not np else np.ascontiguousarray(q)
        c1, s1, c2, s2 = xp.cos(q[0]), xp.sin(q[0]), xp.cos(q[1]), xp.sin(q[1])
        basis = xp.stack([xp.ones_like(c1), c2, s2, c1, c1 * c2, c1 * s2, s1, s1 * c2, s1 * s2])
        # A target's world xy is v0 + cos(angle) vc + sin(angle) vs, each v linear in
        # the wrist's trig basis: one product gives all three.
        v = _float_array(self._target_coefficients.T, wrist) @ basis  # (6, M)
        angle = xp.broadcast_to(phase, lead).reshape(-1)
        offset = self.start_angles[1] - self.start_angles[0]
        rows = []
        for target_angle in (angle, angle + offset):
            cos, sin = xp.cos(target_angle), xp.sin(target_angle)
            rows += [v[0] + cos * v[2] + sin * v[4], v[1] + cos * v[3] + sin * v[5]]
        return xp.stack(rows, -1).reshape(lead + (4,))

    @functools.cached_property
    def _target_coefficients(self) -> np.ndarray:
        # (9, 6): v0, vc, vs of a target at palm (cx + rx cos, y, cz + rz sin)
        kin = self._kinematics()
        coefficients = kin._pose_coefficients  # (9, 12): rot row-major, then pos
        rot = coefficients[:, :9].reshape(9, 3, 3)
        pos = coefficients[:, 9:]
        (cx, cz), (rx, rz) = self.ellipse_center, self.ellipse_radii
        v0 = pos[:, :2] + rot[:, :2, 0] * cx + rot[:, :2, 1] * kin.target_palm_y
        v0 = v0 + rot[:, :2, 2] * cz
        return np.concatenate([v0, rot[:, :2, 0] * rx, rot[:, :2, 2] * rz], axis=1)

    def ball_pair_phase(self, obs: Any) -> Any:
        """Ellipse angle (rad, in [-pi, pi]) of target 1 that the balls' line matches.

        The targets sit half a turn apart, so the palm-frame line from target 1 to
        target 2 is ``-2 (rx cos a, rz sin a)`` at angle ``a``; the same inversion of
        the line from ball 1 to ball 2 says where, in target 1's angle, the pair of
        balls has turned to (balls off the ellipse give the nearest such angle).
        Equals :meth:`target_phase` when the balls sit on their targets. numpy or
        torch, any leading shape.
        """
        kin = self._kinematics()
        obs = _float_array(obs)
        rot, _ = kin.palm_pose(obs[..., WRIST_OBS])
        line = obs[..., BALL2_POS] - obs[..., BALL1_POS]
        x = (rot[..., :, 0] * line).sum(-1)  # palm axes are the rotation's columns
        z = (rot[..., :, 2] * line).sum(-1)
        rx, rz = self.ellipse_radii
        return _xp(obs).arctan2(-z / rz, -x / rx)

    def known_target_states(self, trajectory: Any, lead: float | None = None) -> Any:
        """Predicted states with the exact targets written in (for a planner).

        ``trajectory`` (H + 1, ..., 40) starts with the real observation; the targets
        of every later state become those of that many steps on, placed with that
        state's (predicted) wrist angles. Writes in place and returns ``trajectory``.

        :param lead: None (default): the task's own targets. A number (rad): the most
            the targets may start ahead of where the balls have turned to
            (:meth:`ball_pair_phase`). Targets further ahead, or more than a quarter
            turn behind the balls (on a cycle: far ahead), start ``lead`` ahead of
            the balls instead; either way they then move at the task's pace. Balls
            that fell behind are so asked to go on turning from where they are, not
            to make up the lost angle (or, past half a turn, to turn back); balls
            that keep up see the task's targets.
        """
        start = trajectory[0]
        if lead is None:
            phase = self.target_phase(start)  # (...)
        elif (
            isinstance(lead, bool)
            or not isinstance(lead, (int, float))
            or not (math.isfinite(lead) and lead >= 0)
        ):
            raise ValueError(f"lead must be None or a finite number >= 0 (rad), got {lead!r}")
        else:
            balls = self.ball_pair_phase(start)
            xp = _xp(balls)
            ahead = self.sign * (self.target_phase(start) - balls)
            ahead = xp.remainder(ahead + math.pi, 2 * math.pi) - math.pi  # in [-pi, pi)
            kept = (ahead >= -math.pi / 2) & (ahead <= lead)
            phase = balls + self.sign * xp.where(kept, ahead, xp.full_like(ahead, lead))
        horizon = trajectory.shape[0] - 1
        steps = _float_array(np.arange(1, horizon + 1), start)
        steps = steps.reshape((horizon,) + (1,) * phase.ndim)
        wrist = trajectory[1:, ..., WRIST_OBS]
        trajectory[1:, ..., TARGET1_XY.start : TARGET2_XY.stop] = self.targets_xy(
            phase + self.phase_step(steps), wrist
        )
        return trajectory

    # --- symmetry --------------------------------------------------------------------
    def observation_symmetries(self) -> list[np.ndarray]:
        """Index permutations of the observation under which the dynamics are unchanged.

        With interchangeable balls, swapping the balls' position and velocity blocks
        and the two targets maps a transition to another valid one (PDDM's
        ``duplicateData_switchObjs``); the action is unchanged. None otherwise.
        """
        if not self.interchangeable_balls:
            return []
        perm = np.arange(OBS_DIM)
        for a, b in ((BALL1_POS, BALL2_POS), (BALL1_VEL, BALL2_VEL), (TARGET1_XY, TARGET2_XY)):
            perm[a], perm[b] = np.arange(OBS_DIM)[b], np.arange(OBS_DIM)[a]
        return [perm]

    # --- reward, score, termination --------------------------------------------------
    def distances(self, obs: Any) -> tuple[Any, Any]:
        """xy distance of each ball to its target."""
        d1 = euclidean_distance(obs[..., BALL1_POS][..., :2], obs[..., TARGET1_XY])
        d2 = euclidean_distance(obs[..., BALL2_POS][..., :2], obs[..., TARGET2_XY])
        return d1, d2

    def is_drop(self, obs: Any, margin: float = 0.0) -> Any:
        """True where either ball is below its drop height (raised by ``margin``, m)."""
        return (obs[..., BALL1_POS.start + 2] < self.drop_heights[0] + margin) | (
            obs[..., BALL2_POS.start + 2] < self.drop_heights[1] + margin
        )

    def is_wrist_too_high(self, obs: Any) -> Any:
        """True where the wrist (WRJ0) is lifted above the threshold."""
        return obs[..., WRIST_INDEX] > self.wrist_threshold

    def reward_terms(self, next_obs: Any, drop_margin: float = 0.0) -> dict[str, Any]:
        """The four terms of eq. 8, each already weighted; their sum is the reward.

        :param drop_margin: count a drop this far (m) above the drop heights (see
            :meth:`reward_fn`); 0 is eq. 8.
        """
        d1, d2 = self.distances(next_obs)
        dropped = self.is_drop(next_obs, drop_margin)
        return {
            "reward_distance_1": -self.distance_weight * d1,
            "reward_distance_2": -self.distance_weight * d2,
            "reward_drop": -self.drop_penalty * as_float(dropped),
            "reward_wrist": -self.wrist_penalty * as_float(self.is_wrist_too_high(next_obs)),
        }

    def reward_fn(
        self, obs: Any, action: Any, next_obs: Any, drop_margin: float = 0.0
    ) -> tuple[Any, Any]:
        """Eq. 8 on the next observation, and whether the episode terminates (a drop).

        :param drop_margin: a planner's safety margin (m): a ball this far above its
            drop height already counts as dropped (penalty and termination). The env
            uses 0, eq. 8 itself.
        """
        del obs, action  # the reward depends on the state reached only
        terms = self.reward_terms(next_obs, drop_margin)
        reward = (
            terms["reward_distance_1"]
            + terms["reward_distance_2"]
            + terms["reward_drop"]
            + terms["reward_wrist"]
        )
        return reward, self.is_drop(next_obs, drop_margin)

    def score_fn(self, obs: Any) -> Any:
        """Eq. 9: minus the summed xy distances of the balls to their targets."""
        d1, d2 = self.distances(obs)
        return -(d1 + d2)

    # --- rotation progress (numpy only: a diagnostic, not part of the reward) --------
    def ball_line_angle(self, obs: np.ndarray) -> np.ndarray:
        """World-frame angle of the line from ball 1 to ball 2."""
        delta = obs[..., BALL2_POS][..., :2] - obs[..., BALL1_POS][..., :2]
        return np.arctan2(delta[..., 1], delta[..., 0])

    def rotation_increment(self, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """Signed angle the ball line turned between two observations, commanded sense +."""
        turn = self.ball_line_angle(next_obs) - self.ball_line_angle(obs)
        wrapped = (turn + np.pi) % (2 * np.pi) - np.pi
        return self.sign * wrapped
