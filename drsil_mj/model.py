"""The nominal model of the paper, assembled from the UAV and its LQR loop.

One object holds every matrix the paper uses, each computed once from the
validated configs, so that changing psi_0 or an inertia recomputes everything:

* A_q, B_q (Section IV) and the LQR gains K, L = K S (``control.lqr``);
* A_mu = A_q - B_q K, B_c = B_q L, A_sigma of the Ito process (eq. 1);
* the Euler discretization A = I + A_mu dt, B = B_c dt (eq. 2);
* the planner-rate model s+ = A_p s + B_p a of DESIGN.md, with s = (x, d),
  a = Delta d, composed exactly from (A, B) over the planner's sub-steps:
  with n = planner_period / dt and M = sum_{i<n} A^i B,

      A_p = [[A^n, M], [0, I_4]],   B_p = [[M], [I_4]].

  This is what the paper writes as "A x + B pi(x)" at the planner level.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np

from .control.lqr import lqr_gain, reference_selector
from .plant.uav import UAVConfig, noise_matrix, quadrotor_A_q, quadrotor_B_q
from .timing import TimingConfig

__all__ = ["UAVModel"]


class UAVModel:
    """Nominal UAV model: continuous (eq. 1), Euler (eq. 2) and planner-rate matrices."""

    n_x = 12
    """State dimension n."""
    n_u = 4
    """Input (reference) dimension m."""
    n_w = 6
    """Brownian-motion dimension n_w."""
    n_s = 16
    """Planner-state dimension: s = (x, d)."""

    def __init__(self, uav: UAVConfig | None = None, timing: TimingConfig | None = None) -> None:
        self.uav = uav if uav is not None else UAVConfig()
        self.timing = timing if timing is not None else TimingConfig()
        if not isinstance(self.uav, UAVConfig):
            raise TypeError(f"uav must be a UAVConfig, got {type(self.uav).__name__}")
        if not isinstance(self.timing, TimingConfig):
            raise TypeError(f"timing must be a TimingConfig, got {type(self.timing).__name__}")
        for name in ("A_q", "B_q", "K", "S", "L", "A_mu", "B_c", "A_sigma", "A", "B", "A_p", "B_p"):
            getattr(self, name).setflags(write=False)

    # --- Section IV: the UAV and its low-level LQR loop ---------------------------------
    @cached_property
    def A_q(self) -> np.ndarray:
        return quadrotor_A_q(self.uav)

    @cached_property
    def B_q(self) -> np.ndarray:
        return quadrotor_B_q(self.uav)

    @cached_property
    def Q(self) -> np.ndarray:
        return np.diag(self.uav.Q)

    @cached_property
    def R(self) -> np.ndarray:
        return np.diag(self.uav.R)

    @cached_property
    def K(self) -> np.ndarray:
        """LQR gain (4 x 12)."""
        return lqr_gain(self.A_q, self.B_q, self.Q, self.R)

    @cached_property
    def S(self) -> np.ndarray:
        """Reference selector (12 x 4): x = S d is the equilibrium for reference d."""
        return reference_selector()

    @cached_property
    def L(self) -> np.ndarray:
        """Reference gain L = K S (4 x 4)."""
        return self.K @ self.S

    # --- eq. (1): the Ito process --------------------------------------------------------
    @cached_property
    def A_mu(self) -> np.ndarray:
        return self.A_q - self.B_q @ self.K

    @cached_property
    def B_c(self) -> np.ndarray:
        return self.B_q @ self.L

    @cached_property
    def A_sigma(self) -> np.ndarray:
        return noise_matrix(self.uav)

    # --- eq. (2): Euler discretization --------------------------------------------------
    @property
    def dt(self) -> float:
        return self.timing.dt

    @cached_property
    def A(self) -> np.ndarray:
        return np.eye(self.n_x) + self.A_mu * self.dt

    @cached_property
    def B(self) -> np.ndarray:
        return self.B_c * self.dt

    # --- planner-rate model (DESIGN.md) --------------------------------------------------
    @cached_property
    def _planner_blocks(self) -> tuple[np.ndarray, np.ndarray]:
        """(A^n, M = sum_{i<n} A^i B) by the same recursion the plant runs."""
        A_n = np.eye(self.n_x)
        M = np.zeros((self.n_x, self.n_u))
        for _ in range(self.timing.steps_per_planner):
            M = self.A @ M + self.B
            A_n = self.A @ A_n
        return A_n, M

    @cached_property
    def A_p(self) -> np.ndarray:
        """Planner-rate state matrix (16 x 16) of s = (x, d)."""
        A_n, M = self._planner_blocks
        A_p = np.zeros((self.n_s, self.n_s))
        A_p[:12, :12] = A_n
        A_p[:12, 12:] = M
        A_p[12:, 12:] = np.eye(self.n_u)
        return A_p

    @cached_property
    def B_p(self) -> np.ndarray:
        """Planner-rate input matrix (16 x 4) of a = Delta d."""
        _, M = self._planner_blocks
        return np.vstack([M, np.eye(self.n_u)])

    # --- presentation --------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Every config and matrix as plain lists (``drsil-mj model --json``)."""
        mats = ("A_q", "B_q", "Q", "R", "K", "S", "L", "A_mu", "B_c", "A_sigma", "A", "B", "A_p", "B_p")
        return {
            "uav": self.uav.to_dict(),
            "timing": self.timing.to_dict(),
            "matrices": {m: getattr(self, m).tolist() for m in mats},
            "eigenvalues": {
                "A_mu": [[z.real, z.imag] for z in sorted(np.linalg.eigvals(self.A_mu).tolist(),
                                                          key=lambda z: (z.real, z.imag))],
                "A_spectral_radius": float(max(abs(np.linalg.eigvals(self.A)))),
            },
        }
