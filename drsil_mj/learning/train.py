"""Training an imitation policy: BC, TaSIL, DR-TaSIL, DRS-TaSIL (paper, Sections II-B and III).

| method        | loss                                                           | paper     |
|---------------|----------------------------------------------------------------|-----------|
| ``bc``        | TaSIL of order p = 0                                           | Sec. II-A |
| ``tasil``     | TaSIL of order p (default 1)                                   | eq. (3)   |
| ``dr-tasil``  | TaSIL at the worst-case states of the W2 balls of radius rho_L | eq. (10)  |
| ``drs-tasil`` | DR-TaSIL + lambda * the Wasserstein-CVaR safety penalty        | eq. (15)  |

One function, :func:`train`, reads top to bottom: validate everything, build the
data, rho_L, the policy and the optimizer, then loop over full-batch iterations
(inner maximization, loss, step, dual update, log), then write the run directory:

    RUN_DIR/policy.pt    the policy's state_dict (weights and input normalization), ``torch.load(weights_only=True)``
    RUN_DIR/config.json  the full configuration (train, model, task, demonstrations, seed, rho_L and how it was obtained)
    RUN_DIR/log.csv      one row per iteration: each loss term, achieved transport, gamma, constraint margins

rho_L = rho + rho_a. rho (the L1-DRAC bound, a W2 distance) is a config value until
the L1-DRAC layer supplies an estimate; rho_a is a config value or, when left unset,
the Monte Carlo estimate of Proposition 1 (:mod:`drsil_mj.learning.rho`) under the
*expert* before training (the learned policy does not exist yet; the paper's co-design
loop is left open), over the position components by default (the constraints are on
positions; see ``rho_a_components``). After training the same estimate under the
trained policy is recorded in ``config.json`` for comparison.

Defaults not fixed by the paper or DESIGN.md (aggregation smooth-max with temperature
3e-3 for bc / tasil / dr-tasil and mean for drs-tasil, a zero-initialized output layer;
rho = 0 unless calibrated, rho_a over the position, lambda = 0.6) are justified with
measurements in the README ("Learning") and by ``benchmarks/sweep_imitation.py`` and
``benchmarks/sweep_safety.py``.

Every random draw comes from the run's seed: the initial weights from
``seeding.torch_generator(seed, "train")``, the rho_a Monte Carlo from the seed's
"calibrate" streams; the inner maximization is deterministic.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import platform
import warnings
from numbers import Integral
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np
import torch

from ..config import (Config, ConfigError, check_bool, check_choice, check_int, check_nonnegative,
                      check_positive, check_range)
from ..demos import Demonstrations
from ..initial_conditions import DEMO_LAW, InitialConditionConfig
from ..io import atomic_path, write_json, write_text
from ..model import UAVModel
from ..planner.expert import ExpertPlanner
from ..planner.policy import MLPPolicy, PolicyConfig
from ..plant.uav import STATE_GROUPS
from ..seeding import check_seed, torch_generator
from ..task import TaskConfig
from .dr_tasil import (ASCENT_OBJECTIVES, GAMMA_BOUNDS, GAMMA_MODES, PERTURB, WassersteinAdversary,
                       dr_tasil_loss)
from .expert_data import ExpertData
from .methods import METHODS, ROBUST_METHODS
from .rho import COMPONENTS, estimate_rho_a
from .safety import PENALTIES, SafetyConstraints, safe_loss, safety_penalty
from .tasil import AGGREGATIONS, CompiledPolicy, tasil_loss

__all__ = ["METHODS", "RUN_FORMAT", "TightenedSetWarning", "TrainConfig", "TrainingDiverged", "TrainResult",
           "resolve_device", "resolve_rho", "train"]

RUN_FORMAT = "drsil-mj/train-run/v1"
SCHEDULES = ("cosine", "constant")


@dataclasses.dataclass(frozen=True)
class TrainConfig(Config):
    """Everything that defines a training run (the seed and device are given to :func:`train`)."""

    method: str = "tasil"
    """One of bc, tasil, dr-tasil, drs-tasil."""
    p: Optional[int] = None
    """TaSIL order in {0, 1, 2}; unset: 0 for bc, 1 otherwise (paper); bc allows only 0."""
    aggregation: Optional[str] = None
    """Over time: mean, max (eq. 3) or smooth-max (log-sum-exp, an upper bound of eq. 3's max); unset: mean
    for drs-tasil, smooth-max otherwise (see ``aggregation_used``)."""
    temperature: float = 3e-3
    """Smooth-max temperature tau (> 0), in the units of each term (m per planner step for the values)."""
    iterations: int = 1000
    """Full-batch optimizer steps (>= 1); paper: 1000."""
    lr: float = 1e-3
    """AdamW learning rate (> 0)."""
    weight_decay: float = 1e-2
    """AdamW decoupled weight decay (>= 0)."""
    schedule: str = "cosine"
    """Learning-rate schedule: cosine (decay to 0 over the iterations) or constant."""
    policy: PolicyConfig = PolicyConfig()
    """Network architecture, normalization and dtype."""
    rho: float = 0.0
    """rho (m, >= 0): W2 bound between the L1-augmented true system and the nominal stochastic one (0 until
    the L1-DRAC layer estimates it)."""
    rho_a: Optional[float] = None
    """rho_a (m, >= 0) of Proposition 1; unset: estimated by Monte Carlo under the expert before training."""
    rho_a_components: str = "position"
    """State entries of the rho_a estimate: position (p) or state (all of x)."""
    rho_a_initial: int = 16
    """Initial conditions of the rho_a Monte Carlo (>= 1)."""
    rho_a_noise: int = 16
    """Noise realizations per initial condition of the rho_a Monte Carlo (>= 1)."""
    delta_s: float = 0.1
    """Risk level delta_s of the chance constraints, in (0, 1)."""
    safety_weight: float = 0.6
    """lambda (>= 0) of eq. (15); drs-tasil only (the paper's "lambda = 5" is L1-DRAC's lambda_s). 0.6 is the
    smallest value of the README's lambda x seed grid with no violation on any seed (calibrated rho_L)."""
    penalty: str = "relu"
    """Penalty of the tightened constraints: relu (paper), elu or softplus."""
    penalty_sharpness: float = 100.0
    """kappa (1/m, > 0) of the elu / softplus penalties f(kappa Z) / kappa."""
    safety_horizon: int = 1
    """Planner steps of the nominal predictions penalized (>= 1); paper: 1."""
    ascent_steps: int = 5
    """Gradient-ascent steps of the inner maximization (>= 1); dr-tasil and drs-tasil."""
    ascent_step_size: float = 1.0
    """Ascent step as a fraction of 1 / (2 gamma), in (0, 1]."""
    gamma: float = 1.0
    """Initial Lagrange multiplier gamma of the transport constraint, in [1e-6, 1e9] (the range the dual update
    keeps it in)."""
    dual_rate: float = 0.5
    """Dual update rate in [0, 1] of log gamma towards transport = rho_L (0: gamma fixed)."""
    gamma_mode: str = "per-state"
    """per-state (one gamma per expert state: each state's own ball of eq. 10) or shared (one gamma for all states)."""
    perturb: str = "state"
    """What the adversary perturbs: state (x, DESIGN.md), all (x and d), or position (p: rho_L's coordinates)."""
    ascent_objective: str = "loss"
    """What the ascent maximizes: loss (the per-state TaSIL loss, DESIGN.md) or value (its order-0 term)."""
    compile: bool = False
    """Run the policy's vmap(jacrev) Jacobians and the adversary's ascent steps as ``torch.compile`` graphs: a
    DR-TaSIL iteration in less than half the time, after a one-off compilation (seconds with torch's on-disk
    cache, tens of seconds without). Needs a C++ compiler on CPU; p = 0 and 1 only. Results equal eager up to
    float rounding."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_choice(o, "method", self.method, METHODS)
        if self.p is not None and (isinstance(self.p, bool) or not isinstance(self.p, Integral)
                                   or self.p not in (0, 1, 2)):
            raise ConfigError(f"{o}.p must be one of 0, 1, 2 (an integer, or unset); got {self.p!r}")
        if self.method == "bc" and self.p not in (None, 0):
            raise ConfigError(f"{o}.p = {self.p} with method 'bc': BC is TaSIL of order 0; use method 'tasil'")
        if self.aggregation is not None:
            check_choice(o, "aggregation", self.aggregation, AGGREGATIONS)
        check_positive(o, "temperature", self.temperature)
        check_int(o, "iterations", self.iterations)
        check_positive(o, "lr", self.lr)
        check_nonnegative(o, "weight_decay", self.weight_decay)
        check_choice(o, "schedule", self.schedule, SCHEDULES)
        if not isinstance(self.policy, PolicyConfig):
            raise ConfigError(f"{o}.policy must be a PolicyConfig (a table of its fields)")
        check_nonnegative(o, "rho", self.rho)
        if self.rho_a is not None:
            check_nonnegative(o, "rho_a", self.rho_a)
        check_choice(o, "rho_a_components", self.rho_a_components, COMPONENTS)
        check_int(o, "rho_a_initial", self.rho_a_initial)
        check_int(o, "rho_a_noise", self.rho_a_noise)
        check_range(o, "delta_s", self.delta_s, 0.0, 1.0, lo_open=True, hi_open=True)
        check_nonnegative(o, "safety_weight (lambda)", self.safety_weight)
        check_choice(o, "penalty", self.penalty, PENALTIES)
        check_positive(o, "penalty_sharpness", self.penalty_sharpness)
        check_int(o, "safety_horizon", self.safety_horizon)
        check_int(o, "ascent_steps", self.ascent_steps)
        check_range(o, "ascent_step_size", self.ascent_step_size, 0.0, 1.0, lo_open=True)
        check_range(o, "gamma", self.gamma, *GAMMA_BOUNDS)
        check_range(o, "dual_rate", self.dual_rate, 0.0, 1.0)
        check_choice(o, "gamma_mode", self.gamma_mode, GAMMA_MODES)
        check_choice(o, "perturb", self.perturb, PERTURB)
        check_choice(o, "ascent_objective", self.ascent_objective, ASCENT_OBJECTIVES)
        check_bool(o, "compile", self.compile)
        if self.compile and self.order == 2:
            raise ConfigError(f"{o}.compile = true supports p = 0 and 1 only: torch.compile fails on the Hessian "
                              "(jacfwd of jacrev) of p = 2; set compile = false for p = 2")

    @property
    def aggregation_used(self) -> str:
        """The aggregation over time actually used.

        Unset, drs-tasil aggregates by the mean and the other methods by the smooth max. A max over time
        (eq. 3) charges only the worst sample, so a deviation that the safety term asks for near the unsafe
        corner is free everywhere else up to the same level: trained that way the policy shrinks the whole
        circle. With the mean every sample pays for its own deviation and the trade-off stays local (README,
        "Learning"). For TaSIL at the DESIGN optimizer (AdamW, lr 1e-3, 1000 iterations) the smooth max fits
        best (mean imitation gap 1.1 cm vs 7 cm for the mean).
        """
        if self.aggregation is not None:
            return self.aggregation
        return "mean" if self.method == "drs-tasil" else "smooth-max"

    @property
    def order(self) -> int:
        """The TaSIL order p actually used."""
        return int(self.p) if self.p is not None else (0 if self.method == "bc" else 1)

    @property
    def robust(self) -> bool:
        """Whether the loss is the distributionally robust one (eq. 10)."""
        return self.method in ROBUST_METHODS

    @property
    def safe(self) -> bool:
        """Whether the safety penalty (eq. 15) enters the loss."""
        return self.method == "drs-tasil"


class TightenedSetWarning(UserWarning):
    """DRS-TaSIL's tightened safe set (eq. 14) excludes every expert one-step prediction."""


@dataclasses.dataclass
class TrainResult:
    """What a training run produced."""

    policy: MLPPolicy
    """The trained policy (in eval mode, on the training device)."""
    config: TrainConfig
    log: list[dict[str, float]]
    """One row per iteration (the CSV's columns)."""
    rho: dict[str, Any]
    """rho, rho_a, rho_L and where rho_a came from; ``expert_inside_tightened_set``: the fraction of expert
    states whose own one-step prediction meets the tightened constraints (0 warns, TightenedSetWarning)."""
    run_dir: Optional[Path] = None
    _context: Optional[dict[str, Any]] = dataclasses.field(default=None, repr=False, compare=False)
    """What train() ran with (seed, device, model, task, demonstrations and their law), for :meth:`save`."""

    def save(self, out: "str | os.PathLike[str]") -> Path:
        """Write the run directory (policy.pt, log.csv, config.json) exactly as ``train(..., out=out)`` does, e.g.
        for a run trained in memory: ``drsil-mj evaluate --policy OUT`` and ``load_policy(OUT)`` then read it.
        Like train(), it first estimates rho_a under the trained policy (recorded in config.json) if not yet
        done."""
        ctx = self._context
        if ctx is None:
            raise ValueError("this TrainResult was not made by train(), which records what a run directory needs")
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise ConfigError(f"the run directory {out} exists and is not a directory")
        if "rho_a_trained_policy" not in self.rho:
            cfg = self.config
            trained = estimate_rho_a(ctx["model"], self.policy, task=ctx["task"], law=ctx["law"],
                                     n_initial=cfg.rho_a_initial, n_noise=cfg.rho_a_noise, seed=ctx["seed"],
                                     components=cfg.rho_a_components)
            self.rho["rho_a_trained_policy"] = trained.to_dict()
        self.run_dir = write_run(out, self, seed=ctx["seed"], device=ctx["device"], model=ctx["model"],
                                 task=ctx["task"], demos=ctx["demos"], demos_source=ctx["demos_source"])
        return self.run_dir


def resolve_device(device: "str | torch.device") -> torch.device:
    """A torch device; "cuda" where CUDA is unavailable is a clear error."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ConfigError(f"device must be cpu or cuda, got {device!r}") from e
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device must be cpu or cuda, got {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' was asked for but CUDA is not available on this machine; use --device cpu")
    return dev


def demonstrations_law(generating: Any) -> InitialConditionConfig:
    """The law the demonstrations' initial conditions were drawn from, where rho_a is estimated: from their
    generating config (``Demonstrations.config``, or a run's ``config.json`` ``demos.generating_config``);
    the default demonstration law where it is not recorded."""
    demos = generating.get("demos") if isinstance(generating, dict) else None
    initial = demos.get("initial") if isinstance(demos, dict) else None
    return InitialConditionConfig.from_dict(initial) if isinstance(initial, dict) else DEMO_LAW


def resolve_rho(config: TrainConfig, model: UAVModel, task: TaskConfig, expert: ExpertPlanner,
                seed: int, law: InitialConditionConfig = DEMO_LAW) -> dict[str, Any]:
    """rho_L = rho + rho_a, with rho_a from the config or estimated under the expert, from initial
    conditions of ``law`` (default: the default demonstration law)."""
    out: dict[str, Any] = {"rho": config.rho}
    if config.rho_a is not None:
        out.update(rho_a=config.rho_a, rho_a_source="config")
    else:
        est = estimate_rho_a(model, expert, task=task, law=law, n_initial=config.rho_a_initial,
                             n_noise=config.rho_a_noise, seed=seed, components=config.rho_a_components)
        if not math.isfinite(est.value):
            raise ConfigError(f"the rho_a Monte Carlo under the expert diverged ({est.n_diverged} rollouts); "
                              "set train.rho_a explicitly")
        out.update(rho_a=est.value, rho_a_source="Monte Carlo under the expert", rho_a_estimate=est.to_dict())
    out["rho_L"] = out["rho"] + out["rho_a"]
    return out


RHO_A_COMPONENTS_FOR = {group: name for group, index in STATE_GROUPS.items() for name, sl in COMPONENTS.items()
                        if tuple(range(12)[sl]) == index}
"""The rho_a components (``COMPONENTS``) on the same state entries as a rho on each group of ``STATE_GROUPS``
(``RhoConfig.coordinates``): position -> position, full -> state."""


def check_rho_coordinates(field: str, coordinates: str, rho_a_components: str) -> None:
    """A rho to be added to rho_a (rho_L = rho + rho_a, the triangle inequality) must be a W2 distance on the
    same coordinates: ``field`` = ``coordinates`` ('position' or 'full') against ``train.rho_a_components``."""
    if coordinates not in RHO_A_COMPONENTS_FOR:
        raise ConfigError(f"{field} must be one of {', '.join(map(repr, RHO_A_COMPONENTS_FOR))} where rho is added "
                          f"to rho_a (rho_L = rho + rho_a, which is defined on those), got {coordinates!r}")
    components = RHO_A_COMPONENTS_FOR[coordinates]
    if rho_a_components != components:
        raise ConfigError(f"{field} = {coordinates!r} needs train.rho_a_components = {components!r} "
                          f"(rho_L = rho + rho_a adds the two), got {rho_a_components!r}")


def _check_model_matches(demos: Demonstrations, model: UAVModel) -> None:
    """The demonstrations must come from the model the safety term and rho_a use."""
    gen = demos.config or {}
    if "uav" in gen and gen["uav"] != model.uav.to_dict():
        raise ConfigError("the demonstrations were generated with a different UAV configuration than the one "
                          "given for training (compare their config's 'uav' with the settings' [uav])")
    timing = gen.get("timing", {})
    for key in ("dt", "planner_period"):
        if key in timing and abs(timing[key] - getattr(model.timing, key)) > 1e-12:
            raise ConfigError(f"the demonstrations' timing.{key} = {timing[key]} differs from the training "
                              f"model's {getattr(model.timing, key)}")


def train(
    config: TrainConfig,
    demos: Demonstrations,
    *,
    seed: int = 0,
    out: "str | os.PathLike[str] | None" = None,
    device: "str | torch.device" = "cpu",
    model: Optional[UAVModel] = None,
    task: Optional[TaskConfig] = None,
    expert: Optional[ExpertPlanner] = None,
    demos_source: str = "in-memory",
    progress: bool = True,
) -> TrainResult:
    """Train ``config.method`` on ``demos``; write the run directory to ``out`` if given."""
    # --- 0. everything is checked before any work -----------------------------------------
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}")
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"demos must be a Demonstrations (drsil_mj.demos.generate_demonstrations(DemoConfig(...)) "
                        f"or Demonstrations.load(path)), got {type(demos).__name__}")
    check_seed(seed)
    dev = resolve_device(device)
    model = model if model is not None else UAVModel()
    task = task if task is not None else TaskConfig()
    expert = expert if expert is not None else ExpertPlanner(task, planner_period=model.timing.planner_period)
    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise ConfigError(f"the run directory {out} exists and is not a directory")
    _check_model_matches(demos, model)
    if config.compile:
        _check_compiler(dev)
    p = config.order
    dtype = config.policy.torch_dtype
    data = ExpertData.from_demonstrations(demos, p, dtype=dtype, device=dev)
    law = demonstrations_law(demos.config)  # rho_a over the states the policy learns from
    rho = resolve_rho(config, model, task, expert, int(seed), law)
    rho_L = rho["rho_L"]

    # --- 1. policy (normalized by the demonstrations), optimizer, schedule --------------------
    policy = MLPPolicy.from_demonstrations(config.policy, demos.s, torch_generator(int(seed), "train")).to(dev)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    if config.schedule == "cosine":
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=config.iterations)
    else:
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda _: 1.0)

    # --- 2. the loss pieces: the W2 adversary (eq. 10) and the tightened constraints (eq. 14) ---
    adversary = None
    if config.robust:
        adversary = WassersteinAdversary(data, p, rho_L, steps=config.ascent_steps,
                                         step_size=config.ascent_step_size, gamma=config.gamma,
                                         dual_rate=config.dual_rate, gamma_mode=config.gamma_mode,
                                         perturb=config.perturb, objective=config.ascent_objective)
    constraints = SafetyConstraints.build(model, task, rho_L, config.delta_s, dtype=dtype, device=dev)
    rho["expert_inside_tightened_set"] = inside = constraints.expert_inside_fraction(data.s, data.a)
    if config.safe and inside == 0.0:
        warnings.warn(TightenedSetWarning(
            f"rho_L = {rho_L:.4g} tightens each safety constraint by {float(constraints.margin.max()):.3g} "
            f"(||c|| rho_L / sqrt(delta_s / n_c), delta_s = {config.delta_s:g}): none of the expert's own one-step "
            f"predictions lies inside the tightened set, so the safety term pushes the policy away from every "
            f"demonstration; lower rho_L or raise delta_s"), stacklevel=2)

    # the losses differentiate ``net``: the policy itself, or the policy with compiled derivatives
    net = CompiledPolicy(policy) if config.compile else policy

    # --- 3. full-batch iterations ---------------------------------------------------------------
    safety_kw = dict(penalty=config.penalty, sharpness=config.penalty_sharpness, horizon=config.safety_horizon)
    with _flush_denormals():
        log: list[dict[str, float]] = []
        iterations = range(1, config.iterations + 1)
        bar = None
        if progress:
            from ..progress import progress_bar

            iterations = bar = progress_bar(iterations, desc=f"train {config.method}", unit="it", leave=False)
        for it in iterations:
            lr = optimizer.param_groups[0]["lr"]
            # imitation loss: TaSIL at the expert states (eq. 3), or at the worst case of the W2 balls (eq. 10)
            if adversary is not None:
                terms = dr_tasil_loss(net, data, adversary, config.aggregation_used, config.temperature)
            else:
                terms = tasil_loss(net, data, p, config.aggregation_used, config.temperature)
            # safety: tightened one-step predictions from the expert states (eq. 14); in the loss for drs-tasil
            # (eq. 15), otherwise only measured for the log
            if config.safe:
                safety = safety_penalty(policy, data.s, constraints, **safety_kw)
                loss = safe_loss(terms.total, safety, config.safety_weight)
            else:
                with torch.no_grad():
                    safety = safety_penalty(policy, data.s, constraints, **safety_kw)
                loss = terms.total
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            if adversary is not None:
                adversary.update_dual(terms.ascent)

            row = {"iteration": it, "lr": lr, "loss": float(loss.detach())}
            for j, v in enumerate(terms.per_order.detach().tolist()):
                row[f"order_{j}"] = v
            row["safety_penalty"] = float(safety.penalty.detach())
            if adversary is not None:
                row["transport"] = float(terms.ascent.transport)
                row["inner_gain"] = float(terms.ascent.inner_end - terms.ascent.inner_start)
                row["gamma_median"] = float(adversary.gamma.median())
            row["margin_max"] = safety.worst_margin
            row["violation_fraction"] = safety.violation_fraction
            log.append(row)
            if not math.isfinite(row["loss"]):
                raise TrainingDiverged(it, log, config)
            if bar is not None and (it % 10 == 0 or it == config.iterations):
                bar.set_postfix({k: f"{v:.3g}" for k, v in row.items() if k not in ("iteration", "lr")}, refresh=False)
    policy.eval()

    # --- 4. the run directory ---------------------------------------------------------------------
    result = TrainResult(policy=policy, config=config, log=log, rho=rho,
                         _context=dict(seed=int(seed), device=str(dev), model=model, task=task, law=law, demos=demos,
                                       demos_source=demos_source))
    if out is not None:
        result.save(out)
    return result


def _check_compiler(dev: torch.device) -> None:
    """``compile = true`` on CPU needs the C++ compiler that torch.compile's inductor builds its kernels with."""
    if dev.type != "cpu":
        return
    from torch._inductor.cpp_builder import get_cpp_compiler

    try:
        get_cpp_compiler()
    except Exception as e:  # inductor raises its own error types when no compiler is found
        raise ConfigError(f"train.compile = true needs a C++ compiler for torch.compile on CPU ({e}); install "
                          "one (e.g. g++, or set CXX) or set train.compile = false") from e


class TrainingDiverged(FloatingPointError, ValueError):
    """The loss turned non-finite: what the last iterations logged and what to change (a ValueError, so that the
    command line says it in one line)."""

    def __init__(self, iteration: int, log: list[dict[str, Any]], config: "TrainConfig") -> None:
        last = [f"{r['iteration']}: {r['loss']:.4g}" for r in log[-4:]]
        super().__init__(
            f"training diverged at iteration {iteration}: loss = {log[-1]['loss']} (loss at iterations "
            f"{', '.join(last)}); try a smaller learning rate than train.lr = {config.lr:g} (--lr)")
        self.iteration, self.log = iteration, log


@contextlib.contextmanager
def _flush_denormals() -> Iterator[None]:
    """Flush subnormal floats to zero while training (CPU), then restore the caller's mode.

    The double backward through GELU produces float32 subnormals (values below 1.2e-38),
    on which x86 arithmetic is very slow: a TaSIL run measured several times slower
    without this. Changing values below 1e-38 to 0 has no effect on the loss.
    ``torch.set_flush_denormal`` says whether the mode is supported, not what it was, so the
    caller's mode is read first from what a subnormal product gives.
    """
    was_flushing = _flushing_denormals()
    supported = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if supported:
            torch.set_flush_denormal(was_flushing)


def _flushing_denormals() -> bool:
    """Whether CPU float arithmetic flushes subnormals to zero now."""
    return float(torch.tensor([1e-39], dtype=torch.float32) * 1.0) == 0.0


def write_run(out: Path, result: TrainResult, *, seed: int, device: str, model: UAVModel, task: TaskConfig,
              demos: Demonstrations, demos_source: str) -> Path:
    """policy.pt, log.csv and config.json, each written atomically; config.json, which makes the directory a
    run, is removed first and written last, so an interrupted write never pairs a new policy with an old config
    (the directory is then no run until the next train finishes)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").unlink(missing_ok=True)
    state = {k: v.detach().to("cpu") for k, v in result.policy.state_dict().items()}
    with atomic_path(out / "policy.pt", suffix=".pt") as tmp:
        torch.save(state, tmp)
    meta = {
        "format": RUN_FORMAT,
        "train": result.config.to_dict(),
        "order": result.config.order,
        "seed": seed,
        "device": device,
        "rho": result.rho,
        "uav": model.uav.to_dict(),
        "timing": model.timing.to_dict(),
        "task": task.to_dict(),
        "demos": {"source": demos_source, "n_rollouts": demos.n_rollouts, "steps": demos.steps,
                  "generating_config": demos.config},
        "final": result.log[-1],
        "versions": {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__},
    }
    columns = list(result.log[0])
    lines = [",".join(columns)]
    for row in result.log:
        lines.append(",".join(str(row[c]) if c == "iteration" else f"{row[c]:.9g}" for c in columns))
    write_text(out / "log.csv", "\n".join(lines) + "\n")
    write_json(out / "config.json", meta)
    return out
