"""rho_a of Proposition 1 by Monte Carlo, against the closed form of a linear closed loop."""

import numpy as np
import pytest

from drsil_mj.config import ConfigError
from drsil_mj.learning.rho import estimate_rho_a


class HoldReference:
    """Delta d = 0: the reference stays at d_0, so the nominal closed loop is linear (A, B, A_sigma)."""

    def act(self, s: np.ndarray) -> np.ndarray:
        return np.zeros((s.shape[0], 4))


def closed_form_mean_square(model, steps: int, sl: slice) -> np.ndarray:
    """E||e_k||^2 over the entries ``sl``, e_{k+1} = A e_k + A_sigma dw, dw ~ N(0, dt I), e_0 = 0."""
    A, G, dt = model.A, model.A_sigma, model.dt
    cov = np.zeros((12, 12))
    out = [0.0]
    for _ in range(steps):
        cov = A @ cov @ A.T + dt * G @ G.T
        out.append(np.trace(cov[sl, sl]))
    return np.array(out)


@pytest.mark.parametrize("components, sl", [("state", slice(0, 12)), ("position", slice(0, 3))])
def test_monte_carlo_matches_the_closed_form_in_the_distance_convention(model, components, sl):
    n_noise = 400
    est = estimate_rho_a(model, HoldReference(), n_initial=1, n_noise=n_noise, seed=3, components=components)
    K = model.timing.control_steps
    exact = np.sqrt(closed_form_mean_square(model, K, sl))  # W2 to the Dirac: sqrt(E||e||^2)
    assert est.curve.shape == est.t.shape == (K + 1,) and est.curve[0] == 0.0
    # 400 paths: the mean square has a relative standard error <= sqrt(2 / 400) = 7%, its root half
    # of that; 12% is more than 3 of those standard errors
    for k in (10, 100, 500, 1000, K):
        assert est.curve[k] == pytest.approx(exact[k], rel=0.12), k
    assert est.value == pytest.approx(exact.max(), rel=0.12)
    assert est.value == est.curve.max() and est.n_diverged == 0
    assert est.to_dict()["convention"].startswith("W2 distance")


def test_worst_initial_condition_and_determinism(model, expert):
    a = estimate_rho_a(model, expert, n_initial=4, n_noise=8, seed=0, components="position")
    b = estimate_rho_a(model, expert, n_initial=4, n_noise=8, seed=0, components="position")
    c = estimate_rho_a(model, expert, n_initial=4, n_noise=8, seed=1, components="position")
    assert a.per_initial_condition.shape == (4, model.timing.control_steps + 1)
    np.testing.assert_array_equal(a.curve, a.per_initial_condition.max(0))
    assert a.value == b.value and a.value != c.value
    full = estimate_rho_a(model, expert, n_initial=4, n_noise=8, seed=0, components="state")
    assert 0 < a.value < full.value  # the position marginal's W2 is at most the state's
    assert 0.0 < a.argmax_time <= model.timing.horizon


def test_bad_arguments(model, expert):
    with pytest.raises(ConfigError, match="components"):
        estimate_rho_a(model, expert, components="velocity")
    with pytest.raises(ConfigError, match="n_noise"):
        estimate_rho_a(model, expert, n_noise=0)
