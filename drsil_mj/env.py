"""A dm_control environment of the planner's problem on the rigid-body quadrotor (dm_control suite style).

    env = drsil_mj.env.load(uncertainty=UncertaintyConfig(), l1=L1Config(), seed=0)
    ts = env.reset()
    while not ts.last():
        ts = env.step(policy(ts.observation))       # a = Delta d, every 0.1 s
    frame = env.physics.render(240, 320, camera_id="top_down")

* :class:`Physics` is the hardware: the MuJoCo quadrotor (the full rendering model of
  ``assets/quadrotor.xml``, task markers included) with its in-process low-level loop,
  i.e. a one-rollout :class:`~drsil_mj.plant.mujoco.MujocoPlant` stepping this Physics'
  own MjData: the LQR every physics step, the disturbances through ``xfrc_applied``,
  and L1-DRAC (when enabled; or your own augmentation, ``augmentation=`` as in
  :func:`~drsil_mj.rollout.rollout`) every control step dt, fed from the same measured state.
* :class:`CircleTracking` is the task: the action is the planner's reference increment
  a = Delta d (4,), applied every control timestep of the environment (the planner
  period, 0.1 s) and held; the observation is the planner state, ``state`` x (12,) and
  ``reference`` d (4,) (``flat_observation=True`` gives s = (x, d), the policy input, as
  ``observation["observations"]``);
  the reward is minus the distance from the position to the reference circle (m).

dm_env semantics: ``reset()`` starts episode e = 0, 1, 2, ... and returns a FIRST step
(reward and discount None); a step returns MID with discount 1, and LAST either at the
horizon (truncation, discount 1) or when the rollout diverges (non-finite state, a MuJoCo
warning, or the RolloutConfig bounds: termination, discount 0 even on the horizon's step, and
the observation is the last finite state). A step after LAST starts a new episode. The
Physics cannot be snapshotted (``set_state``, ``copy`` and pickling raise): the loop's state is not all
in MjData; episodes are deterministic for a seed, so replay the actions to branch. Episode e has rollout e's
initial condition and epistemic realization of an evaluation with the same seed and purpose
(so it is paired with ``evaluate(..., plant="mujoco")``); its Brownian path comes from a seed
derived from (seed, purpose, e). Rendering needs an OpenGL backend (``MUJOCO_GL=egl`` or
``osmesa`` headless).
"""

from __future__ import annotations

import collections
from typing import Any, Optional

import dm_env
import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.mujoco import wrapper
from dm_control.rl import control
from dm_env import specs

from .config import ConfigError, check_positive, periods_ratio
from .initial_conditions import EVAL_LAW, InitialConditionConfig, sample_initial_conditions
from .model import UAVModel
from .plant.mujoco import MujocoConfig, MujocoPlant
from .plant.uav import UAVConfig
from .plant.uncertainty import Uncertainty, UncertaintyConfig
from .rollout import RolloutConfig, bad_states
from .seeding import KEYS, check_purpose, check_seed, generator
from .task import TaskConfig
from .timing import TimingConfig

__all__ = ["Physics", "CircleTracking", "Environment", "load"]

_NO_SNAPSHOT = ("this Physics cannot be snapshotted: the low-level loop's state (held reference, clock, "
                "measured state, noise stream, L1-DRAC's estimates) is not in MjData, so set_state/copy "
                "would continue a different rollout; episodes are deterministic for a seed, so build a "
                "second environment with the same arguments and replay the actions instead")


class Physics(dm_mujoco.Physics):
    """The rigid-body quadrotor with its low-level loop; ``step(n)`` runs n physics steps of it."""

    @classmethod
    def build(cls, model: UAVModel, config: MujocoConfig, task: TaskConfig) -> "Physics":
        """The rendering model (visual geoms and this task's markers) with no episode started."""
        qm = config.build(model.uav, task=task, visuals=True)
        physics = cls.from_model(wrapper.MjModel(qm.model))
        physics._setup(model, config, qm)
        return physics

    def _setup(self, model: UAVModel, config: MujocoConfig, qm: Any) -> None:
        self.uav_model, self.mujoco_config, self.quadrotor = model, config, qm
        self.plant: Optional[MujocoPlant] = None
        self.l1: Any = None  # the episode's augmentation: L1-DRAC or yours (None: off)
        self._d = np.zeros((1, 4))
        self._x = np.zeros((1, 12))
        self._bounds = RolloutConfig()
        self.diverged = False

    # --- episode -----------------------------------------------------------------------------
    def start_episode(self, x0: np.ndarray, d0: np.ndarray, uncertainty: Uncertainty, augmentation: Any,
                      noise_seed: int, purpose: str) -> None:
        """Put the body at x0 with reference d0, under this episode's uncertainty (and L1-DRAC or your own
        augmentation: its factory, drsil_mj.control.augmentation)."""
        if self.plant is not None:
            self.plant.close()
        self.plant = MujocoPlant(self.uav_model, 1, uncertainty, seed=noise_seed, purpose=purpose,
                                 config=self.mujoco_config, quadrotor=self.quadrotor, datas=[self.data.ptr])
        self._x = self.plant.reset(np.asarray(x0, dtype=float).reshape(1, 12)).copy()
        self._d = np.asarray(d0, dtype=float).reshape(1, 4).copy()
        self.diverged = False
        if augmentation is not None:
            from .control.augmentation import build

            self.l1 = build(augmentation, self.uav_model, 1, self.plant)
            self.l1.reset(self._x)
        else:
            self.l1 = None
        self._sync()

    @property
    def state(self) -> np.ndarray:
        """The measured 12-state x (last finite one after a divergence)."""
        return self._x[0]

    @property
    def reference(self) -> np.ndarray:
        """The held reference d = (x_d, y_d, z_d, psi_d)."""
        return self._d[0]

    def set_reference(self, d: np.ndarray) -> None:
        self._d = np.asarray(d, dtype=float).reshape(1, 4).copy()

    # --- state -------------------------------------------------------------------------------
    def set_state(self, physics_state: np.ndarray, sig: Optional[int] = None) -> None:
        """Not supported: the low-level loop's state lives outside MjData (see :meth:`copy`)."""
        raise NotImplementedError(_NO_SNAPSHOT)

    def __getstate__(self) -> Any:  # pickle, copy.copy and copy.deepcopy (dm_control's copies MjData alone)
        raise NotImplementedError(_NO_SNAPSHOT)

    def copy(self, share_model: bool = False) -> "Physics":
        """Not supported: MjData holds only the body's state, not the low-level loop's.

        The held reference, the plant's clock, the measured state, the aleatoric noise stream
        and L1-DRAC's estimates are Python-side state of the loop; restoring qpos/qvel alone
        would continue a different rollout. Episodes are deterministic for a seed: to branch,
        build a second environment with the same arguments and replay the actions.
        """
        raise NotImplementedError(_NO_SNAPSHOT)

    # --- stepping ----------------------------------------------------------------------------
    def step(self, nstep: Optional[int] = None) -> None:
        """Run ``nstep`` physics steps (a multiple of the plant's substeps; default: one control step dt)."""
        if self.plant is None:
            raise RuntimeError("no episode started: reset the environment first")
        sub = self.plant.substeps
        if nstep is None:
            nstep = sub
        if isinstance(nstep, bool) or not isinstance(nstep, (int, np.integer)) or nstep < 1 or nstep % sub:
            raise ValueError(f"nstep = {nstep!r} must be a positive integer multiple of the {sub} physics steps "
                             "per control step")
        if self.diverged:
            return
        for _ in range(nstep // sub):
            U = self._d if self.l1 is None else self._d + self.l1.input()
            states = self.plant.step(U)  # every physics step is checked, as rollout() checks them
            if bad_states(states, self._bounds).any():
                self.diverged = True
                break
            self._x = states[-1].copy()
            if self.l1 is not None:
                self.l1.update(self._x, self._d)
        self._sync()

    def _sync(self) -> None:
        """Positions, orientations and cameras of the current state, for rendering (no dynamics)."""
        m, d = self.model.ptr, self.data.ptr
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_camlight(m, d)

    def time(self) -> float:
        plant = getattr(self, "plant", None)
        return 0.0 if plant is None else float(plant.t)


class Environment(control.Environment):
    """dm_control's Environment, with a divergence on the episode's last step a termination.

    dm_control checks the time limit before the task's termination, so a rollout that diverges
    on the last step would end as a truncation with discount 1; here it gets discount 0.
    """

    def step(self, action: Any) -> dm_env.TimeStep:
        ts = super().step(action)
        if ts.last() and ts.discount != 0.0 and getattr(self.physics, "diverged", False):
            ts = ts._replace(discount=0.0)
        return ts


class CircleTracking(control.Task):
    """The paper's task for a planner: follow the circle, next to the unsafe region."""

    def __init__(self, model: UAVModel, task: TaskConfig, *, uncertainty: Optional[UncertaintyConfig] = None,
                 l1: Any = None, augmentation: Any = None, seed: int = 0, purpose: str = "evaluate",
                 law: InitialConditionConfig = EVAL_LAW) -> None:
        from .control.augmentation import resolve

        if uncertainty is not None and not isinstance(uncertainty, UncertaintyConfig):
            raise ConfigError(f"uncertainty must be an UncertaintyConfig or None, got {type(uncertainty).__name__}")
        seed = check_seed(seed)
        check_purpose(purpose)
        self.model, self.task, self.uncertainty = model, task, uncertainty
        self.augmentation = resolve(l1, augmentation)  # the factory of L1-DRAC or yours, or None
        self.seed, self.purpose, self.law = seed, purpose, law
        self.episode = -1

    # --- specs ---------------------------------------------------------------------------------
    def action_spec(self, physics: Physics) -> specs.Array:
        return specs.Array((4,), np.float64, name="delta_reference")

    def observation_spec(self, physics: Physics) -> "collections.OrderedDict[str, specs.Array]":
        return collections.OrderedDict(state=specs.Array((12,), np.float64, name="state"),
                                       reference=specs.Array((4,), np.float64, name="reference"))

    # --- episode -------------------------------------------------------------------------------
    def initialize_episode(self, physics: Physics) -> None:
        self.episode += 1
        e = self.episode
        # Rollout e's own streams, drawn directly (a reset costs the same at every episode).
        x0, d0 = sample_initial_conditions(self.law, self.task, 1, self.seed, self.purpose, start=e)
        realization = Uncertainty(aleatoric=False)
        if self.uncertainty is not None:
            realization = self.uncertainty.sample(self.seed, 1, self.purpose, start=e)
        noise_seed = int(generator(self.seed, self.purpose, KEYS["episode_noise"] + e).integers(0, 2**62))
        physics.start_episode(x0[0], d0[0], realization, self.augmentation, noise_seed, self.purpose)

    def before_step(self, action: Any, physics: Physics) -> None:
        a = np.asarray(action)
        if a.shape != (4,):
            raise ValueError(f"action must be Delta d of shape (4,) = (dx_d, dy_d, dz_d, dpsi_d), got shape {a.shape}")
        if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
            raise ValueError(f"action must be real numbers, got dtype {a.dtype}")
        a = a.astype(np.float64)
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a.tolist()}")
        physics.set_reference(physics.reference + a)

    def get_observation(self, physics: Physics) -> "collections.OrderedDict[str, np.ndarray]":
        return collections.OrderedDict(state=physics.state.copy(), reference=physics.reference.copy())

    def get_reward(self, physics: Physics) -> float:
        """Minus the distance (m) from the position to the reference circle (radial and altitude error)."""
        p = physics.state[0:3]
        radial = float(self.task.radial_error(p))
        return -float(np.hypot(radial, p[2] - self.task.altitude))

    def get_termination(self, physics: Physics) -> Optional[float]:
        return 0.0 if physics.diverged else None


def load(*, uncertainty: Optional[UncertaintyConfig] = None, l1: Any = None, augmentation: Any = None, seed: int = 0,
         purpose: str = "evaluate", uav: Optional[UAVConfig] = None, timing: Optional[TimingConfig] = None,
         task: Optional[TaskConfig] = None, mujoco_config: Optional[MujocoConfig] = None,
         law: InitialConditionConfig = EVAL_LAW, time_limit: Optional[float] = None,
         flat_observation: bool = False) -> Environment:
    """The dm_control environment of the planner on the rigid-body quadrotor.

    Args:
      uncertainty: the true system's uncertainty law (None: nominal deterministic).
      l1: an ``L1Config`` to augment the low-level loop with L1-DRAC (None: off).
      augmentation: your own controller in L1-DRAC's place, its factory (model, n, plant) (n = 1 here;
        drsil_mj.control.augmentation); at most one of ``l1`` and ``augmentation``.
      seed, purpose: where every episode's draws come from (episode e = rollout e of an evaluation).
      uav, timing, task, mujoco_config: the configs (defaults: the paper's).
      law: law of the initial conditions (default: the evaluation's, angles in [3 pi / 4, 5 pi / 4]).
      time_limit: episode length in s (default: the horizon, 15 s); a multiple of the planner period.
      flat_observation: s = (x, d) as one (16,) array, under the observation dict's single key
        ``"observations"`` (dm_control's flattening), instead of the dict {state, reference}.
    """
    model = UAVModel(uav, timing)
    task = task if task is not None else TaskConfig()
    for name, value, kind, what in (("task", task, TaskConfig, "a TaskConfig"),
                                    ("law", law, InitialConditionConfig, "an InitialConditionConfig")):
        if not isinstance(value, kind):
            raise ConfigError(f"{name} must be {what}, got {type(value).__name__}")
    if not isinstance(flat_observation, (bool, np.bool_)):
        raise ConfigError(f"flat_observation must be True or False, got {flat_observation!r}")
    cfg = mujoco_config if mujoco_config is not None else MujocoConfig()
    if not isinstance(cfg, MujocoConfig):
        raise ConfigError(f"mujoco_config must be a MujocoConfig, got {type(cfg).__name__}")
    horizon = model.timing.horizon if time_limit is None else time_limit
    if time_limit is not None:
        check_positive("load", "time_limit", time_limit)
        periods_ratio("TimingConfig.planner_period", model.timing.planner_period, "time_limit", time_limit)
    tracking = CircleTracking(model, task, uncertainty=uncertainty, l1=l1, augmentation=augmentation, seed=seed,
                              purpose=purpose, law=law)  # l1 / augmentation checked there
    physics = Physics.build(model, cfg, task)
    # Checked here, before any episode: the physics step divides the control interval.
    periods_ratio("MujocoConfig.timestep (the physics step)", physics.quadrotor.timestep,
                  "TimingConfig.dt (the control interval)", model.dt)
    return Environment(physics, tracking, time_limit=horizon, control_timestep=model.timing.planner_period,
                       flat_observation=bool(flat_observation))
