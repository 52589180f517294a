"""The closed loop: planner every planner period, reference held, plant every dt.

    every planner period:  a = pi(s), s = (x, d);   d <- d + a   (held, zero-order)
    every control step:    U = d (+ U_L1);  x <- plant.step(U)

One function serves every planner (expert or learned, any object with
``act(s) -> a`` or a torch module), both plants (``plant="linear" | "mujoco"``),
with or without uncertainty and L1-DRAC (or your own augmentation in its place,
:mod:`drsil_mj.control.augmentation`). Everything is batched over a leading
rollout axis. Rollout i's initial condition and epistemic realization depend only on
(seed, purpose, i); the Brownian increments of a batch on (seed, purpose, N)
(:mod:`drsil_mj.plant.noise`).

A plant made of lanes (the MuJoCo plant's row groups, :class:`~drsil_mj.plant.mujoco.MujocoLanes`)
runs one closed loop per lane, each on its own thread, when the planner declares
``rowwise`` (its action for a row depends on that row alone); the loops are the same code.
A failure or Ctrl-C in one loop stops the others and is raised by ``rollout``.

A rollout whose state turns non-finite or leaves ``RolloutConfig``'s bounds at any
physics step is flagged ``diverged`` (its records are NaN from then on: states, planner inputs and
outputs, U_L1 and the predictor error); it is never dropped, and every metric reports the diverged
rate. Where the planner itself returned a non-finite action, a :class:`PlannerOutputWarning` says so
(how many rollouts, the first tick), so that a planner's NaN is not taken for the plant's instability; an
augmentation's non-finite input, likewise, an :class:`AugmentationOutputWarning`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import warnings
from typing import Any, Callable, Optional

import numpy as np

from .config import Config, ConfigError, check_positive
from .model import UAVModel
from .plant.base import Plant, check_plant_options
from .plant.uncertainty import Uncertainty, UncertaintyConfig
from .planner.base import Planner, TorchPlanner, as_planner

__all__ = ["PlannerOutputWarning", "AugmentationOutputWarning", "RolloutConfig", "Trajectory", "rollout",
           "register_plant", "PLANTS", "bad_states"]


class PlannerOutputWarning(UserWarning):
    """The planner returned non-finite actions (NaN or inf): those rollouts diverge because of the planner."""


class AugmentationOutputWarning(UserWarning):
    """The augmentation (L1-DRAC's slot) returned non-finite inputs: those rollouts diverge because of it."""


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
    """(N, P, 16) planner inputs s = (x, d) at each tick (d before the tick's action); NaN from the first tick
    after divergence."""
    a: np.ndarray
    """(N, P, 4) planner outputs Delta d; NaN from the first tick after divergence."""
    steps_per_planner: int
    """Control steps per planner tick."""
    substeps: int
    """Physics steps per control step."""
    diverged: np.ndarray
    """(N,) True where the rollout was flagged diverged."""
    diverged_step: np.ndarray
    """(N,) first physics-step index at which it was out of bounds, -1 if never."""
    u_l1: Optional[np.ndarray] = None
    """(N, C, 4) L1-DRAC input (or your augmentation's, drsil_mj.control.augmentation) over each control step,
    if one ran; NaN from the first control step that starts at or after divergence."""
    predictor_error: Optional[np.ndarray] = None
    """(N, C, 12) L1-DRAC predictor error X_hat - X at the end of each control step, if L1-DRAC ran (your
    augmentation's update() returns, NaN where it returned None); NaN from the first that ends at or after
    divergence."""
    info: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Plant-specific extras (e.g. MuJoCo clipping counts)."""
    augmentation: Optional[str] = None
    """What filled the slot U_a: "L1-DRAC", your factory's name (module.qualname), or None without one."""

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

    check_plant_options("linear", options, ("block", "background"))
    return LinearPlant(model, n, uncertainty, seed=seed, purpose=purpose, **options)


register_plant("linear", _linear_factory)


# What the closed loop reads of a plant instance (the Plant protocol's members but its clock t), checked before
# any work.
_PLANT_MEMBERS = ("name", "n", "dt", "substeps", "reset", "step", "quarantine")


def _make_plant(plant: "str | Plant", model: UAVModel, n: int, uncertainty: Uncertainty, seed: int,
                purpose: str, options: dict[str, Any]) -> Plant:
    if isinstance(plant, str):
        if plant == "mujoco" and "mujoco" not in PLANTS:
            from .plant import mujoco as _  # noqa: F401  (registers itself)
        if plant not in PLANTS:
            raise ConfigError(f"plant must be one of {', '.join(sorted({*PLANTS, 'mujoco'}))}; got {plant!r}")
        return PLANTS[plant](model, n, uncertainty, seed=seed, purpose=purpose, **options)
    if options:
        raise ConfigError("plant options are only accepted with a plant name, not a Plant instance")
    missing = [m for m in _PLANT_MEMBERS if not hasattr(plant, m)]
    if isinstance(plant, type) or missing:
        what = (f"the class {plant.__name__}: pass an instance built for the N rollouts" if isinstance(plant, type)
                else f"a {type(plant).__name__}, which lacks {', '.join(missing)}")
        raise TypeError(f"plant must be a plant name ({', '.join(sorted({*PLANTS, 'mujoco'}))}) or an object of the "
                        f"Plant protocol (drsil_mj.plant.base.Plant: {', '.join(_PLANT_MEMBERS)}); got {what}")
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
    augmentation: Any = None,
    seed: int = 0,
    purpose: str = "evaluate",
    config: RolloutConfig | None = None,
    plant_options: Optional[dict[str, Any]] = None,
    progress: bool = False,
) -> Trajectory:
    """Run the closed loop for the model's horizon.

    Args:
      model: the nominal model (its timing sets dt, planner period and horizon).
      planner: ``act(s) -> a`` on numpy, or a torch module s -> a (run in eval mode, planner.base).
      x0: (N, 12) initial states. d0: (N, 4) initial references (default: x0's
        position and yaw, DESIGN.md).
      plant: "linear", "mujoco", or a Plant instance built for N rollouts (with its own uncertainty:
        ``uncertainty`` must then be None).
      uncertainty: an UncertaintyConfig (sampled from ``seed``), a realization, or
        None for none (the nominal deterministic system).
      l1: None, or an ``L1Config`` to augment the input with L1-DRAC (eq. 7).
      augmentation: None, or your own controller in L1-DRAC's place: a factory
        ``augmentation(model, n, plant)`` of an object with ``reset``, ``input`` and ``update``
        (:mod:`drsil_mj.control.augmentation`). At most one of ``l1`` and ``augmentation``.
      seed, purpose: where every random draw of the run comes from.
      config: divergence bounds.
      plant_options: extra keyword options for the named plant (e.g. MuJoCo's config).
      progress: show a progress bar over planner ticks.

    While the loop runs, numpy's BLAS is held to one thread, process-wide (:func:`_one_blas_thread`).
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
    if not isinstance(plant, str) and uncertainty is not None:
        raise ConfigError("uncertainty is given to a plant when it is made: a Plant instance carries its own, so "
                          "pass uncertainty=None with it (or pass the plant's name, e.g. plant='linear')")
    from .control.augmentation import build, name, resolve
    from .control.augmentation import rowwise as row_wise

    factory = resolve(l1, augmentation)
    planner_obj = as_planner(planner)
    act = planner_obj.act
    reset = getattr(planner_obj, "reset", None)
    if callable(reset):  # a stateful planner starts every rollout afresh (planner.base)
        reset(n)

    if uncertainty is None:
        realization = Uncertainty(aleatoric=False)
    elif isinstance(uncertainty, UncertaintyConfig):
        realization = uncertainty.sample(seed, n, purpose)
    elif isinstance(uncertainty, Uncertainty):
        realization = uncertainty
    else:
        raise TypeError("uncertainty must be an UncertaintyConfig, an Uncertainty or None, "
                        f"got {type(uncertainty).__name__}")
    sim = _make_plant(plant, model, n, realization, seed, purpose, dict(plant_options or {}))
    if sim.n != n:
        raise ValueError(f"the plant holds {sim.n} rollouts but x0 has {n}")
    if abs(sim.dt - model.dt) > 1e-12:
        raise ConfigError(f"the plant's control interval {sim.dt} differs from the model's dt {model.dt}")

    timing = model.timing
    spp, P, sub = timing.steps_per_planner, timing.planner_steps, sim.substeps
    C = P * spp
    K = C * sub

    # Recorded time-major (contiguous writes); exposed as (N, time, ...) views.
    rec = _Record(X=np.empty((K + 1, n, 12)), S=np.empty((P, n, 16)), A=np.empty((P, n, 4)),
                  U_l1=np.empty((C, n, 4)) if factory is not None else None,
                  X_err=np.empty((C, n, 12)) if factory is not None else None,
                  diverged=np.zeros(n, dtype=bool), diverged_step=np.full(n, -1, dtype=np.int64))
    # A plant of several lanes (row groups with their own simulations, MujocoLanes) runs one
    # closed loop per lane on its own thread when the planner (and the augmentation, if any) acts on
    # each row alone; otherwise the whole batch is one loop (the plant then steps its lanes in turn).
    lanes = getattr(sim, "lanes", None)
    rowwise = getattr(planner_obj, "rowwise", False) and (factory is None or row_wise(factory))
    if not (lanes and len(lanes) > 1 and rowwise):
        lanes = [(slice(0, n), sim)]
    augmentations = [None] * len(lanes)
    if factory is not None:
        augmentations = [build(factory, model, lane.n, lane) for _, lane in lanes]
    try:
        x = sim.reset(x0)
        rec.X[0] = x
        ticks = range(P)
        if progress:
            from .progress import progress_bar

            ticks = progress_bar(ticks, desc=f"rollout ({sim.name})", unit="tick", leave=False)
        loops = [_Loop(lane, act, augmentations[i], x[r], d[r], x0[r], rec.rows(r), cfg, timing)
                 for i, (r, lane) in enumerate(lanes)]
        # a torch module runs in eval mode (planner.base), its flags restored afterwards
        mode = planner_obj.evaluating() if isinstance(planner_obj, TorchPlanner) else contextlib.nullcontext()
        with _one_blas_thread(), mode:
            _run_loops(loops, ticks, stop=getattr(sim, "stop", None))
    finally:
        if hasattr(sim, "close"):
            sim.close()
    _warn_non_finite(rec.A, rec.diverged_step, spp * sub, timing.planner_period, "the planner returned non-finite "
                     "actions", PlannerOutputWarning)
    aug_name = None if factory is None else name(factory)
    if rec.U_l1 is not None:
        _warn_non_finite(rec.U_l1, rec.diverged_step, sub, model.dt,
                         f"the augmentation ({aug_name}) returned non-finite inputs", AugmentationOutputWarning)
    _blank_after_divergence(rec, spp, sub)
    tr = lambda v: None if v is None else v.transpose(1, 0, 2)  # noqa: E731
    return Trajectory(
        plant=sim.name, t=np.arange(K + 1) * (model.dt / sub), x=tr(rec.X),
        t_planner=np.arange(P) * timing.planner_period, s=tr(rec.S), a=tr(rec.A),
        steps_per_planner=spp, substeps=sub, diverged=rec.diverged, diverged_step=rec.diverged_step,
        u_l1=tr(rec.U_l1), predictor_error=tr(rec.X_err), info=getattr(sim, "info", lambda: {})(),
        augmentation=aug_name,
    )


def _blank_after_divergence(rec: "_Record", spp: int, sub: int) -> None:
    """NaN in every record of a diverged rollout from what its first out-of-bounds state k reached on.

    The states from physics step k; the planner's inputs and outputs from the first tick that reads a state at or
    after k; U_L1 from the first control step that starts there, the predictor error from the first that ends
    there. Whatever comes later was computed on the parked rollout (x0, d0), never on a real one.
    """
    for i in np.flatnonzero(rec.diverged):
        k = int(rec.diverged_step[i])
        rec.X[k:, i] = np.nan
        tick = -(-k // (spp * sub))  # the first tick p with p * spp * sub >= k
        rec.S[tick:, i] = np.nan
        rec.A[tick:, i] = np.nan
        if rec.U_l1 is not None:
            c = -(-k // sub)  # the first control step c with c * sub >= k
            rec.U_l1[c:, i] = np.nan
            rec.X_err[c - 1:, i] = np.nan  # X_err[c] compares the state at (c + 1) * sub


def _one_blas_thread() -> Any:
    """numpy's BLAS on one thread while the loop runs (threadpoolctl; process-wide, restored on exit).

    The loop's products are small (N x 12 by 12 x 12, N ~ 1000): OpenBLAS's own threads gain nothing on
    them, and they spin against the threads that run beside the loop (the linear plant's background
    thread, the lanes). On the 2-core development machine the full linear rollout took 1.56x as long with
    OpenBLAS's default 2 threads (benchmarks/bench_linear_rollout.py times both), with the same bits.
    torch's intra-op threads (``torch.set_num_threads``) are not touched.
    """
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def _warn_non_finite(values: np.ndarray, diverged_step: np.ndarray, steps: int, period: float, what: str,
                     category: type[Warning]) -> None:
    """A warning of ``category`` if an entry of ``values`` (planner actions (ticks, N, 4) or augmentation inputs
    (control steps, N, 4)), each computed from the state at physics step ``entry * steps`` and applied from the
    next, is not finite while its rollout had not yet diverged. After the flag a rollout's reference keeps
    integrating the actions unchecked (its state is parked at x0), so a planner that reads it may overflow
    there, and an input computed from a state already out of bounds may too: the plant had diverged first."""
    with np.errstate(over="ignore", invalid="ignore"):  # the common case in one pass: a finite sum, all finite
        if np.isfinite(np.add.reduce(values, axis=None)):
            return
    bad = ~np.isfinite(values).all(axis=2)
    start = 1 + np.arange(values.shape[0])[:, None] * steps  # each entry's first physics step
    bad &= (diverged_step[None, :] < 0) | (diverged_step[None, :] >= start)
    if bad.any():
        k, row = np.unravel_index(int(np.argmax(bad)), bad.shape)  # the first bad entry, its first rollout
        warnings.warn(f"{what} in {int(bad.any(axis=0).sum())} of {bad.shape[1]} rollouts (first at "
                      f"t = {k * period:.4g} s, rollout {row}); they are flagged diverged because of it", category,
                      stacklevel=3)


@dataclasses.dataclass
class _Record:
    """The closed loop's time-major records (all rollouts, or one lane's rows of them)."""

    X: np.ndarray
    S: np.ndarray
    A: np.ndarray
    U_l1: Optional[np.ndarray]
    X_err: Optional[np.ndarray]
    diverged: np.ndarray
    diverged_step: np.ndarray

    def rows(self, r: slice) -> "_Record":
        """Views of rollouts ``r``: what a lane writes."""
        pick = lambda v: None if v is None else v[:, r]  # noqa: E731
        return _Record(X=self.X[:, r], S=self.S[:, r], A=self.A[:, r], U_l1=pick(self.U_l1),
                       X_err=pick(self.X_err), diverged=self.diverged[r], diverged_step=self.diverged_step[r])


class _Loop:
    """The closed loop of one plant (or one lane of it) over its rows, one planner period per call."""

    def __init__(self, sim: Plant, act: Callable[[np.ndarray], Any], augmentation: Any, x: np.ndarray,
                 d: np.ndarray, x0: np.ndarray, rec: _Record, cfg: RolloutConfig, timing: Any) -> None:
        self.sim, self.act, self.aug, self.rec, self.cfg = sim, act, augmentation, rec, cfg
        self.x, self.d, self.x0 = x, d.copy(), x0
        self.n = x.shape[0]
        self.spp, self.sub = timing.steps_per_planner, sim.substeps
        # A plant that can run a whole planner period in one call (the linear plant) does, unless
        # L1-DRAC has to see every control step.
        self.advance = getattr(sim, "advance", None) if augmentation is None else None
        self.out_of_bounds = _BoundsCheck(cfg, self.n)
        if augmentation is not None:
            augmentation.reset(x)

    def tick(self, p: int) -> None:
        """Planner tick p and the planner period that follows it."""
        rec, n, spp, sub, aug = self.rec, self.n, self.spp, self.sub, self.aug
        s = rec.S[p]
        s[:, :12] = self.x
        s[:, 12:] = self.d
        a = np.asarray(self.act(s.copy()), dtype=float)  # its own copy: an in-place change cannot reach the record
        if a.shape != (n, 4):
            raise ValueError(f"the planner returned shape {a.shape}, expected ({n}, 4)")
        rec.A[p] = a
        d = self.d = self.d + a
        c0 = p * spp
        block = rec.X[1 + c0 * sub: 1 + (c0 + spp) * sub]  # the states of this planner period
        if self.advance is not None:
            x = _into(self.advance(d, spp, out=block), block, "advance")[-1]
        else:
            for c in range(c0, c0 + spp):
                if aug is not None:
                    u_l1 = aug.input()
                    rec.U_l1[c] = u_l1
                    U = d + u_l1
                else:
                    U = d
                out = rec.X[1 + c * sub: 1 + (c + 1) * sub]
                x = _into(self.sim.step(U, out=out), out, "step")[-1]
                if aug is not None:
                    aug.update(x, d, out=rec.X_err[c])
        new = self.out_of_bounds(block) & ~rec.diverged
        if new.any():
            rec.diverged_step[new] = 1 + c0 * sub + _first_true(block, self.cfg)[new]
            rec.diverged |= new
            # Put them back to their (finite) start so they cannot overflow; never recorded again.
            x = self.sim.quarantine(new, self.x0)
            d[new] = self.x0[new][:, [0, 1, 2, 8]]
            if aug is not None:
                aug.reset(x, new)
        self.x = x

    def run(self, ticks: Any, stopped: Optional[threading.Event] = None) -> None:
        # A diverging rollout may overflow before the check at the end of its planner period flags it
        # (explicitly, above): the floating-point warnings would only repeat that.
        with np.errstate(over="ignore", invalid="ignore"):
            for p in ticks:
                if stopped is not None and stopped.is_set():
                    return
                self.tick(p)


def _into(states: Any, out: np.ndarray, method: str) -> np.ndarray:
    """The plant's returned (T, n, 12) states, in the record ``out``: a plant that returns a new array rather
    than writing into ``out`` (the Plant protocol allows either) is copied in, so the record never holds
    the uninitialized memory it was allocated with. The shipped plants return ``out`` itself."""
    if states is out:
        return out
    states = np.asarray(states, dtype=float)
    if states.shape != out.shape:
        raise ValueError(f"the plant's {method}() returned states of shape {states.shape}, expected {out.shape} "
                         "(physics substeps, rollouts, 12)")
    out[...] = states  # (a view of out itself copies onto itself: numpy handles the overlap)
    return out


def _run_loops(loops: list[_Loop], ticks: Any, stop: Optional[Callable[[], None]] = None) -> None:
    """Run the loops: the first on this thread (with ``ticks``, e.g. a progress bar), the others each on its own.

    A failure (or Ctrl-C) in any loop stops the others at their next planner tick (``stop`` releases
    a lane waiting on the others) and is raised here once all have returned.
    """
    if len(loops) == 1:
        loops[0].run(ticks)
        return
    stopped, errors = threading.Event(), []

    def halt() -> None:
        stopped.set()
        if stop is not None:
            stop()

    def work(loop: _Loop) -> None:
        try:
            loop.run(range(len(ticks)), stopped)
        except BaseException as e:  # raised on the calling thread below
            if not stopped.is_set():
                errors.append(e)
            halt()

    threads = [threading.Thread(target=work, args=(loop,), name=f"rollout-lane-{i + 1}", daemon=True)
               for i, loop in enumerate(loops[1:])]
    for t in threads:
        t.start()
    try:
        loops[0].run(ticks, stopped)
    except BaseException as e:
        if stopped.is_set() and errors:  # released because another lane failed: report that one
            raise errors[0] from e
        halt()
        raise
    finally:
        for t in threads:
            t.join()
    if errors:
        raise errors[0]


class _BoundsCheck:
    """Whether any state of a (T, n, 12) block is non-finite or out of bounds: two reductions and two compares.

    The block's elementwise maximum and minimum over time (``np.maximum.reduce`` on the (T, n * 12) view:
    contiguous rows, vectorized; NaN propagates through both) are compared with the bounds tiled over
    the rollouts, +-inf on the unchecked columns, so a NaN or an infinity anywhere fails the comparison
    too. Only then are the rollouts examined one by one (:func:`bad_states`). The comparisons are
    strict, like :func:`bad_states` itself: a state on a bound is inside. This replaced a product with a
    12 x 5 matrix of the checked columns over their bounds (benchmarks/README.md): 2.3x faster here, and
    exact at the bound, where x / b could round to 1. Every physics step is checked, and the result for
    a rollout never depends on the others.
    """

    def __init__(self, cfg: RolloutConfig, n: int) -> None:
        self.cfg = cfg
        limit = np.full(12, np.inf)
        limit[0:3] = cfg.position_bound
        limit[6:8] = cfg.tilt_bound
        self._upper = np.tile(limit, n)
        self._lower = -self._upper
        self._hi, self._lo = np.empty(12 * n), np.empty(12 * n)
        self._ok = np.empty(12 * n, dtype=bool)

    def __call__(self, block: np.ndarray) -> np.ndarray:
        """(n,) rollouts with a bad state anywhere in the block."""
        flat = block.reshape(block.shape[0], -1)  # a view, also of a lane's rows (whole rows of 12)
        hi = np.maximum.reduce(flat, axis=0, out=self._hi)
        lo = np.minimum.reduce(flat, axis=0, out=self._lo)
        inside = np.less(hi, self._upper, out=self._ok).all() and np.greater(lo, self._lower, out=self._ok).all()
        if inside:
            return np.zeros(block.shape[1], dtype=bool)
        return bad_states(block, self.cfg).any(0)


def bad_states(block: np.ndarray, cfg: RolloutConfig) -> np.ndarray:
    """(T, N) states of a (T, N, 12) block that are non-finite or out of cfg's bounds: what flags a divergence."""
    bad = ~np.isfinite(block).all(-1)
    with np.errstate(invalid="ignore"):
        bad |= (np.abs(block[..., 0:3]) > cfg.position_bound).any(-1)
        bad |= (np.abs(block[..., 6:8]) > cfg.tilt_bound).any(-1)
    return bad


def _first_true(block: np.ndarray, cfg: RolloutConfig) -> np.ndarray:
    """(N,) index within the block of each rollout's first bad state."""
    return bad_states(block, cfg).argmax(0)
