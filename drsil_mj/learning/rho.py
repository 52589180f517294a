"""rho_a of Proposition 1: the nominal stochastic vs the nominal deterministic system, by Monte Carlo.

Proposition 1 bounds the 2-Wasserstein distance between the law of the nominal
stochastic state x*_k (eq. 9, aleatoric noise A_sigma dW only) and the Dirac at the
nominal deterministic state x_k (eq. 2), both started at the same xi and driven by
the same policy. Against a Dirac the coupling is unique, so

    W2( law(x*_k), delta_{x_k} ) = sqrt( E || x*_k - x_k ||^2 ).

**Convention: W2 is a distance.** The paper's proof bounds the *squared* distance
E||e_k||^2 by its rho_a; this module (and everything downstream: rho_L = rho + rho_a,
the DR ball, the safety tightening) uses the distance sqrt(E||e_k||^2), so that rho_a
adds to rho, itself a W2 distance (DESIGN.md).

Estimator. ``n_initial`` initial conditions xi_i from a law D (by default the default
demonstration law; ``train`` and ``calibrate`` pass the demonstrations' own), each simulated ``n_noise`` times on the nominal stochastic
plant and once on the nominal deterministic plant, at every physics step k of the
horizon:

    curve_i(k) = sqrt( mean_r || x*_k^(i, r) - x_k^(i) ||^2 ),   curve(k) = max_i curve_i(k),
    rho_a      = max_k curve(k)

(the bound must hold for every xi, hence the max over initial conditions). The norm is
over the whole 12-dimensional state (``components="state"``, Proposition 1 as written)
or over the position only (``"position"``): the position marginal's W2 is at most the
state's and it is the one that the position constraints of the safety term need.
A diverged rollout makes its initial condition's curve infinite (never dropped).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import numpy as np

from ..config import check_choice, check_int
from ..initial_conditions import DEMO_LAW, InitialConditionConfig, sample_initial_conditions
from ..model import UAVModel
from ..plant.uncertainty import UncertaintyConfig
from ..rollout import rollout
from ..task import TaskConfig

__all__ = ["COMPONENTS", "RhoAEstimate", "estimate_rho_a"]

COMPONENTS = {"state": slice(0, 12), "position": slice(0, 3)}
"""Which entries of x the W2 distance is taken over."""


@dataclasses.dataclass(frozen=True)
class RhoAEstimate:
    """The Monte Carlo estimate of rho_a and the curve behind it."""

    t: np.ndarray
    """(K + 1,) physics-step times in s."""
    per_initial_condition: np.ndarray
    """(n_initial, K + 1) sqrt(E || x*_k - x_k ||^2) for each initial condition."""
    curve: np.ndarray
    """(K + 1,) the max over initial conditions of ``per_initial_condition``."""
    value: float
    """rho_a = max over time of ``curve`` (a W2 distance, not its square)."""
    components: str
    """"state" or "position"."""
    n_initial: int
    n_noise: int
    seed: int
    n_diverged: int
    """Stochastic or deterministic rollouts flagged diverged."""

    @property
    def argmax_time(self) -> float:
        """Time (s) at which the curve peaks."""
        return float(self.t[int(np.argmax(self.curve))])

    def to_dict(self) -> dict[str, Any]:
        """The scalar summary (JSON)."""
        return {"rho_a": self.value, "components": self.components, "argmax_time": self.argmax_time,
                "n_initial": self.n_initial, "n_noise": self.n_noise, "seed": self.seed,
                "n_diverged": self.n_diverged, "convention": "W2 distance sqrt(E||e_k||^2)"}


def estimate_rho_a(
    model: UAVModel,
    policy: Any,
    *,
    task: Optional[TaskConfig] = None,
    law: InitialConditionConfig = DEMO_LAW,
    n_initial: int = 16,
    n_noise: int = 16,
    seed: int = 0,
    components: str = "state",
) -> RhoAEstimate:
    """Monte Carlo rho_a of Proposition 1 for ``policy`` (a planner or torch module) on the linear plant."""
    n_initial = check_int("rho_a", "n_initial", n_initial)
    n_noise = check_int("rho_a", "n_noise", n_noise)
    check_choice("rho_a", "components", components, COMPONENTS)
    task = task if task is not None else TaskConfig()
    x0, d0 = sample_initial_conditions(law, task, n_initial, seed, "calibrate")
    deterministic = rollout(model, policy, x0, d0, plant="linear", uncertainty=None, seed=seed, purpose="calibrate")
    stochastic = rollout(model, policy, np.repeat(x0, n_noise, axis=0), np.repeat(d0, n_noise, axis=0),
                         plant="linear", uncertainty=UncertaintyConfig.aleatoric_only(), seed=seed,
                         purpose="calibrate")
    sl = COMPONENTS[components]
    xs = stochastic.x.reshape(n_initial, n_noise, *stochastic.x.shape[1:])[..., sl]
    xd = deterministic.x[:, None, :, sl]
    with np.errstate(invalid="ignore"):
        per_ic = np.sqrt(((xs - xd) ** 2).sum(-1).mean(1))
    per_ic = np.where(np.isfinite(per_ic), per_ic, np.inf)
    curve = per_ic.max(0)
    return RhoAEstimate(t=stochastic.t, per_initial_condition=per_ic, curve=curve, value=float(curve.max()),
                        components=components, n_initial=n_initial, n_noise=n_noise, seed=int(seed),
                        n_diverged=int(stochastic.diverged.sum() + deterministic.diverged.sum()))
