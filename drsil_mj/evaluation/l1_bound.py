"""Monte Carlo estimate of the L1-DRAC bound rho (paper, Section III-A).

The paper assumes W2(X_t(xi, pi^l), X*_t(xi, pi)) <= rho for all t in [0, T_h]: the law of the
true system (eq. 1) under the L1-augmented policy stays within rho of the law of the nominal
stochastic system (eq. 6) under the plain policy, both from the same initial condition xi and
driven by independent Brownian motions. The paper chooses rho "empirically"; this module
estimates it: for each of ``n_initial`` initial conditions xi (evaluation law), ``n_samples``
rollouts of each system (the true one with an independent epistemic realization per rollout),
the exact empirical W2 between the two clouds of states at every planner tick, and
rho_hat = max over xi and t.

Coordinates. By default the laws are compared on the position p only (``coordinates =
"position"``), not on the whole 12-dimensional state; "full" gives the paper's full-state
distance. The reason is what rho is for: the safety tightening of eq. (14) acts on c_j^T x with
c_j on the position, and W2 of the position is the bound that the CVaR constraint needs (the
projection is 1-Lipschitz, so a full-state bound is valid but only more conservative). The
full-state distance mixes m, m/s, rad and rad/s and is dominated by the body-rate noise and by
the body-rate transient when the epistemic disturbance switches on at t = 0: measured with the
expert (n_samples = 200, n_initial = 4, seed 0), full state 0.72 with L1-DRAC vs 0.73 without, position
0.041 vs 0.082 (the full-state maximum at t = 0.2 s, 0.30 after the first second);
a full-state rho_L ~ 0.7 would tighten x <= 0.8 by ~3 m and leave no feasible circle. (Training uses
the same rho_L as the radius of eq. 10's balls, where the adversary moves the whole state: those balls
are position-sized too.)

Epistemic realizations. Each rollout of the true system draws its own realization of H_mu, so the
cloud is a sample of the law over the noise and the realization together: the law over which the
evaluations count violations. The paper's W2 is for one fixed (unknown) H_mu, a law over the noise
alone; holding one realization fixed gives a larger distance (TaSIL policy: 0.06-0.13 m for six
realizations against 0.04 m over the mixture, two initial conditions, n_samples = 100).
``RhoConfig.realizations = k`` estimates that law instead: k realizations per initial condition, each
the same in every rollout of its cloud, and rho the max over them as well.

The estimate's 95 % interval is a basic (pivotal) bootstrap over rollouts (resampling
both clouds) of the max over the ``bootstrap_times`` largest points of each curve: resamples
repeat points, which biases their empirical W2 upward, and the basic interval corrects for
that shift where the percentile interval would not even contain the estimate. The empirical
estimate itself is biased upward too (it is the max of noisy, positively biased distances), so
the interval, and the bias-corrected estimate 2 rho_hat - mean(replicates) inside it, can lie
wholly below rho_hat; training uses rho_hat, the conservative one. The same estimate
without L1-DRAC, and the estimator's floor (two independent samples of the nominal law itself),
come with it. Together with rho_a (Proposition 1, :mod:`drsil_mj.learning.rho`) it gives the
radius rho_L = rho + rho_a of the ambiguity set used for training; all in the W2-distance
convention (DESIGN.md).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, Optional

import numpy as np

from ..config import Config, ConfigError, check_choice, check_int
from ..control.l1_drac import L1Config
from ..initial_conditions import EVAL_LAW, InitialConditionConfig, sample_initial_conditions
from ..model import UAVModel
from ..plant.uav import STATE_GROUPS
from ..plant.uncertainty import Uncertainty, UncertaintyConfig
from ..rollout import rollout
from ..seeding import KEYS, generator
from ..task import TaskConfig
from .wasserstein import empirical_w2

__all__ = ["RhoDivergenceWarning", "RhoDiverged", "RhoConfig", "RhoEstimate", "estimate_rho", "w2_curve"]


@dataclasses.dataclass(frozen=True)
class RhoConfig(Config):
    """Sizes of the rho Monte Carlo."""

    n_samples: int = 200
    """Rollouts per system and initial condition (>= 2): the empirical measures' size."""
    n_initial: int = 4
    """Initial conditions xi drawn from the evaluation law (>= 1)."""
    every: int = 1
    """Compare the laws every this many planner ticks (>= 1)."""
    n_bootstrap: int = 100
    """Bootstrap resamples for the interval (>= 0; 0 skips it: ci95 is then (rho, rho), no interval)."""
    bootstrap_times: int = 5
    """Per initial condition, the number of largest curve points re-evaluated in each resample (>= 1)."""
    coordinates: str = "position"
    """State coordinates the laws are compared on: one of position, velocity, attitude, rates, full."""
    realizations: int = 0
    """0: each true-system rollout draws its own epistemic realization (the law over noise and realization);
    k >= 1: the paper's law for one fixed H_mu, for k realizations in turn (each over n_samples noise paths;
    rho is the max over them too, at k times the cost)."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_int(o, "n_samples", self.n_samples, minimum=2)
        check_int(o, "n_initial", self.n_initial)
        check_int(o, "every", self.every)
        check_int(o, "n_bootstrap", self.n_bootstrap, minimum=0)
        check_int(o, "bootstrap_times", self.bootstrap_times)
        check_choice(o, "coordinates", self.coordinates, STATE_GROUPS)
        check_int(o, "realizations", self.realizations, minimum=0)

    @property
    def indices(self) -> tuple[int, ...]:
        return STATE_GROUPS[self.coordinates]


@dataclasses.dataclass
class RhoEstimate:
    """rho_hat = max_{xi, t} W2, with its interval, curves and reference values."""

    rho: float
    """The empirical estimate (biased upward at finite sample size: conservative; what training uses)."""
    ci95: tuple[float, float]
    """Basic-bootstrap 95 % interval for the true rho, both ends clamped at 0; it can lie wholly below ``rho``."""
    rho_bias_corrected: float
    """2 rho - mean of the bootstrap replicates: the bias-corrected estimate, inside ``ci95``."""
    t: np.ndarray
    """(T,) times of the curves."""
    curves: np.ndarray
    """(n_initial, T) W2(true + L1, nominal) per initial condition ((n_initial * realizations, T) with fixed
    realizations: those of each initial condition in turn)."""
    rho_without_l1: float
    """The same max for the true system without L1-DRAC."""
    curves_without_l1: np.ndarray
    floor: float
    """max over t of W2 between two independent samples of the nominal law (estimator floor)."""
    diverged: int
    """Rollouts flagged diverged, in all clouds: excluded from the clouds, counted here and warned about
    (:class:`RhoDivergenceWarning`)."""
    coordinates: str = "position"
    """The state coordinates compared."""
    realizations: int = 0
    """RhoConfig.realizations: 0 for the law over realizations, else the fixed realizations per initial condition."""

    def to_dict(self) -> dict[str, Any]:
        return {"rho": self.rho, "ci95": list(self.ci95), "rho_bias_corrected": self.rho_bias_corrected,
                "coordinates": self.coordinates, "realizations": self.realizations,
                "rho_without_l1": self.rho_without_l1,
                "floor": self.floor, "diverged": self.diverged,
                "t": self.t.tolist(), "curve_max_over_initial": self.curves.max(0).tolist(),
                "curve_without_l1_max_over_initial": self.curves_without_l1.max(0).tolist()}


def w2_curve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Empirical W2 between clouds a (n, T, d) and b (m, T, d) at each of the T times."""
    return np.array([empirical_w2(a[:, j], b[:, j]) for j in range(a.shape[1])])


class RhoDivergenceWarning(UserWarning):
    """Rollouts of the rho Monte Carlo diverged: the distances are over the rollouts that stayed bounded."""


class RhoDiverged(ValueError):
    """Fewer than two rollouts of a cloud stayed bounded: no empirical W2 can be formed."""


def _clouds(model, planner, xi, n, *, plant, uncertainty, l1, seed, purpose, every, plant_options, indices, what):
    """The states of the bounded rollouts from xi at the compared ticks, how many diverged, the ticks' times.

    ``what`` names the cloud for the messages. A cloud with fewer than two bounded rollouts is refused
    (RhoDiverged); the caller warns about any divergence (RhoDivergenceWarning)."""
    x0 = np.repeat(xi[None], n, axis=0)
    tr = rollout(model, planner, x0, plant=plant, uncertainty=uncertainty, l1=l1, seed=seed, purpose=purpose,
                 plant_options=plant_options)
    states = tr.s[:, ::every][..., list(indices)]
    k = int(tr.diverged.sum())
    if n - k < 2:
        raise RhoDiverged(f"{k} of {n} rollouts of {what} diverged (plant {plant}, initial condition "
                          f"{np.round(xi[:3], 3).tolist()}): no Wasserstein distance can be estimated; a smaller "
                          "uncertainty (uncertainty.amplitude_scale), another policy or another plant")
    return states[~tr.diverged], k, tr.t_planner[::every]


def estimate_rho(
    model: UAVModel,
    planner: Any,
    *,
    task: TaskConfig,
    uncertainty: UncertaintyConfig | None = None,
    l1: L1Config | None = None,
    config: RhoConfig | None = None,
    law: InitialConditionConfig = EVAL_LAW,
    seed: int = 0,
    plant: str = "linear",
    plant_options: Optional[dict[str, Any]] = None,
) -> RhoEstimate:
    """Estimate rho for ``planner`` (e.g. the TaSIL policy) on ``plant``."""
    cfg = config if config is not None else RhoConfig()
    unc = uncertainty if uncertainty is not None else UncertaintyConfig()
    l1 = l1 if l1 is not None else L1Config()
    if cfg.realizations and not unc.epistemic:
        raise ConfigError("RhoConfig.realizations holds epistemic realizations fixed, but the uncertainty has none "
                          "(uncertainty.epistemic = false); use realizations = 0")
    xis, _ = sample_initial_conditions(law, task, cfg.n_initial, seed, "calibrate")
    curves, curves_plain, floors = [], [], []
    clouds: list[tuple[np.ndarray, np.ndarray]] = []
    counts = {"the nominal system": 0, "the true system under L1-DRAC": 0, "the true system without L1-DRAC": 0}
    total = dict.fromkeys(counts, 0)
    common = dict(plant=plant, every=cfg.every, plant_options=plant_options, indices=cfg.indices)

    def clouds_of(what: str, **kw: Any) -> tuple[np.ndarray, np.ndarray]:
        states, k, t = _clouds(model, planner, xi, cfg.n_samples, what=what, **kw, **common)
        counts[what] += k
        total[what] += cfg.n_samples
        return states, t

    for i, xi in enumerate(xis):
        s = seed * 1000 + i  # independent streams per initial condition
        nominal_law = UncertaintyConfig.aleatoric_only()
        nominal, t = clouds_of("the nominal system", uncertainty=nominal_law, l1=None, seed=s,
                               purpose="calibrate_nominal")
        nominal_b, _ = clouds_of("the nominal system", uncertainty=nominal_law, l1=None, seed=s,
                                 purpose="calibrate_floor")
        floors.append(w2_curve(nominal_b, nominal).max())
        for true in _true_systems(unc, cfg, s):
            true_l1, _ = clouds_of("the true system under L1-DRAC", uncertainty=true, l1=l1, seed=s,
                                   purpose="calibrate")
            true_plain, _ = clouds_of("the true system without L1-DRAC", uncertainty=true, l1=None, seed=s,
                                      purpose="calibrate")
            curves.append(w2_curve(true_l1, nominal))
            curves_plain.append(w2_curve(true_plain, nominal))
            clouds.append((true_l1, nominal))
    diverged = sum(counts.values())
    if diverged:
        warnings.warn(RhoDivergenceWarning(
            "rollouts of the rho Monte Carlo diverged (" + ", ".join(f"{k} of {total[w]} of {w}" for w, k in
                                                                   counts.items() if k)
            + f", plant {plant}): the distances are over the rollouts that stayed bounded, which understates "
              "them (a law with mass beyond every bound is at infinite W2 distance)"), stacklevel=2)
    curves_a, plain_a = np.array(curves), np.array(curves_plain)
    rho = float(curves_a.max())
    ci, corrected = (rho, rho), rho
    if cfg.n_bootstrap:
        rng = generator(seed, "calibrate", KEYS["rho_bootstrap"])
        boot = np.empty(cfg.n_bootstrap)
        tops = [np.argsort(c)[-cfg.bootstrap_times:] for c in curves_a]
        for b in range(cfg.n_bootstrap):
            best = 0.0
            for (a_cloud, n_cloud), top in zip(clouds, tops):
                ia = rng.integers(0, len(a_cloud), len(a_cloud))
                ib = rng.integers(0, len(n_cloud), len(n_cloud))
                for j in top:
                    best = max(best, empirical_w2(a_cloud[ia, j], n_cloud[ib, j]))
            boot[b] = best
        # Basic (pivotal) interval: resampling duplicates points, which biases the empirical W2
        # of a resample upward, so the percentile interval would sit above the estimate.
        q_lo, q_hi = np.percentile(boot, [2.5, 97.5])
        ci = (float(max(2 * rho - q_hi, 0.0)), float(max(2 * rho - q_lo, 0.0)))  # W2 >= 0: both ends
        corrected = float(max(2 * rho - boot.mean(), 0.0))
    return RhoEstimate(rho=rho, ci95=ci, rho_bias_corrected=corrected, t=t, curves=curves_a,
                       rho_without_l1=float(plain_a.max()),
                       curves_without_l1=plain_a, floor=float(max(floors)), diverged=diverged,
                       coordinates=cfg.coordinates, realizations=cfg.realizations)


def _true_systems(unc: UncertaintyConfig, cfg: RhoConfig, seed: int) -> list["UncertaintyConfig | Uncertainty"]:
    """The true systems compared with the nominal one: the law over realizations (each rollout draws its own),
    or ``cfg.realizations`` fixed ones, each the same for every rollout."""
    if not cfg.realizations:
        return [unc]
    drawn = unc.sample(seed, cfg.realizations, "calibrate_fixed")
    return [Uncertainty(H_mu=drawn.H_mu.take(np.full(cfg.n_samples, r)), aleatoric=drawn.aleatoric)
            for r in range(cfg.realizations)]
