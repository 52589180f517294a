"""The closed loop: planner every planner period, reference held, plant every dt.

    every planner period:  a = pi(s), s = (x, d);   d <- d + a   (held, zero-order)
    every control step:    U = d (+ U_L1);  x <- plant.step(U)

One function serves every planner (expert or learned, any object with
``act(s) -> a`` or a torch module), both plants (``plant="linear" | "mujoco"``),
with or without uncertainty and L1-DRAC. Everything is batched over a leading
rollout axis. Rollout i's initial condition and epistemic realization depend only on
(seed, purpose, i); the Brownian increments of a batch on (seed, purpose, N)
(:mod:`drsil_mj.plant.noise`).

A rollout whose state turns non-finite or leaves ``RolloutConfig``'s bounds at any
physics step is flagged ``diverged`` (its recorded states are NaN from then on); it is never
dropped, and every metric reports the diverged rate.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import numpy as np

from .config import Config, ConfigError, check_positive
from .model import UAVModel
from .plant.base import Plant
from .plant.uncertainty import Uncertainty, UncertaintyConfig
from .planner.base import Planner, as_planner

__all__ = ["RolloutConfig", "Trajectory", "rollout", "register_plant", "PLANTS"]


@dataclasses.dataclass(frozen=True)
class RolloutConfig(Config):
    """Divergence bounds of the closed loop."""

    position_bound: float = 10.0
    """A rollout whose |p| (any axis, m) exceeds this is flagged diverged (> 0)."""
    tilt_bound: float = 1.2
    """A rollout whose |phi| or |theta| (rad) exceeds this is flagged diverged (> 0)."""

    def __post_init__(self) -> None:
        check_positive(type(self).__name__, "position_bound", self.position_bound)
        check_positive(type(self).__name__, "tilt_bound", self.tilt_bound)


@dataclasses.dataclass
class Trajectory:
    """Recorded closed-loop rollouts (numpy; N rollouts on the leading axis)."""

    plant: str
    """"linear" or "mujoco"."""
    t: np.ndarray
    """(K + 1,) physics-step times, from 0 to the horizon."""
    x: np.ndarray
    """(N, K + 1, 12) states at every physics step (x[:, 0] is x0); NaN after divergence."""
    t_planner: np.ndarray
    """(P,) planner-tick times."""
    s: np.ndarray
    """(N, P, 16) planner inputs s = (x, d) at each tick (d before the tick's action)."""
    a: np.ndarray
    """(N, P, 4) planner outputs Delta d."""
    steps_per_planner: int
    """Control steps per planner tick."""
    substeps: int
    """Physics steps per control step."""
    diverged: np.ndarray
    """(N,) True where the rollout was flagged diverged."""
    diverged_step: np.ndarray
    """(N,) first physics-step index at which it was out of bounds, -1 if never."""
    u_l1: Optional[np.ndarray] = None
    """(N, C, 4) L1-DRAC input over each control step, if L1-DRAC ran."""
    predictor_error: Optional[np.ndarray] = None
    """(N, C, 12) L1-DRAC predictor error X_hat - X at each control step, if L1-DRAC ran."""
    info: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Plant-specific extras (e.g. MuJoCo clipping counts)."""

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def positions(self) -> np.ndarray:
        """(N, K + 1, 3)."""
        return self.x[..., 0:3]

    @property
    def reference(self) -> np.ndarray:
        """(N, P, 4) reference d held after each planner tick."""
        return self.s[..., 12:16] + self.a

    @property
    def control_states(self) -> np.ndarray:
        """(N, C + 1, 12) states at control steps."""
        return self.x[:, :: self.substeps]

    def take(self, idx: Any) -> "Trajectory":
        """A subset of rollouts."""
        pick = lambda v: None if v is None else v[idx]  # noqa: E731
        return dataclasses.replace(
            self, x=self.x[idx], s=self.s[idx], a=self.a[idx], diverged=self.diverged[idx],
            diverged_step=self.diverged_step[idx], u_l1=pick(self.u_l1), predictor_error=pick(self.predictor_error),
        )


PlantFactory = Callable[..., Plant]
PLANTS: dict[str, PlantFactory] = {}


def register_plant(name: str, factory: PlantFactory) -> None:
    """Make ``plant=name`` available to :func:`rollout`.

    ``factory(model, n, uncertainty, seed=, purpose=, **options) -> Plant``.
    """
    PLANTS[name] = factory


def _linear_factory(model: UAVModel, n: int, uncertainty: Uncertainty, *, seed: int, purpose: str,
                    **options: Any) -> Plant:
    from .plant.linear import LinearPlant

    return LinearPlant(model, n, uncertainty, seed=seed, purpose=purpose, **options)


register_plant("linear", _linear_factory)


def _make_plant(plant: "str | Plant", model: UAVModel, n: int, uncertainty: Uncertainty, seed: int,
                purpose: str, options: dict[str, Any]) -> Plant:
    if isinstance(plant, str):
        if plant == "mujoco" and "mujoco" not in PLANTS:
            from .plant import mujoco as _  # noqa: F401  (registers itself)
        if plant not in PLANTS:
            raise ConfigError(f"plant must be one of {', '.join(sorted(PLANTS) + ['mujoco'])}; got {plant!r}")
        return PLANTS[plant](model, n, uncertainty, seed=seed, purpose=purpose, **options)
    if options:
        raise ConfigError("plant options are only accepted with a plant name, not a Plant instance")
    return plant


def rollout(
    model: UAVModel,
    planner: "Planner | Any",
    x0: np.ndarray,
    d0: Optional[np.ndarray] = None,
    *,
    plant: "str | Plant" = "linear",
    uncertainty: "UncertaintyConfig | Uncertainty | None" = None,
    l1: Any = None,
    seed: int = 0,
    purpose: str = "evaluate",
    config: RolloutConfig | None = None,
    plant_options: Optional[dict[str, Any]] = None,
    progress: bool = False,
) -> Trajectory:
    """Run the closed loop for the model's horizon.

    Args:
      model: the nominal model (its timing sets dt, planner period and horizon).
      planner: ``act(s) -> a`` on numpy, or a torch module s -> a.
      x0: (N, 12) initial states. d0: (N, 4) initial references (default: x0's
        position and yaw, DESIGN.md).
      plant: "linear", "mujoco", or a Plant instance built for N rollouts.
      uncertainty: an UncertaintyConfig (sampled from ``seed``), a realization, or
        None for none (the nominal deterministic system).
      l1: None, or an ``L1Config`` to augment the input with L1-DRAC (eq. 7).
      seed, purpose: where every random draw of the run comes from.
      config: divergence bounds.
      plant_options: extra keyword options for the named plant (e.g. MuJoCo's config).
      progress: show a progress bar over planner ticks.
    """
    cfg = config if config is not None else RolloutConfig()
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 2 or x0.shape[1] != 12 or x0.shape[0] < 1:
        raise ValueError(f"x0 must have shape (N, 12) with N >= 1, got {x0.shape}")
    n = x0.shape[0]
    d = x0[:, [0, 1, 2, 8]].copy() if d0 is None else np.array(d0, dtype=float)
    if d.shape != (n, 4):
        raise ValueError(f"d0 must have shape ({n}, 4), got {d.shape}")
    if not (np.isfinite(x0).all() and np.isfinite(d).all()):
        raise ValueError("x0 and d0 must be finite")
    act = as_planner(planner).act

    if uncertainty is None:
        realization = Uncertainty(aleatoric=False)
    elif isinstance(uncertainty, UncertaintyConfig):
        realization = uncertainty.sample(seed, n, purpose)
    elif isinstance(uncertainty, Uncertainty):
        realization = uncertainty
    else:
        raise TypeError(f"uncertainty must be an UncertaintyConfig, an Uncertainty or None, got {type(uncertainty).__name__}")
    sim = _make_plant(plant, model, n, realization, seed, purpose, dict(plant_options or {}))
    if sim.n != n:
        raise ValueError(f"the plant holds {sim.n} rollouts but x0 has {n}")
    if abs(sim.dt - model.dt) > 1e-12:
        raise ConfigError(f"the plant's control interval {sim.dt} differs from the model's dt {model.dt}")

    timing = model.timing
    spp, P, sub = timing.steps_per_planner, timing.planner_steps, sim.substeps
    C = P * spp
    K = C * sub

    augmentation = None
    if l1 is not None:
        from .control.l1_drac import L1DRAC

        augmentation = L1DRAC(model, l1, n, plant=sim)
    # A plant that can run a whole planner period in one call (the linear plant) does, unless
    # L1-DRAC has to see every control step.
    advance = getattr(sim, "advance", None) if augmentation is None else None

    # Recorded time-major (contiguous writes); exposed as (N, time, ...) views.
    X = np.empty((K + 1, n, 12))
    S = np.empty((P, n, 16))
    Acts = np.empty((P, n, 4))
    U_l1 = np.empty((C, n, 4)) if augmentation is not None else None
    X_err = np.empty((C, n, 12)) if augmentation is not None else None
    diverged = np.zeros(n, dtype=bool)
    diverged_step = np.full(n, -1, dtype=np.int64)
    check_buf, bounds = np.empty((spp * sub * n, 5)), _bounds_matrix(cfg)

    x = sim.reset(x0)
    X[0] = x
    if augmentation is not None:
        augmentation.reset(x)
    ticks = range(P)
    if progress:
        from tqdm.auto import tqdm

        ticks = tqdm(ticks, desc=f"rollout ({sim.name})", unit="tick", leave=False)
    # A diverging rollout may overflow before the check at the end of its planner period flags it
    # (explicitly, below): the floating-point warnings would only repeat that.
    with np.errstate(over="ignore", invalid="ignore"):
        try:
            for p in ticks:
                s = S[p]
                s[:, :12] = x
                s[:, 12:] = d
                a = np.asarray(act(s), dtype=float)
                if a.shape != (n, 4):
                    raise ValueError(f"the planner returned shape {a.shape}, expected ({n}, 4)")
                Acts[p] = a
                d = d + a
                c0 = p * spp
                if advance is not None:
                    x = advance(d, spp, out=X[1 + c0 * sub: 1 + (c0 + spp) * sub])[-1]
                else:
                    for c in range(c0, c0 + spp):
                        if augmentation is not None:
                            u_l1 = augmentation.input()
                            U_l1[c] = u_l1
                            U = d + u_l1
                        else:
                            U = d
                        states = sim.step(U, out=X[1 + c * sub: 1 + (c + 1) * sub])
                        x = states[-1]
                        if augmentation is not None:
                            augmentation.update(x, d, out=X_err[c])
                block = X[1 + p * spp * sub: 1 + (p + 1) * spp * sub]
                new = _out_of_bounds(block, cfg, bounds, out=check_buf) & ~diverged
                if new.any():
                    diverged_step[new] = 1 + p * spp * sub + _first_true(block, cfg)[new]
                    diverged |= new
                    # Put them back to their (finite) start so they cannot overflow; never recorded again.
                    x = sim.quarantine(new, x0)
                    d[new] = x0[new][:, [0, 1, 2, 8]]
                    if augmentation is not None:
                        augmentation.reset(x, new)
        finally:
            if hasattr(sim, "close"):
                sim.close()
    for i in np.flatnonzero(diverged):
        X[diverged_step[i]:, i] = np.nan
    tr = lambda v: None if v is None else v.transpose(1, 0, 2)  # noqa: E731
    return Trajectory(
        plant=sim.name, t=np.arange(K + 1) * (model.dt / sub), x=tr(X),
        t_planner=np.arange(P) * timing.planner_period, s=tr(S), a=tr(Acts),
        steps_per_planner=spp, substeps=sub, diverged=diverged, diverged_step=diverged_step,
        u_l1=tr(U_l1), predictor_error=tr(X_err), info=getattr(sim, "info", lambda: {})(),
    )


def _bounds_matrix(cfg: RolloutConfig) -> np.ndarray:
    """(12, 5): the checked columns of a state (position, roll, pitch), each over its bound."""
    W = np.zeros((12, 5))
    W[[0, 1, 2], [0, 1, 2]] = 1.0 / cfg.position_bound
    W[[6, 7], [3, 4]] = 1.0 / cfg.tilt_bound
    return W


def _out_of_bounds(block: np.ndarray, cfg: RolloutConfig, W: Optional[np.ndarray] = None,
                   out: Optional[np.ndarray] = None) -> np.ndarray:
    """(N,) rollouts with a non-finite or out-of-bounds state anywhere in a (T, N, 12) block.

    One product with W (12 x 5: each checked column over its bound, zeros elsewhere) and two
    whole-block reductions decide whether any state of any rollout is out of bounds: NaN and
    inf survive the product (NaN * 0 and inf * 0 are NaN) and propagate through max/min. Only then are
    the rollouts examined one by one. Every physics step is checked, and the result for a
    rollout never depends on the others.
    """
    W = _bounds_matrix(cfg) if W is None else W
    with np.errstate(invalid="ignore"):  # inf * 0 = NaN: still caught below
        scaled = np.matmul(block.reshape(-1, 12), W, out=out)
        inside = scaled.max() <= 1.0 and scaled.min() >= -1.0
    if inside:
        return np.zeros(block.shape[1], dtype=bool)
    return _bad(block, cfg).any(0)


def _bad(block: np.ndarray, cfg: RolloutConfig) -> np.ndarray:
    """(T, N) states that are non-finite or out of bounds."""
    bad = ~np.isfinite(block).all(-1)
    with np.errstate(invalid="ignore"):
        bad |= (np.abs(block[..., 0:3]) > cfg.position_bound).any(-1)
        bad |= (np.abs(block[..., 6:8]) > cfg.tilt_bound).any(-1)
    return bad


def _first_true(block: np.ndarray, cfg: RolloutConfig) -> np.ndarray:
    """(N,) index within the block of each rollout's first bad state."""
    return _bad(block, cfg).argmax(0)
