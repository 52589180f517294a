"""Expert demonstrations (paper, Sections II-A and IV; DESIGN.md, "Demonstrations").

n rollouts x L_d planner steps of the expert on the nominal deterministic model
(eq. 2), initial positions uniform within 0.1 m (radially) of the circle at
uniform angles, at rest, d_0 = (p_0, psi_0). For each planner step k of rollout
i the dataset stores the planner state s_k = (x_k, d_k), the expert action
a_k = pi*(s_k) = Delta d_k and the expert Jacobian d pi*/d s at s_k (and, on
request, its Hessian, for TaSIL of order p = 2).

File format (``.npz``, loaded with ``allow_pickle=False``):

| key         | shape               | meaning                                          |
|-------------|---------------------|--------------------------------------------------|
| ``format``  | ()                  | the string ``"drsil-mj/demonstrations/v1"``      |
| ``s``       | (n, L, 16)          | planner states (x, d), float64                   |
| ``a``       | (n, L, 4)           | expert actions Delta d                           |
| ``jacobian``| (n, L, 4, 16)       | d pi* / d s at s                                 |
| ``hessian`` | (n, L, 4, 16, 16)   | d^2 pi* / d s^2 at s (only if requested)         |
| ``x``       | (n, L * spp + 1, 12)| the physics-rate states of the demonstrations    |
| ``t``       | (L,)                | planner-tick times in s                          |
| ``config``  | ()                  | JSON of the generating configuration             |
"""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from .config import Config, ConfigError, check_bool, check_int
from .initial_conditions import DEMO_LAW, InitialConditionConfig, sample_initial_conditions
from .io import atomic_path
from .model import UAVModel
from .planner.derivatives import batched_hessian, batched_jacobian
from .planner.expert import ExpertConfig, ExpertPlanner
from .plant.uav import UAVConfig
from .rollout import rollout
from .task import TaskConfig
from .timing import TimingConfig

__all__ = ["DemoConfig", "Demonstrations", "generate_demonstrations", "FORMAT"]

FORMAT = "drsil-mj/demonstrations/v1"


@dataclasses.dataclass(frozen=True)
class DemoConfig(Config):
    """How many demonstrations, of what length, from which initial conditions."""

    n_rollouts: int = 10
    """Number of expert rollouts n (>= 1)."""
    steps: int = 150
    """Planner steps per rollout L_d (>= 1); the rollout lasts steps x planner_period."""
    seed: int = 0
    """Seed of the initial conditions (>= 0)."""
    initial: InitialConditionConfig = DEMO_LAW
    """Law of the initial conditions (angles over the whole circle by default)."""
    hessian: bool = False
    """Also store the expert Hessians (needed for TaSIL of order p = 2)."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_int(o, "n_rollouts", self.n_rollouts)
        check_int(o, "steps", self.steps)
        check_int(o, "seed", self.seed, minimum=0)
        if not isinstance(self.initial, InitialConditionConfig):
            raise ConfigError(f"{o}.initial must be an InitialConditionConfig")
        check_bool(o, "hessian", self.hessian)


@dataclasses.dataclass(frozen=True)
class Demonstrations:
    """A demonstration dataset (numpy arrays, rollout-major)."""

    s: np.ndarray
    a: np.ndarray
    jacobian: np.ndarray
    x: np.ndarray
    t: np.ndarray
    config: dict[str, Any]
    hessian: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        self.validate()

    @property
    def n_rollouts(self) -> int:
        return self.s.shape[0]

    @property
    def steps(self) -> int:
        return self.s.shape[1]

    @property
    def n_samples(self) -> int:
        return self.n_rollouts * self.steps

    def validate(self) -> None:
        """Check every array's shape and finiteness; raise ValueError naming the field."""
        if self.s.ndim != 3 or self.s.shape[2] != 16:
            raise ValueError(f"demonstrations field 's' must have shape (n, L, 16), got {self.s.shape}")
        n, L, _ = self.s.shape
        expected = {"a": (n, L, 4), "jacobian": (n, L, 4, 16), "t": (L,)}
        if self.hessian is not None:
            expected["hessian"] = (n, L, 4, 16, 16)
        for key, shape in expected.items():
            arr = getattr(self, key)
            if arr.shape != shape:
                raise ValueError(f"demonstrations field {key!r} must have shape {shape}, got {arr.shape}")
        if self.x.ndim != 3 or self.x.shape[0] != n or self.x.shape[2] != 12:
            raise ValueError(f"demonstrations field 'x' must have shape ({n}, K, 12), got {self.x.shape}")
        for key in ("s", "a", "jacobian", "hessian"):
            arr = getattr(self, key)
            if arr is not None and not np.isfinite(arr).all():
                raise ValueError(f"demonstrations field {key!r} holds non-finite values")

    def save(self, path: "str | os.PathLike[str]") -> Path:
        """Write the ``.npz`` file atomically."""
        arrays = dict(format=np.array(FORMAT), s=self.s, a=self.a, jacobian=self.jacobian, x=self.x, t=self.t,
                      config=np.array(json.dumps(self.config, sort_keys=True)))
        if self.hessian is not None:
            arrays["hessian"] = self.hessian
        with atomic_path(path, suffix=".npz") as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
        return Path(path)

    @classmethod
    def load(cls, path: "str | os.PathLike[str]") -> "Demonstrations":
        """Read and validate a dataset; a missing field or wrong shape is a clear error."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no demonstrations file at {path}")
        if not zipfile.is_zipfile(path):
            raise ValueError(f"{path} is not a readable demonstrations .npz file (not a zip archive; "
                             "`drsil-mj demos` writes one)")
        try:
            with np.load(path, allow_pickle=False) as f:
                data = {k: f[k] for k in f.files}
        except Exception as e:  # zipfile / format errors
            raise ValueError(f"{path} is not a readable demonstrations .npz file: {e}") from e
        missing = [k for k in ("format", "s", "a", "jacobian", "x", "t", "config") if k not in data]
        if missing:
            raise ValueError(f"{path} lacks the demonstrations field(s) {', '.join(missing)}")
        if str(data["format"]) != FORMAT:
            raise ValueError(f"{path} has format {str(data['format'])!r}, expected {FORMAT!r}")
        return cls(s=data["s"], a=data["a"], jacobian=data["jacobian"], x=data["x"], t=data["t"],
                   config=json.loads(str(data["config"])), hessian=data.get("hessian"))


def generate_demonstrations(
    config: DemoConfig | None = None,
    *,
    uav: UAVConfig | None = None,
    timing: TimingConfig | None = None,
    task: TaskConfig | None = None,
    expert: ExpertConfig | None = None,
) -> Demonstrations:
    """Roll the expert out on the nominal deterministic model and label every planner state."""
    cfg = config if config is not None else DemoConfig()
    task = task if task is not None else TaskConfig()
    base = timing if timing is not None else TimingConfig()
    timing = base.replace(horizon=cfg.steps * base.planner_period)
    model = UAVModel(uav, timing)
    pi_star = ExpertPlanner(task, expert, timing.planner_period)
    x0, d0 = sample_initial_conditions(cfg.initial, task, cfg.n_rollouts, cfg.seed, "demos")
    traj = rollout(model, pi_star, x0, d0, plant="linear", uncertainty=None, seed=cfg.seed, purpose="demos")
    if traj.diverged.any():
        raise RuntimeError(f"{int(traj.diverged.sum())} expert demonstration(s) diverged; check the configuration")
    s = np.ascontiguousarray(traj.s)
    flat = torch.from_numpy(s.reshape(-1, 16))
    jac = batched_jacobian(pi_star, flat).detach().numpy().reshape(*s.shape[:2], 4, 16)
    hess = None
    if cfg.hessian:
        hess = batched_hessian(pi_star, flat).detach().numpy().reshape(*s.shape[:2], 4, 16, 16)
    generating = {
        "demos": cfg.to_dict(), "uav": model.uav.to_dict(), "timing": timing.to_dict(),
        "task": task.to_dict(), "expert": pi_star.config.to_dict(),
    }
    return Demonstrations(s=s, a=np.ascontiguousarray(traj.a), jacobian=jac, x=np.ascontiguousarray(traj.x),
                          t=traj.t_planner.copy(), config=generating, hessian=hess)
