"""The rigid-body plant: a MuJoCo quadrotor with the paper's LQR loop applied every physics step.

One :class:`MujocoPlant` holds N rollouts of ``assets/quadrotor.xml`` (mass, inertia
and gravity from the run's :class:`~drsil_mj.plant.uav.UAVConfig`,
:mod:`drsil_mj.plant.quadrotor_model`) and is a drop-in twin of the linear plant
(:class:`~drsil_mj.plant.base.Plant`): ``rollout(..., plant="mujoco")`` is the only
change a user makes. Each control interval dt (U = d + U_L1 held) is integrated in
dt / timestep physics steps (5 at the defaults), and at every physics step:

1. **Measure** the paper's 12-state from the free joint: world position p and
   velocity v, Z-Y-X Euler angles (phi, theta, psi) from the quaternion (psi
   unwrapped continuously, so a turn past pi does not jump by 2 pi), body rates.
2. **Control**: u = -K x + L U + (m g, 0, 0, 0), the same K, L as
   :class:`~drsil_mj.model.UAVModel`; clipped to the actuator ranges, where every
   clipped (step, rollout, actuator) is counted (:meth:`MujocoPlant.info`).
3. **Disturb** through ``xfrc_applied`` (DESIGN.md), a world-frame wrench at the
   centre of mass:
   * epistemic: the input-channel wrench w = L H_mu(x, t) of the linear plant's
     B (U + H_mu), as a thrust w_1 along body z and body moments (w_2, w_3, w_4)
     rotated to world (H_sigma likewise: L H_sigma(x) dW_i / h). H_mu is evaluated
     at every physics step t = j h (the linear plant holds H_mu(k dt) over dt);
   * aleatoric: the force m sigma_v dW_v,i / h (world: v is world) and the torque
     R J sigma_eta dW_w,i / h (omega is a body rate), so that the velocity and
     body-rate increments are sigma dW_i as in A_sigma dW (DESIGN.md's
     m sigma_v xi / sqrt(dt) with dt the physics step h and xi = dW_i / sqrt(h));
   * optionally a constant world-frame force and torque (``MujocoConfig.external_force`` /
     ``external_torque``), e.g. a payload, for L1-DRAC tests.
4. **Step** all rollouts: :class:`mujoco.batch.Batch` on ``nthread`` threads,
   bit-identical at any thread count and to the single-simulation loop of
   ``backend="serial"`` (one MjData per rollout, ``mujoco.mj_step``).

**Lanes.** Steps 1-3 are numpy work on the main thread, about as long as a physics step
of the whole batch, and the batch's threads idle meanwhile. So by default the N rollouts
run as 2 lanes (:class:`MujocoLanes`, ``MujocoConfig.lanes``): contiguous groups of rows,
each a MujocoPlant with its own simulations on its share of the threads, and in
``rollout`` each its own closed loop on its own Python thread; numpy and MuJoCo release
the GIL, so one lane's control runs while the other's physics does. The lanes share one
:class:`DisturbanceStream` of all N rollouts, so every rollout sees the same disturbances
as in one batch; results differ from a one-lane run only by the rounding of batched
products of other sizes (tested), and never depend on the thread count.

The Brownian path is the linear plant's: the same increments dW at dt (same seed,
purpose and N, stream "aleatoric"), each refined into its physics steps by a
Brownian bridge from the stream "aleatoric_fine": with Z_i ~ N(0, h I) iid,
dW_i = Z_i - (sum_j Z_j - dW) / s, i.e. iid N(0, h I) increments conditioned on
summing to dW. So a linear and a rigid-body run with the same seed see the same
initial conditions, epistemic realization and Brownian path, rollout by rollout.

A rollout whose step raises a MuJoCo warning (MuJoCo then silently resets that
simulation) or a MuJoCo error is reported with NaN states from that physics step
on, so the closed loop flags it diverged and quarantines it (back to x0, where it is
held: it is not simulated any further); the warnings are counted in
:meth:`MujocoPlant.info`. So is a rollout whose body touches the floor (:class:`FloorContact`,
``MujocoConfig.flag_floor_contact``): a crash, which the linear plant, with no floor, would fly
through. Nothing is hidden.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import math
import os
import threading
import warnings
from pathlib import Path
from typing import Any, Optional, Sequence

import mujoco
import numpy as np

from ..config import (Config, ConfigError, check_bool, check_choice, check_finite, check_int, check_nonnegative,
                      check_range, periods_ratio)
from ..model import UAVModel
from ..task import TaskConfig
from .base import check_initial_state, check_input, check_plant_options
from .noise import BrownianIncrements
from .quadrotor_model import INTEGRATORS, QuadrotorModel, build_quadrotor
from .uncertainty import SinusoidGrid, SumOfSinusoids, Uncertainty, check_realization

__all__ = ["MujocoConfig", "MujocoPlant", "MujocoLanes", "DisturbanceStream", "check_backend", "has_mujoco_batch",
           "lane_count", "euler_to_quat", "quat_to_euler", "state_from_qpos_qvel", "qpos_qvel_from_state",
           "refine_increments", "FloorContact", "WARNING_NAMES", "HeadingWarning", "HEADING_TOLERANCE"]

BACKENDS = ("batch", "serial")
WARNING_NAMES = tuple(n for n in mujoco.mjtWarning.__members__ if n != "mjNWARNING")
ACTUATOR_NAMES = ("thrust", "roll", "pitch", "yaw")  # the model's actuator order (checked at construction)
_TWO_PI = 2.0 * math.pi


#: A start heading farther than this (rad, wrapped) from uav.psi_0 is warned about (HeadingWarning).
HEADING_TOLERANCE = 0.1


class HeadingWarning(UserWarning):
    """The rigid body starts far from the heading psi_0 about which the model, and so its LQR, is linearized.

    The linear model's tilt-to-acceleration block A_23 holds at psi_0 only; the rigid body's turns with its
    heading, so at a heading psi the LQR's roll and pitch commands act rotated by psi - psi_0. Expert
    evaluations (N = 20, seed 0, task yaw 0): imitation gap 1.15 cm at psi_0 = 0, 1.22 at 0.1 rad, 1.71 at
    0.2, 2.85 at 0.3, and every rollout diverged at 0.5 and beyond. The linear plant is unaffected.
    """


def _warn_heading(x0: np.ndarray, psi_0: float) -> None:
    """Warn (HeadingWarning, at reset()'s caller) if any start heading is farther than HEADING_TOLERANCE from psi_0."""
    off = np.abs((x0[:, 8] - psi_0 + math.pi) % _TWO_PI - math.pi)  # wrapped to [0, pi]
    if off.max() > HEADING_TOLERANCE:
        warnings.warn(f"the rigid body starts up to {off.max():.3g} rad from uav.psi_0 = {psi_0:.4g} rad, the "
                      "heading its LQR is linearized about: its tilt commands act rotated by that angle (beyond "
                      "~0.2 rad the tracking degrades, from ~0.5 rad the loop diverges); set task.yaw = "
                      "uav.psi_0", HeadingWarning, stacklevel=3)


def has_mujoco_batch() -> bool:
    """Whether the installed MuJoCo has ``mujoco.batch`` (3.17 and later; pyproject.toml asks for it)."""
    return importlib.util.find_spec("mujoco.batch") is not None


def check_backend(config: "MujocoConfig") -> None:
    """The installed MuJoCo can run ``config.backend``: a ConfigError if not, before any simulation. Checked
    where a rigid-body plant is made, and up front by ``reproduce`` and ``bench`` (which train first); the
    config itself stays valid without it, so the linear plant's verbs work on any MuJoCo."""
    if config.backend == "batch" and not has_mujoco_batch():
        raise ConfigError(f"mujoco.backend = 'batch' needs mujoco >= 3.17 (mujoco.batch), found mujoco "
                          f"{mujoco.__version__}: pip install -U 'mujoco>=3.17', or set mujoco.backend = 'serial'")


@dataclasses.dataclass(frozen=True)
class MujocoConfig(Config):
    """The rigid-body plant's simulation settings (mass, inertia and gravity come from UAVConfig)."""

    model_path: Optional[str] = None
    """MJCF file of the quadrotor (None: the repository's ``assets/quadrotor.xml``); must exist."""
    timestep: float = 0.002
    """Physics timestep h in s, in (0, 0.01]; must divide the control interval dt exactly (checked with the timing
    section when the settings are built, and by the plant)."""
    integrator: str = "euler"
    """MuJoCo integrator: "euler" (semi-implicit, MuJoCo's default), "implicitfast", "implicit" or "rk4"."""
    nthread: int = 0
    """Threads of the batched simulation (>= 0; 0: all CPUs). Results do not depend on it."""
    backend: str = "batch"
    """"batch" (mujoco.batch, multi-threaded) or "serial" (one MjData per rollout, mj_step in a loop: the
    single-simulation reference path, bit-identical)."""
    thrust_to_weight: float = 2.0
    """Thrust range [0, thrust_to_weight m g] N, thrust_to_weight in (1, 10]: 2 is a typical quadrotor."""
    max_roll_pitch_moment: float = 1.4
    """Roll and pitch moment range +-this (N m, in (0, 100]). Default: the X-frame of the model (0.2 m arms) with four
    4.9 N rotors, +-2.45 N about hover on each, gives (0.2 m / sqrt 2) 4 (2.45 N) = 1.39 N m; the paper's case
    study asks at most 1.1 N m of the LQR."""
    max_yaw_moment: float = 1.0
    """Yaw moment range +-this (N m, in (0, 100]). Rotor drag torque gives a real airframe of this size ~0.2-0.5 N m;
    1 N m covers the paper's epistemic yaw disturbance (L H_psi up to 2 x 10 x 0.05 = 1 N m): under the paper's
    uncertainty the expert clips yaw in < 1% of physics steps. Clipping is counted (MujocoPlant.info)."""
    air_density: float = 0.0
    """Air density for MuJoCo's fluid drag in kg/m^3 (>= 0; 0: no drag, the paper's model; 1.2: sea-level air)."""
    external_force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Constant world-frame force on the centre of mass in N (finite), added to xfrc_applied every step (e.g. a
    payload: (0, 0, -m_p g)); a known disturbance for L1-DRAC tests. Not part of the paper's uncertainty."""
    external_torque: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Constant world-frame torque in N m (finite), added likewise."""
    simulate_visuals: bool = False
    """Keep the massless, collision-free visual geoms in the simulated model (false: stripped; same dynamics bit for
    bit, faster steps). Rendering builds its own full model."""
    block: int = 20
    """Control steps whose disturbances (H_mu on the physics grid, bridged noise) are generated at once (>= 1)."""
    background: bool = False
    """Generate the next block of disturbances on a worker thread while the physics runs (the numbers are the same
    either way). Off by default: no measurable gain on a 2-core machine where the batch uses both cores; it can
    help where nthread leaves a core free."""
    flag_floor_contact: bool = True
    """Flag a rollout whose collision geoms touch the floor (a world plane they collide with) as diverged, from that
    physics step on: a crash, which the linear plant (no floor) cannot show. False lets the body rest on the floor,
    simulated on (e.g. a take-off from the ground)."""
    lanes: int = 2
    """Split the N rollouts into this many lanes (>= 1; at most N // 2, and 1 under a callable H_mu or an
    H_sigma, which see all rows at once): contiguous groups of rows, each with its own simulations on its share
    of the nthread threads and, in ``rollout`` with a planner that declares ``rowwise``, its own closed loop on
    its own Python thread, so that one lane's numpy work (measurement, LQR, planner, L1-DRAC) runs while
    another's physics does. The disturbances are those of all N rollouts either way; the numbers depend on
    lanes only by the rounding of batched products of other sizes (tested to 1e-12 relative), and never
    on nthread or the backend. 1: one batch of all N."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        if self.model_path is not None:
            if not isinstance(self.model_path, (str, os.PathLike)):
                raise ConfigError(f"{o}.model_path must be a file path or null, got {self.model_path!r}")
            if not Path(self.model_path).is_file():
                raise ConfigError(f"{o}.model_path = {str(self.model_path)!r} is not an existing file")
            object.__setattr__(self, "model_path", str(self.model_path))
        check_range(o, "timestep", self.timestep, 0.0, 0.01, lo_open=True)
        check_choice(o, "integrator", self.integrator, INTEGRATORS)
        check_int(o, "nthread", self.nthread, minimum=0)
        check_choice(o, "backend", self.backend, BACKENDS)
        check_range(o, "thrust_to_weight", self.thrust_to_weight, 1.0, 10.0, lo_open=True)
        check_range(o, "max_roll_pitch_moment", self.max_roll_pitch_moment, 0.0, 100.0, lo_open=True)
        check_range(o, "max_yaw_moment", self.max_yaw_moment, 0.0, 100.0, lo_open=True)
        check_nonnegative(o, "air_density", self.air_density)
        for name in ("external_force", "external_torque"):
            v = getattr(self, name)
            if not isinstance(v, (tuple, list)) or len(v) != 3:
                raise ConfigError(f"{o}.{name} must be three numbers (x, y, z), got {v!r}")
            object.__setattr__(self, name, tuple(check_finite(o, f"{name}[{i}]", c) for i, c in enumerate(v)))
        check_bool(o, "simulate_visuals", self.simulate_visuals)
        check_int(o, "block", self.block)
        check_bool(o, "background", self.background)
        check_bool(o, "flag_floor_contact", self.flag_floor_contact)
        check_int(o, "lanes", self.lanes)

    def build(self, uav, *, task: Optional[TaskConfig] = None, visuals: Optional[bool] = None) -> QuadrotorModel:
        """The patched, validated model for ``uav`` (visual geoms per ``simulate_visuals`` unless given)."""
        return build_quadrotor(
            uav, path=self.model_path, timestep=self.timestep, integrator=self.integrator,
            thrust_to_weight=self.thrust_to_weight, max_roll_pitch_moment=self.max_roll_pitch_moment,
            max_yaw_moment=self.max_yaw_moment, air_density=self.air_density, task=task,
            visuals=self.simulate_visuals if visuals is None else visuals)

    def model_digest(self, uav) -> str:
        """SHA-256 of the compiled model that this config simulates for ``uav`` (its MJB bytes): what the MJCF
        and every file it includes or loads (meshes, textures) compile to, so any edit that changes the physics
        changes it, and a comment or a moved checkout does not. Also changes with the MuJoCo version's
        compiler. Keys the rigid-body stages of the stage cache."""
        m = self.build(uav).model
        buf = np.empty(mujoco.mj_sizeModel(m), dtype=np.uint8)
        mujoco.mj_saveModel(m, None, buf)
        return hashlib.sha256(buf.tobytes()).hexdigest()


# --- state conversions -----------------------------------------------------------------------
def euler_to_quat(eta: np.ndarray) -> np.ndarray:
    """Z-Y-X Euler angles (..., 3) = (phi, theta, psi) -> unit quaternions (..., 4), (w, x, y, z)."""
    eta = np.asarray(eta, dtype=float)
    c = np.cos(0.5 * eta)
    s = np.sin(0.5 * eta)
    cr, cp, cy = c[..., 0], c[..., 1], c[..., 2]
    sr, sp, sy = s[..., 0], s[..., 1], s[..., 2]
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)


def _rotation_map() -> np.ndarray:
    """M (16, 9): vec(R) = vec(q q^T) M, the rotation matrix as a linear map of the quaternion's products."""
    M = np.zeros((4, 4, 3, 3))
    w, x, y, z = range(4)

    def put(i, j, terms):
        for (a, b), coef in terms:
            M[a, b, i, j] += coef

    put(0, 0, [((w, w), 1), ((x, x), 1), ((y, y), -1), ((z, z), -1)])
    put(1, 1, [((w, w), 1), ((x, x), -1), ((y, y), 1), ((z, z), -1)])
    put(2, 2, [((w, w), 1), ((x, x), -1), ((y, y), -1), ((z, z), 1)])
    put(0, 1, [((x, y), 2), ((w, z), -2)])
    put(1, 0, [((x, y), 2), ((w, z), 2)])
    put(0, 2, [((x, z), 2), ((w, y), 2)])
    put(2, 0, [((x, z), 2), ((w, y), -2)])
    put(1, 2, [((y, z), 2), ((w, x), -2)])
    put(2, 1, [((y, z), 2), ((w, x), 2)])
    return M.reshape(16, 9)


_QQ_TO_R = _rotation_map()


def _rotation_rows(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4), (w, x, y, z) -> (..., 9): R_11, R_12, ..., R_33 of each rotation (body to world), from
    the products q_i q_j (times |q|^2 for a quaternion that is not a unit one)."""
    q = np.asarray(q, dtype=float)
    return (q[..., :, None] * q[..., None, :]).reshape(*q.shape[:-1], 16) @ _QQ_TO_R


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4), (w, x, y, z) -> Z-Y-X Euler angles (..., 3) in (-pi, pi] x [-pi/2, pi/2] x (-pi, pi]."""
    q = np.asarray(q, dtype=float)
    R = _rotation_rows(q)
    n2 = (q * q).sum(-1)
    return np.stack([np.arctan2(R[..., 7], R[..., 8]), np.arcsin(np.clip(-R[..., 6] / n2, -1.0, 1.0)),
                     np.arctan2(R[..., 3], R[..., 0])], axis=-1)


def state_from_qpos_qvel(qpos: np.ndarray, qvel: np.ndarray, psi_ref: Optional[np.ndarray] = None) -> np.ndarray:
    """The paper's 12-state (N, 12) from the free joint's qpos (N, 7) and qvel (N, 6).

    psi is taken within pi of ``psi_ref`` (N,) where given (continuous yaw), else in (-pi, pi].
    """
    qpos, qvel = np.atleast_2d(qpos), np.atleast_2d(qvel)
    x = np.empty((qpos.shape[0], 12))
    x[:, 0:3] = qpos[:, 0:3]
    x[:, 3:6] = qvel[:, 0:3]
    x[:, 6:9] = quat_to_euler(qpos[:, 3:7])
    x[:, 9:12] = qvel[:, 3:6]
    if psi_ref is not None:
        x[:, 8] += _TWO_PI * np.rint((psi_ref - x[:, 8]) / _TWO_PI)
    return x


def qpos_qvel_from_state(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(qpos (N, 7), qvel (N, 6)) of the free joint for 12-states x (N, 12)."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    qpos = np.concatenate([x[:, 0:3], euler_to_quat(x[:, 6:9])], axis=1)
    qvel = np.concatenate([x[:, 3:6], x[:, 9:12]], axis=1)
    return qpos, qvel


def refine_increments(dW: np.ndarray, Z: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
    """Brownian bridge: split each increment dW (B, N, n_w) into s sub-increments with the given sum.

    Z (B, s, N, n_w) holds iid N(0, h) draws; returns dW_i = Z_i - (sum_j Z_j - dW) / s, i.e. iid N(0, h)
    increments conditioned on sum_i dW_i = dW (the conditional law of a Brownian path's increments).
    ``out`` may be Z itself (in place).
    """
    s = Z.shape[1]
    excess = Z.sum(axis=1)
    excess -= dW
    excess *= 1.0 / s
    return np.subtract(Z, excess[:, None], out=out)


# --- disturbances on the physics grid ------------------------------------------------------------
class _Block:
    """The disturbances of one block of B control steps, time-major over its J = B s physics steps."""

    def __init__(self, B: int, J: int, n: int, n_w: int, has_wrench: bool, has_force: bool, noisy: bool,
                 external_force: np.ndarray) -> None:
        self.wrench = np.zeros((J, n, 4)) if has_wrench else None
        self.force = np.zeros((J, n, 3)) if has_force else None
        if self.force is not None:
            self.force[...] = external_force
        self.increments = np.empty((J, n, n_w)) if noisy else None
        self.dW = np.empty((B, n, n_w)) if noisy else None
        self.tmp3 = np.empty((J, n, 3)) if noisy else None


class DisturbanceStream:
    """Per physics step, the input-channel wrench and the world force of the paper's uncertainty.

    Time-only H_mu (a SumOfSinusoids) and the Brownian noise are generated ``block``
    control steps at a time on the physics grid t = j h. For block b, :meth:`get` returns
    an object whose ``wrench[j]`` (N, 4) is the body-frame (thrust, roll, pitch, yaw) wrench
    w = L H_mu(t_j) + (0, J sigma_eta dW_w,j / h), ``force[j]`` (N, 3) the world force
    m sigma_v dW_v,j / h + F_ext, and ``increments[j]`` (N, n_w) the bridged dW_j (for the
    state-dependent H_sigma, which the plant adds per step like a callable H_mu). Blocks are
    generated strictly in order, so the numbers depend neither on ``background`` (the next
    block generated on a worker thread while the simulation runs the current one; the
    physics releases the GIL) nor on ``lanes``.

    ``lanes`` consumers (the row groups of :class:`MujocoLanes`, possibly on their own
    threads) share one stream of all N rollouts: each asks for blocks in order with its
    lane index and reads its rows. A block's buffer is reused only once every lane has
    moved past it (a ring of buffers: 1 for a single inline consumer, one more for several
    lanes and one more for the worker thread).
    """

    def __init__(self, model: UAVModel, n: int, uncertainty: Uncertainty, *, seed: int, purpose: str,
                 substeps: int, h: float, block: int, external_force: np.ndarray, background: bool = False,
                 lanes: int = 1) -> None:
        self.model, self.n, self.sub, self.h, self.block = model, int(n), int(substeps), float(h), int(block)
        self.seed, self.purpose = seed, purpose
        unc = uncertainty
        self.grid: Optional[SinusoidGrid] = (
            unc.H_mu.on_grid(self.h, self.block * self.sub) if isinstance(unc.H_mu, SumOfSinusoids) else None)
        self.noisy = unc.aleatoric or unc.H_sigma is not None
        self.aleatoric = unc.aleatoric
        self.external_force = np.asarray(external_force, dtype=float)
        self.has_force = self.aleatoric or bool(np.any(self.external_force))
        self.has_wrench = self.grid is not None or self.aleatoric
        self.active = self.has_wrench or self.has_force or self.noisy
        """Whether there is anything to generate at all."""
        u = model.uav
        self._force_scale = u.mass * u.sigma_v / self.h
        self._torque_scale = u.inertia * u.sigma_eta / self.h
        self._LT = np.ascontiguousarray(model.L.T)
        self.lanes = check_int("DisturbanceStream", "lanes", lanes)
        self._background = bool(background) and self.active
        J, n_w = self.block * self.sub, model.n_w
        nbuf = 1 + (self.lanes > 1) + self._background
        self._bufs = [self._new_block(J, n_w) for _ in range(nbuf)]
        self._H = np.empty((J, self.n, 4)) if self.grid is not None else None
        self._cond = threading.Condition()
        self._worker: Optional[threading.Thread] = None
        self.reset()

    def _new_block(self, J: int, n_w: int) -> _Block:
        return _Block(self.block, J, self.n, n_w, self.has_wrench, self.has_force, self.noisy, self.external_force)

    def reset(self) -> None:
        """Start again from block 0 with fresh generators (the same numbers as the first time)."""
        self.close()
        self._wanted = [-1] * self.lanes  # the last block each lane asked for
        self._done = -1  # the last block generated
        self._filling = False
        self._stopped = False
        self._failure: Optional[BaseException] = None
        if self.noisy:
            n_w = self.model.n_w
            self._coarse = BrownianIncrements(self.seed, self.n, n_w, self.model.dt, self.purpose,
                                              stream="aleatoric", chunk=self.block)
            self._fine = BrownianIncrements(self.seed, self.n, n_w, self.h, self.purpose,
                                            stream="aleatoric_fine", chunk=self.block * self.sub)
        if self._background:
            self._worker = threading.Thread(target=self._work, name="mujoco-disturbance", daemon=True)
            self._worker.start()

    def _free(self, b: int) -> bool:
        """Whether block b may be written: every lane has asked for the block after the one its buffer held."""
        return min(self._wanted) >= b - len(self._bufs) + 1

    def _raise_if_stopped(self) -> None:
        if self._failure is not None:
            raise RuntimeError("the disturbance worker failed") from self._failure
        if self._stopped:
            raise RuntimeError("the disturbance stream was stopped (another lane of the run failed)")

    def get(self, b: int, lane: int = 0) -> _Block:
        """The disturbances of block b (control steps [b B, (b + 1) B)), for ``lane``; b = 0, 1, 2, ... in order.

        Thread-safe across lanes. The returned block holds all N rollouts; it stays valid until
        this lane asks for block b + 1.
        """
        with self._cond:
            if b != self._wanted[lane] + 1:
                raise RuntimeError(f"disturbance blocks must be generated in order: {b} after {self._wanted[lane]}")
            self._wanted[lane] = b
            self._cond.notify_all()
            while self._done < b:
                self._raise_if_stopped()
                if self._worker is not None or self._filling or not self._free(b):
                    self._cond.wait()
                    continue
                self._filling = True  # this lane generates block b
                self._cond.release()
                try:
                    self._fill(b)
                finally:
                    self._cond.acquire()
                    self._filling = False
                self._done = b
                self._cond.notify_all()
            return self._bufs[b % len(self._bufs)]

    def _work(self) -> None:
        """The worker thread: generate blocks 0, 1, 2, ... as soon as their buffers are free."""
        b = 0
        try:
            while True:
                with self._cond:
                    self._cond.wait_for(lambda: self._stopped or self._free(b))
                    if self._stopped:
                        return
                self._fill(b)
                with self._cond:
                    self._done = b
                    self._cond.notify_all()
                b += 1
        except BaseException as e:  # reported to the lanes waiting for a block
            with self._cond:
                self._failure = e
                self._cond.notify_all()

    def _fill(self, b: int) -> _Block:
        blk = self._bufs[b % len(self._bufs)]
        B, s, n, n_w = self.block, self.sub, self.n, self.model.n_w
        if self.grid is not None:
            H = self.grid.values(b * B * s, out=self._H)  # (B s, N, 4)
            np.matmul(H.reshape(-1, 4), self._LT, out=blk.wrench.reshape(-1, 4))
        elif blk.wrench is not None:
            blk.wrench[...] = 0.0
        if self.noisy:
            dW = self._coarse.block(out=blk.dW)  # (B, N, n_w): the linear plant's increments
            Z = self._fine.block(out=blk.increments)  # (B s, N, n_w), iid N(0, h)
            refine_increments(dW, Z.reshape(B, s, n, n_w), out=Z.reshape(B, s, n, n_w))  # bridged in place
            if self.aleatoric:
                np.multiply(Z[..., 0:3], self._force_scale, out=blk.force)
                if np.any(self.external_force):
                    blk.force += self.external_force
                np.multiply(Z[..., 3:6], self._torque_scale, out=blk.tmp3)
                blk.wrench[..., 1:4] += blk.tmp3
        return blk

    def stop(self) -> None:
        """Release every lane waiting for a block (they raise): a lane of the run has failed."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()

    def close(self) -> None:
        """Stop the worker thread, if any (also done by reset)."""
        if self._worker is not None:
            self.stop()
            self._worker.join()
            self._worker = None


# --- floor contact ---------------------------------------------------------------------------------
class FloorContact:
    """Where the body's collision geoms are against the floor: the fixed planes they can collide with.

    The body's geoms are those of the quadrotor body and of the bodies welded to it (no joint between);
    the planes, those of the world and of the bodies welded to it. For a plane through p0 with unit normal n
    and the body at position p with rotation R (body to world), a geom at c0 in the body frame (orientation Q)
    reaches ``n . (p - p0) + r . c0 - support`` along n, with r = R^T n and ``support`` its extent along -r
    (u = Q^T r): sum_k h_k |u_k| for a box of half-sizes h, the radius for a sphere, half-length |u_z| +
    radius for a capsule, half-length |u_z| + radius |u_xy| for a cylinder, |h u| for an ellipsoid; any other
    type (a mesh) its bounding sphere, which flags a contact early rather than late. The geom touches the
    plane where that distance is below the pair's margin, the sum of the two geoms' (MuJoCo 4's active
    contacts; a gap adds only inactive ones; 0 by default). Tests compare it with MuJoCo's own contacts.
    """

    def __init__(self, qm: QuadrotorModel) -> None:
        m, body = qm.model, qm.body_id
        G = mujoco.mjtGeom
        self.pairs: list[tuple] = []  # (n, n . p0, geom type, c0, Q^T, size, rbound, margin) per pair
        reach = 0.0
        for p in range(m.ngeom):
            plane = _pose_in(m, int(m.geom_bodyid[p]), 0) if m.geom_type[p] == G.mjGEOM_PLANE else None
            if plane is None:
                continue
            p0, q0 = _compose(plane, (m.geom_pos[p], m.geom_quat[p]))
            n = np.zeros(3)
            mujoco.mju_rotVecQuat(n, np.array([0.0, 0.0, 1.0]), q0)
            for g in range(m.ngeom):
                frame = _pose_in(m, int(m.geom_bodyid[g]), body)
                if frame is None or not (m.geom_contype[p] & m.geom_conaffinity[g]
                                         or m.geom_contype[g] & m.geom_conaffinity[p]):
                    continue
                c0, qg = _compose(frame, (m.geom_pos[g], m.geom_quat[g]))
                Q = np.zeros(9)
                mujoco.mju_quat2Mat(Q, qg)
                margin = float(m.geom_margin[p] + m.geom_margin[g])
                self.pairs.append((n, float(n @ p0), int(m.geom_type[g]), c0, Q.reshape(3, 3).T.copy(),
                                   m.geom_size[g].copy(), float(m.geom_rbound[g]), margin))
                reach = max(reach, float(np.linalg.norm(c0) + m.geom_rbound[g]) + margin)
        self.reach = reach
        # horizontal planes (the floor): the cheap bound reads the altitudes alone
        self._level = all(n[2] == 1.0 for n, *_ in self.pairs)
        self._top = max((offset for _, offset, *_ in self.pairs), default=0.0)

    def __bool__(self) -> bool:
        return bool(self.pairs)

    def distance(self, pos: np.ndarray, RT3: np.ndarray) -> np.ndarray:
        """(N,) the least distance over pairs of a collision geom to its plane, minus the pair's margin
        (below 0: touching), for positions (N, 3) and rotations RT3 (3, 3, N) with RT3[i, k] = R_ik."""
        G = mujoco.mjtGeom
        out = np.full(pos.shape[0], np.inf)
        for n, offset, kind, c0, QT, size, rbound, margin in self.pairs:
            r = np.tensordot(n, RT3, axes=(0, 0))  # (3, N): R^T n
            d = pos @ n - offset + c0 @ r - margin
            u = QT @ r  # the normal in the geom's frame
            if kind == G.mjGEOM_BOX:
                d -= size @ np.abs(u)
            elif kind == G.mjGEOM_SPHERE:
                d -= size[0]
            elif kind == G.mjGEOM_CAPSULE:
                d -= size[1] * np.abs(u[2]) + size[0]
            elif kind == G.mjGEOM_CYLINDER:
                d -= size[1] * np.abs(u[2]) + size[0] * np.hypot(u[0], u[1])
            elif kind == G.mjGEOM_ELLIPSOID:
                d -= np.linalg.norm(size[:, None] * u, axis=0)
            else:
                d -= rbound
            np.minimum(out, d, out=out)
        return out

    def touching(self, pos: np.ndarray, RT3: np.ndarray) -> Optional[np.ndarray]:
        """Rows whose geoms touch the floor, or None; a cheap bound first (the body far above every plane)."""
        if self._level:
            if float(pos[:, 2].min()) - self._top > self.reach:
                return None
        elif all(float((pos @ n).min()) - offset > self.reach for n, offset, *_ in self.pairs):
            return None
        hit = np.flatnonzero(self.distance(pos, RT3) < 0.0)
        return hit if hit.size else None

    def check_start(self, x0: np.ndarray, first: int = 0) -> None:
        """Refuse initial states (N, 12) whose body touches the floor, naming the rollout (``first`` + row)."""
        qpos, _ = qpos_qvel_from_state(x0)
        RT3 = _rotation_rows(qpos[:, 3:7]).T.reshape(3, 3, -1)  # the layout _measure gives: RT3[i, k] = R_ik
        if self.touching(x0[:, 0:3], RT3) is None:
            return
        dist = self.distance(x0[:, 0:3], RT3)
        i = int(np.argmin(dist))
        raise ConfigError(f"x0 of rollout {first + i} has the body touching the floor (its collision geom "
                          f"{-dist[i]:.4g} m into it, at altitude {x0[i, 2]:.4g} m): start it above the floor, "
                          "or set mujoco.flag_floor_contact = false to let it rest there")


def _pose_in(m: mujoco.MjModel, body: int, root: int) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(pos, quat) of ``body``'s frame in ``root``'s, if welded to it (no joint on the way up), else None."""
    pos, quat = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    while body != root:
        if body == 0 or m.body_jntnum[body] > 0:
            return None
        pos, quat = _compose((m.body_pos[body], m.body_quat[body]), (pos, quat))
        body = int(m.body_parentid[body])
    return pos, quat


def _compose(outer: tuple[np.ndarray, np.ndarray], inner: tuple[np.ndarray, np.ndarray]
             ) -> tuple[np.ndarray, np.ndarray]:
    """The frame ``inner`` (pos, quat in ``outer``'s frame) in the frame that ``outer`` is given in."""
    pos, quat = np.zeros(3), np.zeros(4)
    mujoco.mju_rotVecQuat(pos, np.asarray(inner[0], dtype=float), np.asarray(outer[1], dtype=float))
    mujoco.mju_mulQuat(quat, np.asarray(outer[1], dtype=float), np.asarray(inner[1], dtype=float))
    return pos + outer[0], quat


# --- stepping backends ---------------------------------------------------------------------------
class _BatchBackend:
    """N simulations on mujoco.batch: the bound arrays are the simulations' state rows."""

    def __init__(self, qm: QuadrotorModel, n: int, nthread: int) -> None:
        from mujoco.batch import Batch, SimulationError

        self._error = SimulationError
        self.batch = Batch(qm.model, n, nthread=nthread)
        self.qpos = self.batch.bind("qpos")
        self.qvel = self.batch.bind("qvel")
        self.ctrl = self.batch.bind("ctrl")
        self.xfrc = self.batch.bind("xfrc_applied")
        self.warnings = self.batch.warning[:, :, 1]  # (lastinfo, number) per warning: the counts

    def step(self, ids: Optional[np.ndarray] = None) -> tuple[Optional[np.ndarray], str]:
        """One physics step of the simulations ``ids`` (None: all); returns the ids that raised and a message."""
        try:
            self.batch.step(ids)
        except self._error as e:
            return e.ids, str(e)
        return None, ""

    def reset(self, ids: Optional[np.ndarray] = None) -> None:
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)

    def commit(self, ids: Optional[np.ndarray] = None) -> None:
        """State written through the bound arrays is the batch's state already."""

    def close(self) -> None:
        pass


class _SerialBackend:
    """One MjData per simulation and mujoco.mj_step in a loop (the single-simulation path)."""

    def __init__(self, qm: QuadrotorModel, n: int, datas: Optional[Sequence[mujoco.MjData]] = None) -> None:
        m = self.model = qm.model
        self.datas = list(datas) if datas is not None else [mujoco.MjData(m) for _ in range(n)]
        if len(self.datas) != n:
            raise ValueError(f"the serial backend needs {n} MjData, got {len(self.datas)}")
        self.qpos = np.zeros((n, m.nq))
        self.qvel = np.zeros((n, m.nv))
        self.ctrl = np.zeros((n, m.nu))
        self.xfrc = np.zeros((n, m.nbody, 6))
        self.warnings = np.zeros((n, len(WARNING_NAMES)), dtype=np.int64)
        self.commit_from_data()

    def commit_from_data(self) -> None:
        for i, d in enumerate(self.datas):
            self.qpos[i], self.qvel[i] = d.qpos, d.qvel
            self.warnings[i] = d.warning.number[: len(WARNING_NAMES)]

    def step(self, ids: Optional[np.ndarray] = None) -> tuple[Optional[np.ndarray], str]:
        m, failed, msg = self.model, [], ""
        for i in range(len(self.datas)) if ids is None else ids:
            d = self.datas[i]
            d.ctrl[:] = self.ctrl[i]
            d.xfrc_applied[:] = self.xfrc[i]
            try:
                mujoco.mj_step(m, d)
            except Exception as e:  # an mju_error inside the step
                failed.append(i)
                msg = msg or str(e)
                continue
            self.qpos[i] = d.qpos
            self.qvel[i] = d.qvel
            self.warnings[i] = d.warning.number[: len(WARNING_NAMES)]
        return (np.asarray(failed), msg) if failed else (None, "")

    def reset(self, ids: Optional[np.ndarray] = None) -> None:
        for i in range(len(self.datas)) if ids is None else ids:
            mujoco.mj_resetData(self.model, self.datas[i])
            self.qpos[i], self.qvel[i] = self.datas[i].qpos, self.datas[i].qvel
            self.ctrl[i] = 0.0
            self.xfrc[i] = 0.0
            self.warnings[i] = 0

    def commit(self, ids: Optional[np.ndarray] = None) -> None:
        """Write the state rows into the MjData."""
        for i in range(len(self.datas)) if ids is None else ids:
            d = self.datas[i]
            d.qpos[:] = self.qpos[i]
            d.qvel[:] = self.qvel[i]

    def close(self) -> None:
        pass


def _as_config(config: "MujocoConfig | dict[str, Any] | None") -> MujocoConfig:
    """A MujocoConfig from itself, its dict or None (the defaults)."""
    if isinstance(config, dict):
        config = MujocoConfig.from_dict(config)
    cfg = config if config is not None else MujocoConfig()
    if not isinstance(cfg, MujocoConfig):
        raise ConfigError(f"config must be a MujocoConfig, got {type(cfg).__name__}")
    return cfg


def _substeps(qm: QuadrotorModel, model: UAVModel) -> int:
    """Physics steps per control interval (the physics step must divide dt)."""
    return periods_ratio("MujocoConfig.timestep (the physics step)", qm.timestep,
                         "TimingConfig.dt (the control interval)", model.dt)


# --- the plant -----------------------------------------------------------------------------------
class MujocoPlant:
    """N rigid-body quadrotors with the paper's LQR loop at the physics rate (the Plant protocol)."""

    name = "mujoco"

    def __init__(self, model: UAVModel, n: int, uncertainty: Optional[Uncertainty] = None, *, seed: int = 0,
                 purpose: str = "evaluate", config: "MujocoConfig | dict[str, Any] | None" = None,
                 task: Optional[TaskConfig] = None, quadrotor: Optional[QuadrotorModel] = None,
                 datas: Optional[Sequence[mujoco.MjData]] = None, stream: Optional[DisturbanceStream] = None,
                 lane: int = 0, rows: Optional[slice] = None, nthread: Optional[int] = None) -> None:
        """Build the model and the N simulations; every check happens here, before any step.

        Args:
          model: the nominal model (K, L, dt, the UAV's parameters).
          n: number of rollouts.
          uncertainty: the realization (the linear plant's); None for none.
          seed, purpose: where the Brownian path comes from (as for the linear plant).
          config: a MujocoConfig (or its dict).
          task: regenerate the task markers for this task (only matters with visual geoms).
          quadrotor: an already built model (e.g. the rendering model of the dm_control environment).
          datas: step these MjData (one per rollout) with the serial backend instead of owning simulations.
          stream, lane, rows: run as lane ``lane`` of :class:`MujocoLanes`: the disturbances are rows ``rows``
            (n of them) of ``stream``, shared with the other lanes; ``uncertainty`` is then the realization
            of all the stream's rollouts (None: each plant draws its own stream of n rollouts).
          nthread: the simulation threads of this plant (None: ``config.nthread``).
        """
        self.config = cfg = _as_config(config)
        self.model = model
        self.n = check_int("MujocoPlant", "n", n)
        self.dt = model.dt
        n_all = self.n if stream is None else stream.n
        self.uncertainty = unc = check_realization(uncertainty, n_all, "MujocoPlant")
        if unc.drift is not None:  # refused rather than silently left out of the physics
            raise ConfigError("the MuJoCo plant takes no Uncertainty.drift (a drift of the linear model's 12-state "
                              "has no rigid-body counterpart); use H_mu, H_sigma or MujocoConfig.external_force / "
                              "external_torque")
        rows = slice(0, self.n) if rows is None else rows
        if rows.step not in (None, 1) or len(range(*rows.indices(n_all))) != self.n:
            raise ValueError(f"rows {rows} must be a contiguous range of {self.n} of the stream's {n_all} rollouts")
        if stream is not None and not unc.time_only:
            raise ConfigError("lanes of a shared disturbance stream need a time-only H_mu (SumOfSinusoids) and no "
                              "H_sigma: a callable sees one lane's rows only")
        self._rows, self._lane = rows, lane
        self.seed, self.purpose = seed, purpose
        self.qm = qm = quadrotor if quadrotor is not None else cfg.build(model.uav, task=task)
        self.substeps = _substeps(qm, model)
        self.h = qm.timestep
        if qm.actuator_ids != (0, 1, 2, 3):
            raise ConfigError(f"the quadrotor's actuators must be declared in the order thrust, roll, pitch, yaw "
                              f"(ids {qm.actuator_ids})")
        if datas is not None:
            self._sim = _SerialBackend(qm, self.n, datas)
        elif cfg.backend == "serial":
            self._sim = _SerialBackend(qm, self.n)
        else:
            check_backend(cfg)
            self._sim = _BatchBackend(qm, self.n, cfg.nthread if nthread is None else nthread)
        sim, a, b = self._sim, qm.qpos_adr, qm.qvel_adr
        self._pos, self._quat = sim.qpos[:, a:a + 3], sim.qpos[:, a + 3:a + 7]
        self._lin, self._ang = sim.qvel[:, b:b + 3], sim.qvel[:, b + 3:b + 6]
        self._ctrl = sim.ctrl
        self._xf_force = sim.xfrc[:, qm.body_id, 0:3]
        self._xf_torque = sim.xfrc[:, qm.body_id, 3:6]
        # The loop's constants.
        u = model.uav
        self._nKT = np.ascontiguousarray(-model.K.T)
        self._LT = np.ascontiguousarray(model.L.T)
        self._hover = np.array([u.mass * u.g, 0.0, 0.0, 0.0])
        self._lo = np.ascontiguousarray(qm.ctrl_range[:, 0])
        self._hi = np.ascontiguousarray(qm.ctrl_range[:, 1])
        self._ext_torque = np.asarray(cfg.external_torque, dtype=float)
        self._has_ext_torque = bool(np.any(self._ext_torque))
        self._general_mu = unc.H_mu is not None and not isinstance(unc.H_mu, SumOfSinusoids)
        self._owns_stream = stream is None
        self._dist = stream if stream is not None else DisturbanceStream(
            model, self.n, unc, seed=seed, purpose=purpose, substeps=self.substeps, h=self.h, block=cfg.block,
            external_force=np.asarray(cfg.external_force), background=cfg.background)
        if self._dist.sub != self.substeps or self._dist.h != self.h:
            raise ValueError("the shared disturbance stream has another physics grid than this plant")
        # This plant's rows of the current block: wrench, force, increments (J, n, ...) or None.
        self._blk: tuple[Optional[np.ndarray], ...] = (None, None, None)
        self._has_wrench = self._dist.has_wrench or self._general_mu or unc.H_sigma is not None
        self._has_force = self._dist.has_force
        # Work buffers.
        N = self.n
        # Component-major (SoA) work arrays: numpy's inner loops then run over the N rollouts.
        self._qT = np.empty((4, N))
        self._qqT = np.empty((4, 4, N))
        self._RT = np.empty((9, N))  # rows R_11, R_12, ..., R_33 of each rollout's rotation matrix
        self._RT3 = self._RT.reshape(3, 3, N)
        self._MT = np.ascontiguousarray(_QQ_TO_R.T)
        self._rot = np.empty((3, 3, N))
        self._tmp = np.empty(N)
        self._tmp2 = np.empty(N)
        self._u = np.empty((N, 4))
        self._c = np.empty((N, 4))
        self._w = np.empty((N, 4))
        self._uc = np.empty((N, 4))
        self._clipped = np.empty((N, 4), dtype=bool)
        self._xbuf = (np.zeros((N, 12)), np.zeros((N, 12)))
        floor = FloorContact(qm) if cfg.flag_floor_contact else None
        self._floor = floor if floor else None
        self.x = self._xbuf[1]
        self.t = 0.0
        self._k = 0
        self._ready = False

    # --- state ---------------------------------------------------------------------------------
    def _measure(self, out: np.ndarray, psi_prev: np.ndarray) -> None:
        """The 12-state into ``out`` (N, 12) and the rotation matrices into self._RT, from the simulation state."""
        np.copyto(out[:, 0:3], self._pos)
        np.copyto(out[:, 3:6], self._lin)
        np.copyto(out[:, 9:12], self._ang)
        qT = self._qT
        np.copyto(qT, self._quat.T)
        np.multiply(qT[:, None, :], qT[None, :, :], out=self._qqT)
        np.matmul(self._MT, self._qqT.reshape(16, self.n), out=self._RT)
        R, t, t2 = self._RT, self._tmp, self._tmp2
        np.arctan2(R[7], R[8], out=out[:, 6])
        np.maximum(R[6], -1.0, out=t)  # |R_31| <= 1 up to rounding
        np.minimum(t, 1.0, out=t)
        np.arcsin(t, out=t)
        np.negative(t, out=out[:, 7])
        # psi within pi of the previous step's (continuous yaw): psi = raw + 2 pi round((prev - raw) / 2 pi).
        np.arctan2(R[3], R[0], out=t)
        np.subtract(psi_prev, t, out=t2)
        t2 *= 1.0 / _TWO_PI
        np.rint(t2, out=t2)
        t2 *= _TWO_PI
        np.add(t, t2, out=out[:, 8])

    def _write_state(self, x0: np.ndarray, ids: Optional[np.ndarray]) -> None:
        qpos, qvel = qpos_qvel_from_state(x0 if ids is None else x0[ids])
        rows = slice(None) if ids is None else ids
        self._pos[rows] = qpos[:, 0:3]
        self._quat[rows] = qpos[:, 3:7]
        self._lin[rows] = qvel[:, 0:3]
        self._ang[rows] = qvel[:, 3:6]
        self._sim.commit(ids)

    def reset(self, x0: np.ndarray) -> np.ndarray:
        x0 = check_initial_state(x0, self.n)
        if self._owns_stream:  # a lane's rows are checked with all the others' by its MujocoLanes: one warning
            _warn_heading(x0, self.model.uav.psi_0)
        self._ready = False  # until this reset is through: a refused one leaves no half-reset plant to step
        if self._floor is not None and self._owns_stream:  # a lane's rows: checked by its MujocoLanes, before any
            self._floor.check_start(x0)
        self._sim.reset(None)
        self._write_state(x0, None)
        self.x = self._xbuf[1]
        self._measure(self.x, x0[:, 8])
        if self._owns_stream:  # a shared stream is reset once by its MujocoLanes
            self._dist.reset()
        self.t = 0.0
        self._k = 0
        self._clip = np.zeros((self.n, 4), dtype=np.int64)
        self._clip_frozen = np.zeros((self.n, 4), dtype=np.int64)
        self._retired = np.zeros(self.n, dtype=bool)
        self._active: Optional[np.ndarray] = None  # ids still simulated (None: all)
        self._bad = np.zeros(self.n, dtype=bool)
        self._any_bad = False
        self._warn_prev = np.array(self._sim.warnings, dtype=np.int64)
        self._warn_total = int(self._warn_prev.sum())
        self._warn_counts = np.zeros((self.n, len(WARNING_NAMES)), dtype=np.int64)
        self._errors: list[str] = []
        self._ever_flagged = np.zeros(self.n, dtype=bool)
        self._floor_flagged = np.zeros(self.n, dtype=bool)
        self._ready = True
        return self.x.copy()

    # --- one control interval ------------------------------------------------------------------
    def step(self, U: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Advance by dt with U (N, 4) held; returns the (substeps, N, 12) states after each physics step."""
        if not self._ready:
            raise RuntimeError("call reset(x0) before step()")
        check_input(U, self.n)
        N, sub, k = self.n, self.substeps, self._k
        if out is None:
            out = np.empty((sub, N, 12))
        dist = self._dist
        B = dist.block
        if k % B == 0 and dist.active:
            blk, r = dist.get(k // B, self._lane), self._rows
            self._blk = tuple(None if a is None else a[:, r] for a in (blk.wrench, blk.force, blk.increments))
        wrench_rows, force_rows, _ = self._blk
        np.matmul(U, self._LT, out=self._c)  # L U + m g, from U's values now (a caller may reuse one buffer)
        self._c += self._hover
        x_prev = self.x
        u, ctrl, RT3 = self._u, self._ctrl, self._RT3
        force_T, torque_T = self._xf_force.T, self._xf_torque.T
        for i in range(sub):
            j = (k % B) * sub + i
            # Control: u = -K x + L U + m g e_1, clipped to the actuators' ranges (counted).
            np.matmul(x_prev, self._nKT, out=u)
            u += self._c
            uc = self._uc
            np.maximum(u, self._lo, out=uc)
            np.minimum(uc, self._hi, out=ctrl)
            np.not_equal(u, ctrl, out=self._clipped)
            np.add(self._clip, self._clipped, out=self._clip)
            # Disturbance wrench through xfrc_applied (world frame, at the centre of mass).
            if self._has_wrench:
                w = self._wrench(j, x_prev, (k * sub + i) * self.h)
                np.multiply(RT3[:, 2], w[:, 0], out=force_T)  # thrust along body z, in world
                if self._has_force:
                    self._xf_force += force_rows[j]
                rot = np.multiply(RT3, w[:, 1:4].T, out=self._rot)  # body moments rotated to world: R tau
                np.add(rot[:, 0], rot[:, 1], out=torque_T)
                torque_T += rot[:, 2]
                if self._has_ext_torque:
                    self._xf_torque += self._ext_torque
            else:
                if self._has_force:
                    np.copyto(self._xf_force, force_rows[j])
                if self._has_ext_torque:
                    np.copyto(self._xf_torque, self._ext_torque)
            failed, msg = self._sim.step(self._active)
            # Measured state, straight into the record (the previous one gives the yaw branch).
            xi = out[i]
            self._measure(xi, x_prev[:, 8])
            if failed is not None:
                self._flag(failed, msg)
            if self._floor is not None:
                hit = self._floor.touching(self._pos, self._RT3)
                if hit is not None:
                    self._flag(hit[~self._retired[hit]], "", self._floor_flagged)
            warn = self._sim.warnings
            total = int(warn.sum())
            if total != self._warn_total:
                self._on_warnings(warn, total)
            if self._any_bad:  # reported, never hidden: NaN from the failing step on, until quarantined
                keep = self._xbuf[(k * sub + i) % 2]  # the loop goes on from the measured values
                np.copyto(keep, xi)
                xi[self._bad] = np.nan
                xi = keep
            x_prev = xi
        self.x = x_prev
        self._k = k + 1
        self.t = self._k * self.dt
        return out

    def _wrench(self, j: int, x: np.ndarray, t: float) -> np.ndarray:
        """Body-frame input-channel wrench (N, 4) at physics step j of the current block."""
        (wrench_rows, _, increments_rows), unc = self._blk, self.uncertainty
        if not (self._general_mu or unc.H_sigma is not None):
            return wrench_rows[j]
        w = self._w
        if wrench_rows is not None:
            np.copyto(w, wrench_rows[j])
        else:
            w[...] = 0.0
        if self._general_mu:
            w += np.asarray(unc.H_mu(x, t), dtype=float) @ self._LT
        if unc.H_sigma is not None:
            dWf = increments_rows[j]
            w += np.einsum("nmw,nw->nm", unc.H_sigma(x), dWf / self.h) @ self._LT
        return w

    def _flag(self, ids: np.ndarray, message: str, count: Optional[np.ndarray] = None) -> None:
        """Report rollouts ``ids`` NaN from this physics step on; counted in ``count`` (default: flagged_by_mujoco)."""
        new = np.zeros(self.n, dtype=bool)
        new[np.asarray(ids, dtype=np.int64)] = True
        new &= ~self._bad
        if new.any():
            self._bad |= new
            self._any_bad = True
            counted = self._ever_flagged if count is None else count
            counted |= new
            if message and len(self._errors) < 10:
                self._errors.append(message)

    def _on_warnings(self, warn: np.ndarray, total: int) -> None:
        warn = np.asarray(warn, dtype=np.int64)
        rose = warn > self._warn_prev
        self._warn_counts += np.where(rose, warn - self._warn_prev, 0)
        self._warn_prev = warn.copy()
        self._warn_total = total
        self._flag(np.flatnonzero(rose.any(1)), "")

    def quarantine(self, mask: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """Put the masked (diverged) rollouts back to x0 and stop simulating them.

        The closed loop never records them again, so they are held at x0 rather than flown on
        (where they could diverge again, overflow and fill the log with MuJoCo warnings); their
        clipping and warning counts stop at the divergence.
        """
        mask = np.asarray(mask, dtype=bool)
        ids = np.flatnonzero(mask)
        if ids.size == 0:
            return self.x.copy()
        newly = mask & ~self._retired
        self._clip_frozen[newly] = self._clip[newly]
        self._retired |= mask
        self._active = np.flatnonzero(~self._retired).astype(np.int32)
        self._sim.reset(ids.astype(np.int32))
        self._write_state(np.asarray(x0, dtype=float), ids)
        x = self.x = self.x.copy()  # it may be a row of the caller's record
        fresh = np.empty((self.n, 12))
        self._measure(fresh, np.where(mask, x0[:, 8], x[:, 8]))
        x[mask] = fresh[mask]
        self._bad[mask] = False
        self._any_bad = bool(self._bad.any())
        self._warn_prev = np.array(self._sim.warnings, dtype=np.int64)
        self._warn_total = int(self._warn_prev.sum())
        return x.copy()

    # --- reporting -------------------------------------------------------------------------------
    @property
    def control_steps(self) -> int:
        """Control steps taken since the last reset."""
        return self._k

    def info(self) -> dict[str, Any]:
        """Clipping and MuJoCo-warning counts of the run so far.

        ``clip_counts``: physics steps at which each actuator's LQR command was clipped, summed over
        rollouts (a diverged rollout counts until it was flagged); ``clip_fraction``: the same over
        all physics steps of all rollouts; ``clip_counts_per_rollout`` (N, 4); ``warnings``: MuJoCo
        warnings by name; ``flagged_by_mujoco``: rollouts reported diverged because of a MuJoCo
        warning or error; ``floor_contacts``: rollouts reported diverged because they touched the floor
        (``MujocoConfig.flag_floor_contact``); ``errors``: the first MuJoCo error messages.
        """
        if not self._ready:
            return {}
        per = np.where(self._retired[:, None], self._clip_frozen, self._clip)
        return {
            "physics_timestep": self.h,
            "substeps": self.substeps,
            "ctrl_range": {nm: self.qm.ctrl_range[i].tolist() for i, nm in enumerate(ACTUATOR_NAMES)},
            **_clip_report(per, self._k * self.substeps * self.n),
            "warnings": {nm: int(self._warn_counts[:, i].sum()) for i, nm in enumerate(WARNING_NAMES)
                         if self._warn_counts[:, i].any()},
            "flagged_by_mujoco": int(self._ever_flagged.sum()),
            "floor_contacts": int(self._floor_flagged.sum()),
            "errors": list(self._errors),
        }

    def close(self) -> None:
        """Stop the disturbance worker thread (a later reset starts it again)."""
        if self._owns_stream:
            self._dist.close()
        self._sim.close()


def _clip_report(per: np.ndarray, steps: int) -> dict[str, Any]:
    """Clip counts and fractions per actuator from the (N, 4) per-rollout counts over ``steps`` physics steps
    of all rollouts together."""
    steps = max(steps, 1)
    return {
        "clip_counts": {nm: int(per[:, i].sum()) for i, nm in enumerate(ACTUATOR_NAMES)},
        "clip_fraction": {nm: float(per[:, i].sum() / steps) for i, nm in enumerate(ACTUATOR_NAMES)},
        "clip_counts_per_rollout": per,
    }


def lane_count(config: MujocoConfig, n: int, uncertainty: Optional[Uncertainty]) -> int:
    """How many lanes ``config`` gives n rollouts under ``uncertainty`` (``MujocoConfig.lanes``).

    Never depends on the thread count.
    """
    if uncertainty is not None and not uncertainty.time_only:
        return 1
    return max(1, min(config.lanes, n // 2))


class MujocoLanes:
    """N rigid-body rollouts as G lanes: MujocoPlants on contiguous rows that share one disturbance stream.

    The Plant protocol over all N rollouts (``step`` steps the lanes in turn), and ``lanes``, the
    (rows, plant) pairs that :func:`~drsil_mj.rollout.rollout` runs as concurrent closed loops. The
    stream is the one of all N rollouts and every computation is row by row, so the numbers are
    those of a single MujocoPlant up to the rounding of batched products of other sizes.
    """

    name = "mujoco"

    def __init__(self, model: UAVModel, n: int, uncertainty: Optional[Uncertainty] = None, *, seed: int = 0,
                 purpose: str = "evaluate", config: "MujocoConfig | dict[str, Any] | None" = None,
                 task: Optional[TaskConfig] = None, quadrotor: Optional[QuadrotorModel] = None,
                 lanes: Optional[int] = None) -> None:
        cfg = _as_config(config)
        n = check_int("MujocoLanes", "n", n)
        unc = check_realization(uncertainty, n, "MujocoLanes")
        G = lane_count(cfg, n, unc) if lanes is None else check_int("MujocoLanes", "lanes", lanes)
        if G > n:
            raise ConfigError(f"MujocoLanes.lanes = {G} must be at most the number of rollouts {n}")
        qm = quadrotor if quadrotor is not None else cfg.build(model.uav, task=task)
        self.stream = DisturbanceStream(model, n, unc, seed=seed, purpose=purpose, substeps=_substeps(qm, model),
                                        h=qm.timestep, block=cfg.block,
                                        external_force=np.asarray(cfg.external_force),
                                        background=cfg.background, lanes=G)
        threads = cfg.nthread or os.cpu_count() or 1
        edges = [round(i * n / G) for i in range(G + 1)]
        self.lanes: list[tuple[slice, MujocoPlant]] = []
        for g in range(G):
            rows = slice(edges[g], edges[g + 1])
            plant = MujocoPlant(model, rows.stop - rows.start, unc, seed=seed, purpose=purpose, config=cfg,
                                quadrotor=qm, stream=self.stream, lane=g, rows=rows,
                                nthread=max(1, threads // G + (g < threads % G)))
            self.lanes.append((rows, plant))
        first = self.lanes[0][1]
        self.config, self.model, self.qm, self.uncertainty = cfg, model, qm, unc
        self.n, self.dt, self.substeps, self.h = n, first.dt, first.substeps, first.h
        self.seed, self.purpose = seed, purpose

    @property
    def x(self) -> np.ndarray:
        return np.concatenate([plant.x for _, plant in self.lanes])

    @property
    def t(self) -> float:
        return self.lanes[0][1].t

    def reset(self, x0: np.ndarray) -> np.ndarray:
        x0 = check_initial_state(x0, self.n)
        _warn_heading(x0, self.model.uav.psi_0)  # once over all rows (a lane's reset leaves it to this)
        for r, plant in self.lanes:  # every lane's start first: a refusal leaves no lane restarted
            plant._ready = False
            if plant._floor is not None:
                plant._floor.check_start(x0[r], r.start)
        self.stream.reset()
        return np.concatenate([plant.reset(x0[r]) for r, plant in self.lanes])

    def step(self, U: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Advance every lane by dt with U (N, 4) held, in turn; returns the (substeps, N, 12) states."""
        U = np.asarray(U, dtype=float)
        check_input(U, self.n)
        if out is None:
            out = np.empty((self.substeps, self.n, 12))
        for r, plant in self.lanes:
            plant.step(U[r], out=out[:, r])
        return out

    def quarantine(self, mask: np.ndarray, x0: np.ndarray) -> np.ndarray:
        mask, x0 = np.asarray(mask, dtype=bool), np.asarray(x0, dtype=float)
        return np.concatenate([plant.quarantine(mask[r], x0[r]) for r, plant in self.lanes])

    def info(self) -> dict[str, Any]:
        """MujocoPlant.info over all lanes."""
        parts = [plant.info() for _, plant in self.lanes]
        if not all(parts):
            return {}
        first = parts[0]
        per = np.concatenate([q["clip_counts_per_rollout"] for q in parts])
        warnings: dict[str, int] = {}
        for q in parts:
            for name, count in q["warnings"].items():
                warnings[name] = warnings.get(name, 0) + count
        return {
            **{k: first[k] for k in ("physics_timestep", "substeps", "ctrl_range")},
            # the lanes step together: all N rollouts took the first lane's physics steps
            **_clip_report(per, self.lanes[0][1].control_steps * self.substeps * self.n),
            "warnings": {nm: warnings[nm] for nm in WARNING_NAMES if nm in warnings},
            "flagged_by_mujoco": sum(q["flagged_by_mujoco"] for q in parts),
            "floor_contacts": sum(q["floor_contacts"] for q in parts),
            "errors": [e for q in parts for e in q["errors"]][:10],
        }

    def stop(self) -> None:
        """Release lanes waiting on the shared stream (a lane of the run failed)."""
        self.stream.stop()

    def close(self) -> None:
        for _, plant in self.lanes:
            plant.close()
        self.stream.close()


def _factory(model: UAVModel, n: int, uncertainty: Uncertainty, *, seed: int, purpose: str,
             **options: Any) -> "MujocoPlant | MujocoLanes":
    check_plant_options("mujoco", options, ("config", "task", "quadrotor"), " (MujocoConfig fields go inside 'config')")
    options["config"] = _as_config(options.get("config"))
    if lane_count(options["config"], n, uncertainty) > 1:
        return MujocoLanes(model, n, uncertainty, seed=seed, purpose=purpose, **options)
    return MujocoPlant(model, n, uncertainty, seed=seed, purpose=purpose, **options)


def _register() -> None:
    from ..rollout import register_plant

    register_plant("mujoco", _factory)


_register()
