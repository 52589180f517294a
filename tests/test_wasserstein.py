"""The exact empirical W2 estimator against the Gaussian closed form."""

import numpy as np
import pytest

from drsil_mj.evaluation.wasserstein import empirical_w2, gaussian_w2


def test_gaussian_closed_form_special_cases():
    S = np.array([[0.04, 0.01], [0.01, 0.02]])
    assert gaussian_w2([0, 0], S, [0.3, -0.4], S) == pytest.approx(0.5, rel=1e-9)  # pure translation
    # Scalars: W2 = sqrt((m1 - m2)^2 + (s1 - s2)^2).
    assert gaussian_w2([1.0], np.array([[4.0]]), [0.0], np.array([[1.0]])) == pytest.approx(np.sqrt(2.0))


def test_empirical_estimate_matches_closed_form_within_sampling_error():
    rng = np.random.default_rng(0)
    m1, m2 = np.array([0.0, 0.0]), np.array([0.3, -0.1])
    S1 = np.array([[0.04, 0.01], [0.01, 0.02]])
    S2 = np.array([[0.09, -0.02], [-0.02, 0.03]])
    ref = gaussian_w2(m1, S1, m2, S2)
    n = 1000
    X, X2 = rng.multivariate_normal(m1, S1, n), rng.multivariate_normal(m1, S1, n)
    Y, Y2 = rng.multivariate_normal(m2, S2, n), rng.multivariate_normal(m2, S2, n)
    est = empirical_w2(X, Y)
    # Sampling error, by the triangle inequality: |W2(X, Y) - W2(mu, nu)| <= W2(X, mu) + W2(Y, nu), and
    # each of those is estimated (conservatively) by the distance between two independent samples.
    tol = empirical_w2(X, X2) + empirical_w2(Y, Y2)
    assert abs(est - ref) <= tol, (est, ref, tol)
    assert tol < 0.25 * ref  # and that bound is small at n = 1000 in 2-D (measured: 0.071 vs W2 = 0.348)


def test_identical_samples_and_translation_are_exact():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(50, 3))
    assert empirical_w2(X, X) == pytest.approx(0.0, abs=1e-12)
    shift = np.array([0.1, -0.2, 0.3])
    assert empirical_w2(X, X + shift) == pytest.approx(np.linalg.norm(shift), rel=1e-9)


def test_bad_inputs_and_unconverged_solver():
    with pytest.raises(ValueError, match="same d"):
        empirical_w2(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        empirical_w2(np.full((3, 2), np.nan), np.zeros((3, 2)))
    rng = np.random.default_rng(2)
    with pytest.raises(RuntimeError, match="optimality"):
        empirical_w2(rng.normal(size=(200, 2)), rng.normal(size=(200, 2)), num_itermax=5)
