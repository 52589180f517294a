"""The 2-Wasserstein distance: exact empirical estimator and the Gaussian closed form.

``empirical_w2(X, Y)`` solves the optimal-transport problem between the two empirical
measures (uniform weights, squared Euclidean cost) exactly with POT's network simplex
(``ot.emd2``) and returns W2 (the distance, not its square). The solver's status is
checked: if it stops before optimality (it can, on large problems, at ``numItermax``) the
estimate would be wrong, so that is an error, never a silent number.

Sampling error. The empirical estimate converges to W2 of the underlying laws as the
sample size n grows, but slowly in high dimension d: between two samples of one law it is
not zero but of order n^{-1/d} times the law's spread (plus n^{-1/2} fluctuations). In
d = 2 with n = 1000, on the Gaussians of tests/test_wasserstein.py (W2 = 0.35, spreads 0.24 and
0.35), the estimate has a standard deviation of 0.010 (3 %) and a bias of +0.002 (40 seeds);
for the 12-dimensional UAV state, :func:`drsil_mj.evaluation.l1_bound.estimate_rho` reports
the estimator's floor (two independent samples of the same nominal law) beside its
estimate, so that the bound is read against it.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.linalg

__all__ = ["empirical_w2", "gaussian_w2"]


def empirical_w2(X: np.ndarray, Y: np.ndarray, num_itermax: int = 1_000_000) -> float:
    """W2 between the empirical measures of X (n, d) and Y (m, d)."""
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    if X.ndim != 2 or Y.ndim != 2 or X.shape[1] != Y.shape[1] or len(X) == 0 or len(Y) == 0:
        raise ValueError(f"empirical_w2 needs samples (n, d) and (m, d) with the same d, got {X.shape}, {Y.shape}")
    if not (np.isfinite(X).all() and np.isfinite(Y).all()):
        raise ValueError("empirical_w2 needs finite samples (a diverged rollout has no place in a W2 estimate)")
    import ot  # POT, here and not at the top: its import (over a second) is not needed by a settings check

    a = np.full(len(X), 1.0 / len(X))
    b = np.full(len(Y), 1.0 / len(Y))
    M = ot.dist(X, Y, metric="sqeuclidean")
    with warnings.catch_warnings():  # the status is checked below and raised as an error
        warnings.simplefilter("ignore", UserWarning)
        cost, log = ot.emd2(a, b, M, numItermax=num_itermax, log=True)
    if log.get("result_code") != 1:
        raise RuntimeError(f"optimal transport did not reach optimality ({log.get('warning')}); "
                           f"raise num_itermax (now {num_itermax}) or use fewer samples")
    return float(np.sqrt(max(cost, 0.0)))


def gaussian_w2(m1: np.ndarray, S1: np.ndarray, m2: np.ndarray, S2: np.ndarray) -> float:
    """Closed form W2 between N(m1, S1) and N(m2, S2):
    W2^2 = ||m1 - m2||^2 + tr(S1 + S2 - 2 (S2^{1/2} S1 S2^{1/2})^{1/2})."""
    r2 = scipy.linalg.sqrtm(S2)
    cross = scipy.linalg.sqrtm(r2 @ S1 @ r2)
    w2 = float(np.sum((np.asarray(m1) - np.asarray(m2)) ** 2) + np.trace(S1 + S2 - 2 * np.real(cross)))
    return float(np.sqrt(max(w2, 0.0)))
