"""The low-level LQR loop (paper, Section IV): u = -K x + L d.

K is the continuous-time LQR gain of (A_q, B_q) with the paper's Q, R, computed
with python-control. The reference gain is L = K S, where S (12 x 4) places the
reference d = (x_d, y_d, z_d, psi_d) into the position and yaw entries of the
state, so that x = S d is the closed loop's equilibrium (A_q S = 0). Closing the
loop gives the paper's A_mu = A_q - B_q K and B_c = B_q L (eq. 1).
"""

from __future__ import annotations

import numpy as np

from ..plant.uav import REFERENCE_STATE_INDEX

__all__ = ["lqr_gain", "reference_selector"]


def lqr_gain(A_q: np.ndarray, B_q: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Continuous-time LQR gain K (4 x 12) by ``control.lqr``."""
    import control  # here, not at the top: it imports matplotlib and scipy.signal (seconds), which a settings
    # check before any work (a verb refusing a --set) does not need

    K, _, _ = control.lqr(A_q, B_q, Q, R)
    return np.asarray(K, dtype=float)


def reference_selector() -> np.ndarray:
    """S (12 x 4): d -> the state whose position is (x_d, y_d, z_d) and yaw psi_d."""
    S = np.zeros((12, 4))
    for j, i in enumerate(REFERENCE_STATE_INDEX):
        S[i, j] = 1.0
    return S
