"""L1-DRAC: L1 distributionally robust adaptive control (paper, Section III-A; eq. 7).

The input applied to the true system is U = U* + U_L1 (eq. 7), with U* the
planner's (zero-order-held) reference and U_L1 the output of three parts:

* the process predictor
      X_hat' = -lambda_s X_tilde + A_mu X + B_c (U* + U_L1) + Lambda_hat,   X_tilde = X_hat - X;
* the piecewise-constant adaptation, every T_s (Lambda_hat = 0 on [0, T_s)):
      Lambda_hat(t) = gain * X_tilde(i T_s)   on [i T_s, (i + 1) T_s),
  with the paper's gain lambda_s e^{lambda_s T_s} / (1 - e^{lambda_s T_s}) (``adaptation="paper"``,
  the default) or the exact piecewise-constant law -Phi^{-1}(T_s) e^{A_s T_s} with A_s = -lambda_s I,
  i.e. lambda_s / (1 - e^{lambda_s T_s}) (``adaptation="exact"``). The two differ by the factor
  e^{lambda_s T_s} (1.051 at the defaults). The exact law makes the predictor error dead-beat
  (zero at the next sample when there is no uncertainty in between); the paper's law equals
  -Phi^{-1}(T_s) X_tilde(i T_s), which overshoots it by that factor (the sampled error then
  alternates sign, |ratio| = 1 - e^{-lambda_s T_s} = 0.049). Under a constant uncertainty sigma
  both leave a steady-state bias: Lambda_hat -> e^{-lambda_s T_s} sigma (exact) or
  sigma / (2 - e^{-lambda_s T_s}) (paper), 0.951 and 0.953 at the defaults, vanishing as
  lambda_s T_s -> 0 (``steady_state_gain`` gives the closed form; tests check it);
* the matched projection Lambda_hat_m = [I_m 0] [B_c B_u]^{-1} Lambda_hat, with B_u an
  orthonormal basis of the orthogonal complement of range(B_c) (B_c must have full column
  rank), and the low-pass filter U_L1' = -omega U_L1 - omega Lambda_hat_m.

Only the matched part of the uncertainty (through range(B_c)) is cancelled; an unmatched
disturbance shows in Lambda_hat but not in Lambda_hat_m, so U_L1 leaves it alone.

Discretization (sampled data, one implementation for both plants). The loop updates L1-DRAC
every control step h = dt; the filter output is held over each step. Over a step the
adaptation and filter input are constant, so the predictor's -lambda_s and Lambda_hat terms
and the filter are integrated exactly (exponentials, not Euler steps). The known part
A_mu X + B_c U is integrated with the plant's own nominal one-step model F (the Euler map
x+ = A x + B u of eq. 2 on the linear plant, ``plant.nominal_step``; the exact zero-order-hold
map of (A_mu, B_c) for a plant that has none, e.g. the rigid body), so that

      X_tilde+ = e^{-lambda_s h} X_tilde + phi_h (Lambda_hat - sigma_h),
      phi_h = (1 - e^{-lambda_s h}) / lambda_s,   sigma_h = G^{-1} (X+ - F(X, U)),

where G is the map from an uncertainty held over the step to the state increment (h I for
Euler, int_0^h e^{A_mu s} ds for zero-order hold). This is the exact solution of the
predictor-error ODE X_tilde' = -lambda_s X_tilde + Lambda_hat - sigma(t) when sigma is held
over the step, as it is in the Euler-Maruyama scheme, and with no uncertainty it keeps
X_tilde, Lambda_hat and U_L1 identically zero on a plant whose nominal step F is exact (the
linear plant); on the rigid body, the departure of its dynamics from the linear model is an
uncertainty like any other.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Optional

import numpy as np
import scipy.linalg

from ..config import Config, ConfigError, check_choice, check_positive, periods_ratio

__all__ = ["L1Config", "L1DRAC", "matched_projection", "steady_state_gain"]

ADAPTATION_LAWS = ("paper", "exact")


@dataclasses.dataclass(frozen=True)
class L1Config(Config):
    """The L1-DRAC parameters {omega, T_s, lambda_s} (paper, Section IV: 5, 0.01, 5)."""

    omega: float = 5.0
    """Low-pass filter bandwidth omega in rad/s (> 0, finite)."""
    T_s: float = 0.01
    """Adaptation (sampling) period T_s in s (> 0, an integer multiple of the control step dt)."""
    lambda_s: float = 5.0
    """Predictor pole lambda_s in 1/s (> 0, finite): A_s = -lambda_s I."""
    adaptation: str = "paper"
    """Adaptation gain: "paper" (lambda_s e^{lambda_s T_s} / (1 - e^{lambda_s T_s})) or "exact"
    (lambda_s / (1 - e^{lambda_s T_s}))."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_positive(o, "omega", self.omega)
        check_positive(o, "T_s", self.T_s)
        check_positive(o, "lambda_s", self.lambda_s)
        check_choice(o, "adaptation", self.adaptation, ADAPTATION_LAWS)

    def gain(self) -> float:
        """The adaptation gain multiplying X_tilde(i T_s) (negative)."""
        e = math.exp(self.lambda_s * self.T_s)
        if self.adaptation == "paper":
            return self.lambda_s * e / (1.0 - e)
        return self.lambda_s / (1.0 - e)


def steady_state_gain(cfg: L1Config, dt: float) -> float:
    """Closed-form steady state Lambda_hat / sigma under a constant uncertainty sigma.

    With T_s = m dt the sampled predictor error obeys X+ = (e^{-lambda T_s} + phi(T_s) g) X - phi(T_s) sigma,
    whose fixed point gives Lambda_hat = g X = -g phi sigma / (1 - e^{-lambda T_s} - phi g).
    """
    lam, T = cfg.lambda_s, cfg.T_s
    periods_ratio("dt", dt, "L1Config.T_s", T)
    phi = (1.0 - math.exp(-lam * T)) / lam
    g = cfg.gain()
    return -g * phi / (1.0 - math.exp(-lam * T) - phi * g)


def matched_projection(B_c: np.ndarray) -> np.ndarray:
    """P = [I_m 0] [B_c B_u]^{-1} (m x n), B_u an orthonormal basis of range(B_c)^perp."""
    n, m = B_c.shape
    rank = np.linalg.matrix_rank(B_c)
    if rank < m:
        raise ConfigError(f"L1-DRAC needs B_c ({n} x {m}) with full column rank {m}; its rank is {rank}")
    B_u = scipy.linalg.null_space(B_c.T)  # orthonormal, (n, n - m)
    B_bar = np.hstack([B_c, B_u])
    return np.linalg.solve(B_bar, np.eye(n))[:m]


def _zoh(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Phi, Gamma, G) with Phi = e^{A h}, Gamma = G B, G = int_0^h e^{A s} ds, by one block exponential."""
    n, m = B.shape
    M = np.zeros((2 * n + m, 2 * n + m))
    M[:n, :n] = A
    M[:n, n:2 * n] = np.eye(n)
    M[:n, 2 * n:] = B
    E = scipy.linalg.expm(M * h)
    return E[:n, :n], E[:n, 2 * n:], E[:n, n:2 * n]


class L1DRAC:
    """Batched L1-DRAC state for N rollouts, stepped once per control step by the closed loop.

    Protocol used by :func:`drsil_mj.rollout.rollout`:
    ``reset(x0, mask=None)``, ``input() -> U_L1 (N, 4)`` for the coming step, and
    ``update(x_next, U_star) -> X_tilde (N, 12)`` once the plant has taken it.
    """

    def __init__(self, model: Any, config: Optional[L1Config], n: int, plant: Any = None) -> None:
        self.config = cfg = config if config is not None else L1Config()
        if not isinstance(cfg, L1Config):
            raise ConfigError(f"l1 must be an L1Config or None, got {type(cfg).__name__}")
        self.model, self.n = model, int(n)
        h = self.dt = model.dt
        self.steps_per_adaptation = periods_ratio("the control step dt", h, "L1Config.T_s", cfg.T_s)
        self.P = matched_projection(model.B_c)  # (4, 12)
        self._PT = np.ascontiguousarray(self.P.T)
        lam, om = cfg.lambda_s, cfg.omega
        self._decay = math.exp(-lam * h)
        self._phi = (1.0 - self._decay) / lam
        self._filter_a = math.exp(-om * h)
        self._filter_b = 1.0 - self._filter_a
        self._gain = cfg.gain()
        self._c1 = self._decay + self._phi * self._gain  # X_tilde's factor when adapting every step
        self._b_gain_PT = np.ascontiguousarray(self._filter_b * self._gain * self._PT)
        nominal = getattr(plant, "nominal_step", None)
        if nominal is not None:
            # The plant's own nominal step; its uncertainty-to-state map is h I (Euler).
            self._F = nominal
            self._WT = None
            self._w_scale = self._phi / h
        else:
            Phi, Gamma, G = _zoh(model.A_mu, model.B_c, h)
            PhiT, GammaT = np.ascontiguousarray(Phi.T), np.ascontiguousarray(Gamma.T)
            self._F = lambda x, U: x @ PhiT + U @ GammaT
            self._WT = np.ascontiguousarray((self._phi * np.linalg.inv(G)).T)
            self._w_scale = None
        self.reset(np.zeros((self.n, 12)))

    def reset(self, x0: np.ndarray, mask: Optional[np.ndarray] = None) -> None:
        """X_hat(0) = X(0): zero predictor error, Lambda_hat = 0 on [0, T_s), U_L1 = 0.

        With ``mask``, only those rows (diverged rollouts put back to x0) start again; the adaptation
        clock is shared by all rows, so theirs adapt at the next T_s instant of the others, with
        Lambda_hat = 0 until then.
        """
        if mask is None:
            n = self.n
            self.x_tilde = np.zeros((n, 12))
            self._lam_hat = np.zeros((n, 12))
            self._lam_m = np.zeros((n, 4))
            self.u = np.zeros((n, 4))
            self._x = np.array(x0, dtype=float)
            self._k = 0
            # Work buffers (the update runs every control step: no allocations there).
            self._U = np.empty((n, 4))
            self._r = np.empty((n, 12))
            self._phi_lam = np.zeros((n, 12))  # phi * Lambda_hat, held between adaptations
            self._b_lam_m = np.zeros((n, 4))  # (1 - e^{-omega h}) * Lambda_hat_m, likewise
            self._s = np.empty((n, 4))
        else:
            self.x_tilde = self.x_tilde.copy()  # it may be a view of a record
            for arr in (self.x_tilde, self._lam_hat, self._lam_m, self.u, self._phi_lam, self._b_lam_m):
                arr[mask] = 0.0
            self._x = np.array(self._x, copy=True)
            self._x[mask] = x0[mask]

    def input(self) -> np.ndarray:
        """U_L1, held over the coming control step (valid until the next update)."""
        return self.u

    def update(self, x_next: np.ndarray, U_star: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Advance predictor and filter over the step just taken; adapt on T_s boundaries.

        Returns the predictor error X_tilde after the step. Given ``out`` (e.g. the trajectory's
        record), X_tilde is written there and that array becomes the predictor's state.
        """
        U = np.add(U_star, self.u, out=self._U)
        r = np.subtract(x_next, self._F(self._x, U), out=self._r)  # what the nominal model did not predict
        if self._WT is None:
            r *= self._w_scale
        else:
            r = r @ self._WT
        dest = np.empty((self.n, 12)) if out is None else out
        u = self.u
        self._x = x_next  # the plant's state array for this step (not modified afterwards)
        self._k += 1
        if self.steps_per_adaptation == 1:
            # Adapting every step, Lambda_hat = gain X_tilde throughout: the same update in fewer
            # operations, X_tilde+ = (e^{-lambda h} + phi gain) X_tilde - phi sigma_h and
            # U_L1+ = e^{-omega h} U_L1 - (1 - e^{-omega h}) gain P X_tilde.
            s = np.matmul(self.x_tilde, self._b_gain_PT, out=self._s)
            xt = np.multiply(self.x_tilde, self._c1, out=dest)
            xt -= r
            self.x_tilde = xt
            u *= self._filter_a
            u -= s
            return xt
        # X_tilde+ = e^{-lambda h} X_tilde + phi Lambda_hat - phi sigma_h, written straight into `out`.
        xt = np.multiply(self.x_tilde, self._decay, out=dest)
        xt += self._phi_lam
        xt -= r
        self.x_tilde = xt
        # Filter over the same step (Lambda_hat_m held): exact exponential update.
        u *= self._filter_a
        u -= self._b_lam_m
        if self._k % self.steps_per_adaptation == 0:
            np.multiply(xt, self._gain, out=self._lam_hat)
            np.matmul(self._lam_hat, self._PT, out=self._lam_m)
            np.multiply(self._lam_hat, self._phi, out=self._phi_lam)
            np.multiply(self._lam_m, self._filter_b, out=self._b_lam_m)
        return xt
