"""The UAV's linearized rigid-body model (paper, Section IV).

State x = [p, v, eta, omega] in R^12: world position p = (p_x, p_y, p_z), world
velocity v, Z-Y-X Euler angles eta = (phi, theta, psi) and body rates
omega = (p, q, r). Input u = [u_1, u_2, u_3, u_4]: total-thrust deviation from
hover (m g is added by the rigid-body plant, not part of the linear model) and
the roll, pitch and yaw moments.

    A_q = [[0_{9x3}, diag(I_3, A_23, 0, I_3)], [0_3, 0_{3x9}]],
    A_23 = [[ s(psi_0) g, c(psi_0) g],
            [-c(psi_0) g, s(psi_0) g]],
    B_q = [e_6 / m, e_10 / J_x, e_11 / J_y, e_12 / J_z],
    A_sigma = [sigma_v e_4, sigma_v e_5, sigma_v e_6, sigma_eta e_10, sigma_eta e_11, sigma_eta e_12],

with e_i the i-th unit vector of R^12 (1-based, as in the paper).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..config import Config, ConfigError, check_finite, check_nonnegative, check_positive, check_sequence

__all__ = ["UAVConfig", "STATE_NAMES", "REFERENCE_NAMES", "INPUT_NAMES", "POSITION", "VELOCITY", "EULER", "RATES",
           "REFERENCE_STATE_INDEX", "NOISE_STATE_INDEX", "STATE_GROUPS", "quadrotor_A_q", "quadrotor_B_q", "noise_matrix"]

STATE_NAMES = ("p_x", "p_y", "p_z", "v_x", "v_y", "v_z", "phi", "theta", "psi", "omega_p", "omega_q", "omega_r")
REFERENCE_NAMES = ("x_d", "y_d", "z_d", "psi_d")
INPUT_NAMES = ("thrust", "roll_moment", "pitch_moment", "yaw_moment")
POSITION = slice(0, 3)
VELOCITY = slice(3, 6)
EULER = slice(6, 9)
RATES = slice(9, 12)
#: Indices of the state that the reference d = (x_d, y_d, z_d, psi_d) prescribes.
REFERENCE_STATE_INDEX = (0, 1, 2, 8)
#: Named groups of state coordinates (for Wasserstein estimates on part of the state).
STATE_GROUPS = {
    "position": (0, 1, 2),
    "velocity": (3, 4, 5),
    "attitude": (6, 7, 8),
    "rates": (9, 10, 11),
    "full": tuple(range(12)),
}
#: Rows of the state driven by the Brownian motion: v (3) and omega (3).
NOISE_STATE_INDEX = (3, 4, 5, 9, 10, 11)
#: The LQR weights that must be positive (the ends of the integrator chains): index -> state name.
_DETECTABLE = {i: STATE_NAMES[i] for i in REFERENCE_STATE_INDEX}


@dataclasses.dataclass(frozen=True)
class UAVConfig(Config):
    """Physical parameters of the UAV and the paper's LQR weights (Section IV)."""

    mass: float = 1.0
    """m, the UAV's mass in kg (> 0)."""
    J_x: float = 0.01
    """Moment of inertia about body x in kg m^2 (> 0)."""
    J_y: float = 0.01
    """Moment of inertia about body y in kg m^2 (> 0)."""
    J_z: float = 0.02
    """Moment of inertia about body z in kg m^2 (> 0)."""
    g: float = 9.81
    """Gravitational acceleration in m/s^2 (> 0)."""
    psi_0: float = 0.0
    """Heading psi_0 (rad) about which the model is linearized (finite)."""
    sigma_v: float = 0.1
    """Diffusion on the velocity rows of A_sigma (>= 0)."""
    sigma_eta: float = 0.1
    """Diffusion on the body-rate rows of A_sigma (>= 0); the paper names it sigma_eta."""
    Q: tuple[float, ...] = (10.0, 10.0, 100.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0)
    """Diagonal of the LQR state weight Q (12 entries, each >= 0; > 0 on the positions and the yaw, Q[0], Q[1], Q[2]
    and Q[8], the ends of the integrator chains, without which no LQR gain stabilizes them)."""
    R: tuple[float, ...] = (1.0, 0.1, 0.1, 0.1)
    """Diagonal of the LQR input weight R (4 entries, each > 0)."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        for name in ("mass", "J_x", "J_y", "J_z", "g"):
            check_positive(o, name, getattr(self, name))
        check_finite(o, "psi_0", self.psi_0)
        check_nonnegative(o, "sigma_v", self.sigma_v)
        check_nonnegative(o, "sigma_eta", self.sigma_eta)
        if len(check_sequence(o, "Q", self.Q, "of 12 weights")) != 12:
            raise _len_error(o, "Q", 12, self.Q)
        if len(check_sequence(o, "R", self.R, "of 4 weights")) != 4:
            raise _len_error(o, "R", 4, self.R)
        for i, q in enumerate(self.Q):
            check_nonnegative(o, f"Q[{i}]", q)
        for i, name in _DETECTABLE.items():
            if not self.Q[i] > 0:
                raise ConfigError(f"{o}.Q[{i}] (the weight of {name}) must be > 0: with a diagonal Q the LQR needs "
                                  f"weight on {', '.join(_DETECTABLE.values())} (Q[0], Q[1], Q[2], Q[8]) to stabilize "
                                  f"the UAV; got {self.Q[i]!r}")
        for i, r in enumerate(self.R):
            check_positive(o, f"R[{i}]", r)
        # Store as plain float tuples so configs compare and serialize predictably.
        object.__setattr__(self, "Q", tuple(float(q) for q in self.Q))
        object.__setattr__(self, "R", tuple(float(r) for r in self.R))

    @property
    def inertia(self) -> np.ndarray:
        """diag(J_x, J_y, J_z) as a vector."""
        return np.array([self.J_x, self.J_y, self.J_z])


def _len_error(owner: str, field: str, n: int, value: tuple) -> ConfigError:
    return ConfigError(f"{owner}.{field} must have exactly {n} entries, got {len(value)}")


def _unit(i: int, n: int = 12) -> np.ndarray:
    """e_i in R^n with the paper's 1-based index."""
    e = np.zeros(n)
    e[i - 1] = 1.0
    return e


def quadrotor_A_q(cfg: UAVConfig) -> np.ndarray:
    """A_q of Section IV: kinematics plus the small-angle thrust tilt A_23 about psi_0."""
    s, c, g = np.sin(cfg.psi_0), np.cos(cfg.psi_0), cfg.g
    A23 = np.array([[s * g, c * g], [-c * g, s * g]])
    block = np.zeros((9, 9))
    block[0:3, 0:3] = np.eye(3)  # p' = v
    block[3:5, 3:5] = A23  # (v_x', v_y') = A_23 (phi, theta)
    # block[5, 5] = 0: v_z' does not depend on psi
    block[6:9, 6:9] = np.eye(3)  # eta' = omega (small angles)
    A_q = np.zeros((12, 12))
    A_q[0:9, 3:12] = block
    return A_q


def quadrotor_B_q(cfg: UAVConfig) -> np.ndarray:
    """B_q = [e_6/m, e_10/J_x, e_11/J_y, e_12/J_z] of Section IV."""
    return np.stack(
        [_unit(6) / cfg.mass, _unit(10) / cfg.J_x, _unit(11) / cfg.J_y, _unit(12) / cfg.J_z], axis=1
    )


def noise_matrix(cfg: UAVConfig) -> np.ndarray:
    """A_sigma (12 x 6) of Section IV."""
    sv, se = cfg.sigma_v, cfg.sigma_eta
    return np.stack(
        [sv * _unit(4), sv * _unit(5), sv * _unit(6), se * _unit(10), se * _unit(11), se * _unit(12)], axis=1
    )
