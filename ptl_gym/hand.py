"""The 24-DoF hand scene, assembled at run time from the Adroit hand of gymnasium-robotics.

No model file of the hand is copied into this repository: the XML and mesh files
that ``gymnasium-robotics`` installs under ``envs/assets/adroit_hand`` are read at
run time and handed to :class:`mujoco.MjSpec` through its ``include`` and
``assets`` dictionaries. This module then mounts the hand palm-up where PDDM
mounts its Shadow hand, sets the physics options explicitly (see
:class:`PhysicsOptions`) and leaves objects, targets and task cameras to the
environments, which add them through the same spec.

Where the options differ from the two references:

==========================  ==================  ==========================  ==================
option                      gymnasium-robotics  PDDM (mujoco-py)            here
==========================  ==================  ==========================  ==================
timestep                    0.002 s             0.0025 s                    0.0025 s
substeps per action         5 (Adroit envs)     40                          40
solver iterations           20                  20                          20
noslip iterations           20                  0                           0 (see below)
hand geom friction          1, 0.5, 0.01        1, 0.005, 0.001             1, 0.005, 0.001
object friction             1, 0.005, 1e-4      1, 0.005, 1e-4 (default)    1, 0.005, 1e-4
wrist position gain kp      10                  5                           5
finger position gain kp     1                   1                           1
==========================  ==================  ==========================  ==================

``noslip_iterations=0`` halves the cost of a control step against the Adroit
default of 20 and leaves rest-pose and random-policy behaviour unchanged;
``tests/test_physics_choice.py`` checks that claim on every task.
"""

from __future__ import annotations

import copy
import functools
import importlib.metadata
import importlib.util
import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

ADROIT_PACKAGE = "gymnasium-robotics"
ADROIT_SUBDIR = ("envs", "assets", "adroit_hand")
ADROIT_INCLUDES = ("adroit_assets.xml", "adroit_model.xml")
ADROIT_RESOURCE_DIRS = ("resources/meshes", "resources/textures")

#: Hand joints in observation/action order (the Adroit order, also PDDM's).
HAND_JOINTS: tuple[str, ...] = (
    "WRJ1", "WRJ0",
    "FFJ3", "FFJ2", "FFJ1", "FFJ0",
    "MFJ3", "MFJ2", "MFJ1", "MFJ0",
    "RFJ3", "RFJ2", "RFJ1", "RFJ0",
    "LFJ4", "LFJ3", "LFJ2", "LFJ1", "LFJ0",
    "THJ4", "THJ3", "THJ2", "THJ1", "THJ0",
)  # fmt: skip
N_HAND_JOINTS = len(HAND_JOINTS)

#: World pose of the body that carries the Adroit forearm. With the Adroit wrist
#: 0.396 m up the forearm, this puts the wrist exactly where PDDM's is
#: ((0, -0.144, 0.19) in the world), so PDDM's object positions carry over.
MOUNT_POS = (0.0, -0.54, 0.19)
MOUNT_EULER = (-math.pi / 2, 0.0, 0.0)


class AdroitAssetsError(RuntimeError):
    """The Adroit hand files of gymnasium-robotics are missing or not as expected."""


@dataclass(frozen=True)
class PhysicsOptions:
    """Physics settings applied to every scene; defaults are the documented choice.

    :param timestep: simulator timestep in seconds.
    :param frame_skip: simulator steps per control step (0.0025 s x 40 = 10 Hz).
    :param iterations: constraint solver iterations.
    :param noslip_iterations: noslip solver iterations (0 disables it).
    :param wrist_kp: position gain of the two wrist actuators.
    :param finger_kp: position gain of the 22 finger and thumb actuators.
    :param hand_friction: sliding, torsional, rolling friction of hand collision geoms.
    :param object_friction: the same for the manipulated objects.
    """

    timestep: float = 0.0025
    frame_skip: int = 40
    iterations: int = 20
    noslip_iterations: int = 0
    wrist_kp: float = 5.0
    finger_kp: float = 1.0
    hand_friction: tuple[float, float, float] = (1.0, 0.005, 0.001)
    object_friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)

    @property
    def control_dt(self) -> float:
        """Seconds of simulated time per control step."""
        return self.timestep * self.frame_skip


#: The documented physics choice; environments use it unless given other options.
DEFAULT_PHYSICS = PhysicsOptions()


def _adroit_version() -> str:
    try:
        return importlib.metadata.version(ADROIT_PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def _assets_error(detail: str) -> AdroitAssetsError:
    return AdroitAssetsError(
        f"ptl_gym builds its hand from the Adroit model shipped by the Python package "
        f"'{ADROIT_PACKAGE}' (found version: {_adroit_version()}; supported: >=1.2,<2), "
        f"under {'/'.join(ADROIT_SUBDIR)}. {detail} "
        f"Reinstall it with: pip install 'gymnasium-robotics>=1.2,<2'"
    )


def adroit_asset_dir() -> Path:
    """Folder of the installed Adroit hand files, located without importing the package."""
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise _assets_error("The package is not installed.")
    folder = Path(list(spec.submodule_search_locations)[0]).joinpath(*ADROIT_SUBDIR)
    if not folder.is_dir():
        raise _assets_error(f"The folder {folder} is missing.")
    return folder


@functools.lru_cache(maxsize=1)
def _adroit_files() -> tuple[dict[str, bytes], dict[str, bytes]]:
    folder = adroit_asset_dir()
    include: dict[str, bytes] = {}
    for name in ADROIT_INCLUDES:
        path = folder / name
        if not path.is_file():
            raise _assets_error(f"The file {path} is missing.")
        include[name] = path.read_bytes()
    assets: dict[str, bytes] = {}
    for sub in ADROIT_RESOURCE_DIRS:
        sub_dir = folder / sub
        if not sub_dir.is_dir():
            raise _assets_error(f"The folder {sub_dir} is missing.")
        for path in sorted(sub_dir.iterdir()):
            assets[f"{sub}/{path.name}"] = path.read_bytes()
    return include, assets


_SCENE_XML = """
<mujoco model="ptl_hand">
  <include file="adroit_assets.xml"/>
  <worldbody>
    <light name="top_light" directional="false" diffuse=".8 .8 .8" specular=".3 .3 .3"
           pos="0 0.6 1.5" dir="0 -0.4 -1"/>
    <geom name="ground" type="plane" size="1 1 0.1" pos="0 0 0" material="groundplane"/>
    <body name="hand_mount" pos="{pos}" euler="{euler}">
      <geom name="V_forearm" class="D_Vizual" pos="0 -.01 .181" euler="0 0 -1.57"
            mesh="forearm_simple"/>
      <geom name="C_forearm1" class="DC_Hand" size="0.05 0.033" pos="0 0 0.29"
            type="capsule" rgba="0.4 0.5 0.6 0.1"/>
      <include file="adroit_model.xml"/>
    </body>
  </worldbody>
</mujoco>
"""


def hand_spec(physics: PhysicsOptions = DEFAULT_PHYSICS) -> mujoco.MjSpec:
    """A fresh spec of the palm-up hand with our physics options; add objects to it."""
    include, assets = _adroit_files()
    xml = _SCENE_XML.format(
        pos=" ".join(map(str, MOUNT_POS)), euler=" ".join(map(str, MOUNT_EULER))
    )
    try:
        spec = mujoco.MjSpec.from_string(xml, include=include, assets=dict(assets))
    except Exception as exc:  # the parser's own message says which element failed
        raise _assets_error(f"Its files no longer parse as expected ({exc}).") from exc

    spec.option.timestep = physics.timestep
    spec.option.iterations = physics.iterations
    spec.option.noslip_iterations = physics.noslip_iterations
    for geom in spec.geoms:
        if geom.name.startswith("C_"):
            geom.friction = list(physics.hand_friction)
    actuator_names = [a.name for a in spec.actuators]
    if actuator_names != [f"A_{j}" for j in HAND_JOINTS]:
        raise _assets_error(f"Its actuators changed: {actuator_names}.")
    for actuator in spec.actuators:
        kp = physics.wrist_kp if actuator.name.startswith("A_WR") else physics.finger_kp
        actuator.gainprm[0] = kp
        actuator.biasprm[1] = -kp
    return spec


def compile_scene(spec: mujoco.MjSpec) -> mujoco.MjModel:
    """Compile a hand scene; a failure or a changed hand raises :class:`AdroitAssetsError`."""
    try:
        model = spec.compile()
    except Exception as exc:  # mujoco's message names the element that failed
        raise _assets_error(f"The scene built from its files no longer compiles ({exc}).") from exc
    check_hand(model)
    return model


def check_hand(model: mujoco.MjModel) -> None:
    """Raise :class:`AdroitAssetsError` unless the first 24 joints are the hand's, in order."""
    names = tuple(model.joint(i).name for i in range(min(model.njnt, N_HAND_JOINTS)))
    if names != HAND_JOINTS:
        raise _assets_error(f"Its joints changed: {names}.")


def settle(model: mujoco.MjModel, data: mujoco.MjData, ctrl: np.ndarray, seconds: float) -> None:
    """Hold ``ctrl`` and simulate for ``seconds`` of simulated time."""
    data.ctrl[:] = ctrl
    mujoco.mj_step(model, data, nstep=int(round(seconds / model.opt.timestep)))


def set_hand_pose(model: mujoco.MjModel, data: mujoco.MjData, pose: np.ndarray) -> np.ndarray:
    """Put the hand joints at ``pose`` clipped to their ranges; returns the clipped pose."""
    low, high = model.jnt_range[:N_HAND_JOINTS].T
    clipped = np.clip(pose, low, high)
    data.qpos[:N_HAND_JOINTS] = clipped
    return clipped


def settle_into_rest(
    model: mujoco.MjModel, data: mujoco.MjData, pose: np.ndarray, seconds: float
) -> np.ndarray:
    """Hold ``pose``, then hold the pose the hand settled in; returns that command.

    Reference rest poses can violate the Adroit coupling tendons; commanding the
    settled pose itself makes the zero action hold what the hand can reach.
    """
    low, high = model.actuator_ctrlrange.T
    settle(model, data, np.clip(pose, low, high), seconds)
    act_mid = np.clip(data.qpos[:N_HAND_JOINTS].copy(), low, high)
    settle(model, data, act_mid, seconds)
    return act_mid


def drift_while_holding(
    model: mujoco.MjModel, data: mujoco.MjData, ctrl: np.ndarray, qpos_index: np.ndarray
) -> float:
    """How far (max abs) ``qpos[qpos_index]`` moves in 1 s of holding ``ctrl``, on a copy."""
    probe = copy.copy(data)
    start = probe.qpos[qpos_index].copy()
    settle(model, probe, ctrl, 1.0)
    return float(np.abs(probe.qpos[qpos_index] - start).max())


def add_palm_camera(spec: mujoco.MjSpec) -> None:
    """A camera above the fingers, looking back down at the palm."""
    # An empty static body marks the middle of the palm-and-finger cup to look at.
    anchor = spec.worldbody.add_body()
    anchor.name = "palm_view_target"
    anchor.pos = [0.0, -0.04, 0.16]
    camera = spec.worldbody.add_camera()
    camera.name = "palm_view"
    camera.pos = [0.0, 0.17, 0.42]
    camera.mode = mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY
    camera.targetbody = anchor.name
    camera.fovy = 45.0
