"""The safety term: Wasserstein-CVaR tightened linear constraints (paper, Section III-C, eqs. 14-15).

The safe set is the polytope {c_j^T s <= d_j, j = 1..n_c} (the task's half-planes,
default x <= 0.8 and y <= 0.8, acting on the position entries of s = (x, d)). From
each expert state s_k the one-planner-step nominal prediction under the policy is

    z_k = A_p s_k + B_p pi(s_k)

(DESIGN.md: the paper's "A x + B pi(x)" at the planner rate). Since the true next
state lies within W2 distance rho_L of delta_{z_k}, the worst-case CVaR at level
1 - delta_s of the constraint over that ball is at most zero when (eq. 14)

    Z_k^j = c_j^T z_k - d_j + ||c_j||_2 rho_L / sqrt(delta_s / n_c)  <= 0,

and the safe loss adds the exact penalty (eq. 15)

    l^s = l^r + lambda sum_j sum_k ReLU(Z_k^j),

per trajectory (then the mean over trajectories, as for the TaSIL terms). ELU and
softplus are smooth alternatives: ``penalty(Z) = f(kappa Z) / kappa`` with a sharpness
kappa in 1/m; only ReLU is exactly zero inside the tightened set (ELU is negative
there, softplus positive). With ``horizon = H > 1`` the prediction is rolled out H
planner steps under the policy on the nominal model, z^(h+1) = A_p z^(h) + B_p pi(z^(h)),
and every step is penalized with the same tightening (the W2 bound rho_L holds at every
time, Proposition 1 and the triangle inequality) - the paper's multi-step extension.

Defaults (see README "Learning"): delta_s = 0.1 (DESIGN.md); with n_c = 2 the
tightening is 4.47 rho_L.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np
import torch

from ..config import check_choice, check_int, check_nonnegative, check_positive, check_range
from ..model import UAVModel
from ..task import TaskConfig

__all__ = ["PENALTIES", "SafetyConstraints", "SafetyTerms", "penalty_function", "safe_loss", "safety_penalty",
           "tightening"]

PENALTIES = ("relu", "elu", "softplus")


def tightening(C: np.ndarray, rho_L: float, delta_s: float) -> np.ndarray:
    """||c_j||_2 rho_L / sqrt(delta_s / n_c) per constraint row c_j of ``C`` (n_c, dim): (n_c,)."""
    C = np.asarray(C, dtype=np.float64)
    if C.ndim != 2 or C.shape[0] < 1:
        raise ValueError(f"C must have shape (n_c, dim) with n_c >= 1, got {C.shape}")
    rho_L = check_nonnegative("safety", "rho_L", rho_L)
    delta_s = check_range("safety", "delta_s", delta_s, 0.0, 1.0, lo_open=True, hi_open=True)
    return np.linalg.norm(C, axis=1) * rho_L / math.sqrt(delta_s / C.shape[0])


@dataclasses.dataclass(frozen=True)
class SafetyConstraints:
    """The planner-rate model and the tightened constraints Z = C z - d + t of eq. (14), as torch tensors."""

    A_p: torch.Tensor
    """(16, 16) planner-rate state matrix."""
    B_p: torch.Tensor
    """(16, 4) planner-rate input matrix."""
    C: torch.Tensor
    """(n_c, 16) constraint normals c_j^T over s."""
    d: torch.Tensor
    """(n_c,) offsets d_j."""
    margin: torch.Tensor
    """(n_c,) tightenings ||c_j|| rho_L / sqrt(delta_s / n_c)."""

    @classmethod
    def build(cls, model: UAVModel, task: TaskConfig, rho_L: float, delta_s: float, *,
              dtype: torch.dtype = torch.float32, device: "str | torch.device" = "cpu") -> "SafetyConstraints":
        C, d = task.constraint_matrix(model.n_s)
        to = dict(dtype=dtype, device=device)
        return cls(A_p=torch.tensor(np.array(model.A_p)).to(**to), B_p=torch.tensor(np.array(model.B_p)).to(**to),
                   C=torch.as_tensor(C).to(**to), d=torch.as_tensor(d).to(**to),
                   margin=torch.as_tensor(tightening(C, rho_L, delta_s)).to(**to))

    def predict(self, policy: Callable[[torch.Tensor], torch.Tensor], s: torch.Tensor,
                horizon: int = 1) -> torch.Tensor:
        """Nominal predictions z^(1..H) from states s (..., 16) under the policy: (H, ..., 16)."""
        check_int("safety", "horizon", horizon)
        out, z = [], s
        for _ in range(horizon):
            z = self.step(z, policy(z))
            out.append(z)
        return torch.stack(out)

    def step(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """The planner-rate model's one step z = A_p s + B_p a, for states (..., 16) and actions (..., 4)."""
        return s @ self.A_p.T + a @ self.B_p.T

    def expert_inside_fraction(self, s: torch.Tensor, a: torch.Tensor) -> float:
        """The fraction of states s (..., 16) whose one-step prediction under actions a (..., 4) meets every
        tightened constraint (Z <= 0); 0 means the tightened set leaves the demonstrations no room at all."""
        with torch.no_grad():
            Z = self.values(self.step(s, a))
        return float((Z <= 0).all(-1).to(torch.float64).mean())

    def values(self, z: torch.Tensor) -> torch.Tensor:
        """Z^j = c_j^T z - d_j + margin_j for predictions z (..., 16): (..., n_c); > 0 violates eq. (14)."""
        return z @ self.C.T - self.d + self.margin


def penalty_function(Z: torch.Tensor, penalty: str = "relu", sharpness: float = 100.0) -> torch.Tensor:
    """ReLU(Z), or ELU / softplus(kappa Z) / kappa with kappa = ``sharpness`` (1/m)."""
    check_choice("safety", "penalty", penalty, PENALTIES)
    if penalty == "relu":
        return torch.relu(Z)
    k = check_positive("safety", "sharpness", sharpness)
    if penalty == "elu":
        return torch.nn.functional.elu(k * Z) / k
    return torch.nn.functional.softplus(Z, beta=k)


@dataclasses.dataclass(frozen=True)
class SafetyTerms:
    """The safety penalty and the constraint margins it saw."""

    penalty: torch.Tensor
    """Scalar: mean over trajectories of sum_{h, k, j} penalty(Z) (not yet times lambda)."""
    Z: torch.Tensor
    """(H, n, L, n_c) tightened constraint values of the predictions."""

    @property
    def worst_margin(self) -> float:
        """max Z over all predictions and constraints (<= 0: all inside the tightened set)."""
        return float(self.Z.detach().max())

    @property
    def violation_fraction(self) -> float:
        """Fraction of predictions with some Z^j > 0."""
        return float((self.Z.detach().amax(-1) > 0).to(torch.float64).mean())


def safety_penalty(policy: Callable[[torch.Tensor], torch.Tensor], s: torch.Tensor,
                   constraints: SafetyConstraints, *, penalty: str = "relu", sharpness: float = 100.0,
                   horizon: int = 1) -> SafetyTerms:
    """sum_j sum_k penalty(Z_k^j) of eq. (15) on the expert states s (n, L, 16), mean over trajectories."""
    if s.ndim != 3:
        raise ValueError(f"expert states must be (n, L, 16), got {tuple(s.shape)}")
    Z = constraints.values(constraints.predict(policy, s, horizon))  # (H, n, L, n_c)
    per_trajectory = penalty_function(Z, penalty, sharpness).sum(dim=(0, 2, 3))
    return SafetyTerms(penalty=per_trajectory.mean(), Z=Z)


def safe_loss(robust_loss: torch.Tensor, safety: SafetyTerms, weight: float) -> torch.Tensor:
    """Eq. (15): the distributionally robust loss plus lambda times the safety penalty (lambda = 0: unchanged)."""
    weight = check_nonnegative("safety", "lambda", weight)
    return robust_loss if weight == 0.0 else robust_loss + weight * safety.penalty
