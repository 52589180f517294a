"""The MuJoCo model of the rigid-body quadrotor: load ``assets/quadrotor.xml``, patch it, validate it.

The XML is the scene (floor, lights, cameras, task markers) and the structure of
the body (a free joint, the site ``imu`` at the centre of mass, four unit-gain
actuators on it). Everything that must agree with the rest of the run is
written into it here through :class:`mujoco.MjSpec`, never read from it:

* from :class:`~drsil_mj.plant.uav.UAVConfig`: mass, diag(J_x, J_y, J_z) (explicit
  inertial at the body origin) and gravity (0, 0, -g);
* from :class:`~drsil_mj.plant.mujoco.MujocoConfig`: physics timestep, integrator,
  air density, and the actuator ranges [0, thrust_to_weight m g] N,
  +-max_roll_pitch_moment and +-max_yaw_moment N m;
* from :class:`~drsil_mj.task.TaskConfig` (for rendering): the reference circle
  and the unsafe half-planes are regenerated, so the picture shows the task that runs.

For Monte Carlo the visual geoms (groups 1-2: rotors, arms, task markers) can be
stripped from the simulated model: they are massless and collision-free, so the
dynamics are bit-for-bit those of the full model (tests/test_mujoco_plant.py) and
a step costs less. A file that does not parse, or lacks the body, joint, site or
actuators the plant drives, is rejected with a :class:`QuadrotorModelError` naming
the file and what is missing.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sysconfig
from pathlib import Path
from typing import Optional

import mujoco
import numpy as np

from ..config import ConfigError
from ..task import TaskConfig
from .uav import UAVConfig

__all__ = [
    "DEFAULT_MODEL_PATH", "default_model_path", "BODY", "JOINT", "SITE", "ACTUATORS", "CAMERAS", "INTEGRATORS",
    "QuadrotorModelError", "QuadrotorModel", "build_quadrotor",
]


def default_model_path(source: Optional[Path] = None, installed: Optional[Path] = None) -> Path:
    """The model file: ``assets/quadrotor.xml`` of the source tree (a checkout, ``pip install -e .``), else
    the copy that a regular install puts under ``<prefix>/share/drsil-mj/`` (pyproject's data-files)."""
    source = source or Path(__file__).resolve().parents[2] / "assets" / "quadrotor.xml"
    installed = installed or Path(sysconfig.get_path("data")) / "share" / "drsil-mj" / "quadrotor.xml"
    return source if source.is_file() or not installed.is_file() else installed


#: The model file (DESIGN.md: the repository's top-level ``assets/``).
DEFAULT_MODEL_PATH = default_model_path()
BODY = "quadrotor"
"""The rigid body."""
JOINT = "root"
"""Its free joint (the body's only joint)."""
SITE = "imu"
"""The site at the centre of mass on which the actuators act."""
#: Actuators in the order of the model's input u = (thrust, roll, pitch, yaw) and the site-frame
#: force/torque axis each must drive (gear), with unit gain, no bias and no dynamics.
ACTUATORS = (("thrust", (0, 0, 1, 0, 0, 0)), ("roll", (0, 0, 0, 1, 0, 0)),
             ("pitch", (0, 0, 0, 0, 1, 0)), ("yaw", (0, 0, 0, 0, 0, 1)))
CAMERAS = ("top_down", "chase")
"""Cameras the renderer relies on (the model must define them when it is built for rendering)."""
INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER, "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
               "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT, "rk4": mujoco.mjtIntegrator.mjINT_RK4}
VISUAL_GROUPS = (1, 2)
"""Geom groups that are visual only: body geometry (1) and task markers (2)."""
_MARKER_PREFIXES = ("reference_circle", "unsafe_")
_CIRCLE_SEGMENTS = 64


class QuadrotorModelError(ConfigError):
    """The quadrotor's MJCF file is unusable (does not parse, or lacks what the plant drives)."""


@dataclasses.dataclass(frozen=True)
class QuadrotorModel:
    """A compiled, validated quadrotor model and the addresses the plant uses."""

    model: mujoco.MjModel
    """The compiled model (patched from the configs)."""
    path: str
    """The MJCF file it came from."""
    body_id: int
    """Id of the rigid body (row of xfrc_applied)."""
    qpos_adr: int
    """Address of the free joint in qpos: position (3) then quaternion (4, w x y z)."""
    qvel_adr: int
    """Address of the free joint in qvel: world linear velocity (3) then body angular velocity (3)."""
    actuator_ids: tuple[int, int, int, int]
    """Actuator ids of (thrust, roll, pitch, yaw)."""
    ctrl_range: np.ndarray
    """(4, 2) [low, high] of (thrust N, roll, pitch, yaw N m) in that order."""

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def ctrl_index(self) -> np.ndarray:
        """ctrl column of each of (thrust, roll, pitch, yaw)."""
        return np.asarray(self.actuator_ids)


def _parse(path: Path) -> mujoco.MjSpec:
    if not path.is_file():
        hint = ("; it ships in the source tree's assets/ and is installed under <prefix>/share/drsil-mj/; "
                "reinstall the package or set MujocoConfig.model_path") if path == DEFAULT_MODEL_PATH else ""
        raise QuadrotorModelError(f"quadrotor model file {path} does not exist{hint}")
    try:
        return mujoco.MjSpec.from_file(str(path))
    except Exception as e:  # mujoco raises ValueError for parse errors; be explicit about the file
        raise QuadrotorModelError(f"quadrotor model file {path} does not parse as MJCF: {e}") from e


def _require(spec_obj, kind: str, name: str, path: Path):
    if spec_obj is None:
        raise QuadrotorModelError(f"quadrotor model file {path} lacks the {kind} {name!r} that the plant drives")
    return spec_obj


def _regenerate_markers(spec: mujoco.MjSpec, task: TaskConfig) -> None:
    """Replace the reference circle and the unsafe half-planes by those of ``task``."""
    for g in list(spec.geoms):
        if g.name.startswith(_MARKER_PREFIXES):
            spec.delete(g)
    world = spec.worldbody
    circle = spec.material("circle")
    R, (cx, cy), z = task.radius, task.center, task.altitude
    half = R * math.tan(math.pi / _CIRCLE_SEGMENTS)
    for i in range(_CIRCLE_SEGMENTS):
        a = 2.0 * math.pi * i / _CIRCLE_SEGMENTS
        c, s = math.cos(a), math.sin(a)
        p0 = (cx + R * c + half * s, cy + R * s - half * c, z)
        p1 = (cx + R * c - half * s, cy + R * s + half * c, z)
        world.add_geom(name=f"reference_circle_{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.006, 0, 0],
                       fromto=[*p0, *p1], contype=0, conaffinity=0, group=2, mass=0,
                       material="circle" if circle is not None else "", rgba=[0.1, 0.85, 0.3, 0.7])
    extent = 3.0  # half-size of the floor
    for j, (a_x, a_y, b) in enumerate(task.safe_halfplanes):
        norm = math.hypot(a_x, a_y)
        nx, ny, off = a_x / norm, a_y / norm, b / norm  # boundary n . p = off, unsafe beyond
        yaw = math.atan2(ny, nx)
        quat = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        depth = max(extent - off, 0.1) / 2  # from the boundary out to the floor's edge
        floor_c = (nx * (off + depth), ny * (off + depth), 0.002)
        world.add_geom(name=f"unsafe_{j}_floor", type=mujoco.mjtGeom.mjGEOM_BOX, size=[depth, extent, 0.001],
                       pos=list(floor_c), quat=quat, contype=0, conaffinity=0, group=2, mass=0,
                       material="unsafe_floor" if spec.material("unsafe_floor") is not None else "",
                       rgba=[0.9, 0.1, 0.1, 0.3])
        world.add_geom(name=f"unsafe_{j}_wall", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.002, extent, 1.0],
                       pos=[nx * off, ny * off, 1.0], quat=quat, contype=0, conaffinity=0, group=2, mass=0,
                       material="unsafe_wall" if spec.material("unsafe_wall") is not None else "",
                       rgba=[0.9, 0.1, 0.1, 0.12])


def build_quadrotor(
    uav: UAVConfig,
    *,
    path: "str | os.PathLike[str] | None" = None,
    timestep: float = 0.002,
    integrator: str = "euler",
    thrust_to_weight: float = 2.0,
    max_roll_pitch_moment: float = 1.4,
    max_yaw_moment: float = 1.0,
    air_density: float = 0.0,
    task: Optional[TaskConfig] = None,
    visuals: bool = True,
) -> QuadrotorModel:
    """Parse the MJCF file, write the configs into it, compile and validate it.

    Args:
      uav: mass, inertia and gravity.
      path: the MJCF file (default ``assets/quadrotor.xml``).
      timestep, integrator, thrust_to_weight, max_roll_pitch_moment, max_yaw_moment, air_density:
        as in :class:`~drsil_mj.plant.mujoco.MujocoConfig` (validated there).
      task: regenerate the task markers for this task (rendering); None keeps the file's.
      visuals: keep the visual-only geoms (groups 1 and 2); False strips them for simulation.
    """
    if integrator not in INTEGRATORS:
        raise ConfigError(f"integrator must be one of {', '.join(map(repr, INTEGRATORS))}; got {integrator!r}")
    p = Path(path) if path is not None else DEFAULT_MODEL_PATH
    spec = _parse(p)

    body = _require(spec.body(BODY), "body", BODY, p)
    body.explicitinertial = True
    body.mass = uav.mass
    body.ipos = [0.0, 0.0, 0.0]
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    body.inertia = [uav.J_x, uav.J_y, uav.J_z]
    body.fullinertia = [math.nan, 0.0, 0.0, 0.0, 0.0, 0.0]  # diagonal inertia only
    _require(spec.site(SITE), "site", SITE, p)
    spec.option.gravity = [0.0, 0.0, -uav.g]
    spec.option.timestep = timestep
    spec.option.integrator = INTEGRATORS[integrator]
    spec.option.density = air_density
    hover = uav.mass * uav.g
    ranges = {"thrust": (0.0, thrust_to_weight * hover), "roll": (-max_roll_pitch_moment, max_roll_pitch_moment),
              "pitch": (-max_roll_pitch_moment, max_roll_pitch_moment), "yaw": (-max_yaw_moment, max_yaw_moment)}
    for name, _ in ACTUATORS:
        act = _require(spec.actuator(name), "actuator", name, p)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = list(ranges[name])
    if task is not None:
        _regenerate_markers(spec, task)
    if not visuals:
        for g in list(spec.geoms):
            if g.group in VISUAL_GROUPS:
                spec.delete(g)
    try:
        model = spec.compile()
    except Exception as e:
        raise QuadrotorModelError(f"quadrotor model file {p} does not compile: {e}") from e
    return _validate(model, p, render=visuals)


def _validate(m: mujoco.MjModel, path: Path, render: bool) -> QuadrotorModel:
    """Check, on the compiled model, everything the plant relies on."""
    where = f"quadrotor model file {path}"
    b = m.body(BODY).id
    if m.body_jntnum[b] != 1:
        raise QuadrotorModelError(f"{where}: body {BODY!r} must have exactly one joint (a free joint), "
                                  f"has {m.body_jntnum[b]}")
    j = m.body_jntadr[b]
    if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE or m.joint(j).name != JOINT:
        raise QuadrotorModelError(f"{where}: body {BODY!r} must carry the free joint {JOINT!r}")
    if m.body_parentid[b] != 0:
        raise QuadrotorModelError(f"{where}: body {BODY!r} must be a child of the world body")
    s = m.site(SITE).id
    if m.site_bodyid[s] != b:
        raise QuadrotorModelError(f"{where}: site {SITE!r} must be on body {BODY!r}")
    if not np.allclose(m.site_pos[s], m.body_ipos[b], atol=1e-12) or not np.allclose(m.body_ipos[b], 0.0, atol=1e-12):
        raise QuadrotorModelError(f"{where}: site {SITE!r} must sit at the centre of mass, the body origin "
                                  f"(site at {m.site_pos[s].tolist()}, centre of mass at {m.body_ipos[b].tolist()})")
    if not np.allclose(m.site_quat[s], [1, 0, 0, 0], atol=1e-12):
        raise QuadrotorModelError(f"{where}: site {SITE!r} must be aligned with the body frame (quat 1 0 0 0)")
    if m.nu != len(ACTUATORS):
        raise QuadrotorModelError(f"{where}: expected exactly the actuators {', '.join(a for a, _ in ACTUATORS)}; "
                                  f"found {m.nu}")
    ids = []
    for name, gear in ACTUATORS:
        try:
            a = m.actuator(name).id
        except KeyError:
            raise QuadrotorModelError(f"{where} lacks the actuator {name!r} that the plant drives") from None
        problems = []
        if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_SITE or m.actuator_trnid[a, 0] != s:
            problems.append(f"must act on site {SITE!r}")
        if not np.array_equal(m.actuator_gear[a], np.asarray(gear, float)):
            problems.append(f"must have gear {' '.join(map(str, gear))} (got {m.actuator_gear[a].tolist()})")
        if (m.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED or m.actuator_gainprm[a, 0] != 1.0
                or m.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE
                or m.actuator_dyntype[a] != mujoco.mjtDyn.mjDYN_NONE):
            problems.append("must be a unit-gain actuator without bias or dynamics (ctrl is the physical input)")
        if problems:
            raise QuadrotorModelError(f"{where}: actuator {name!r} " + "; ".join(problems))
        ids.append(a)
    if render:
        for cam in CAMERAS:
            try:
                m.camera(cam)
            except KeyError:
                raise QuadrotorModelError(f"{where} lacks the camera {cam!r} used for rendering") from None
    return QuadrotorModel(model=m, path=str(path), body_id=int(b), qpos_adr=int(m.jnt_qposadr[j]),
                          qvel_adr=int(m.jnt_dofadr[j]), actuator_ids=tuple(int(i) for i in ids),
                          ctrl_range=np.array([m.actuator_ctrlrange[i] for i in ids]))
