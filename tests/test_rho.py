"""rho_a of Proposition 1 by Monte Carlo, against the closed form of a linear closed loop."""

import numpy as np
import pytest

from drsil_mj.config import ConfigError
from drsil_mj.initial_conditions import DEMO_LAW
from drsil_mj.learning.rho import estimate_rho_a
from drsil_mj.learning.train import TrainConfig, resolve_rho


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
    # each initial condition is compared with its own deterministic rollout: both start at the same state
    assert np.all(a.per_initial_condition[:, 0] == 0.0)
    assert a.value == b.value and a.value != c.value
    full = estimate_rho_a(model, expert, n_initial=4, n_noise=8, seed=0, components="state")
    assert 0 < a.value < full.value  # the position marginal's W2 is at most the state's
    assert 0.0 < a.argmax_time <= model.timing.horizon
    assert a.curve[a.t == a.argmax_time].max() == a.value == a.to_dict()["rho_a"]  # the time of the peak


def test_every_initial_condition_has_the_closed_form_law(model):
    """With the reference held, the error e = x - x_det has the same law from every initial condition (the loop is
    linear and time-invariant), so each initial condition's curve is the closed form on its own; one that was
    compared with another initial condition's deterministic rollout would start, and stay, far from it."""
    est = estimate_rho_a(model, HoldReference(), n_initial=3, n_noise=400, seed=5, components="state")
    exact = np.sqrt(closed_form_mean_square(model, model.timing.control_steps, slice(0, 12)))
    for i in range(3):
        assert est.per_initial_condition[i, 0] == 0.0
        for k in (100, 500, 1000):  # 12 %: the tolerance of the closed-form test above, per initial condition
            assert est.per_initial_condition[i, k] == pytest.approx(exact[k], rel=0.12), (i, k)


def test_a_diverged_rollout_makes_rho_a_infinite_and_is_counted(model):
    """A diverged rollout is never dropped: its initial condition's curve is infinite from the flag on, so is
    rho_a, and n_diverged counts the stochastic and the deterministic rollouts alike."""

    class RunAway:
        def act(self, s):
            a = np.zeros((s.shape[0], 4))
            a[:, 0] = 5.0  # the reference leaves at 50 m/s: past the 10 m bound within a second
            return a

    est = estimate_rho_a(model, RunAway(), n_initial=2, n_noise=3, seed=0)
    assert est.n_diverged == 2 + 2 * 3
    assert est.value == np.inf and np.isinf(est.per_initial_condition[:, -1]).all()
    assert np.isfinite(est.curve[0])  # before the flag the distances are finite (0 at t = 0)


def test_rho_L_is_rho_plus_rho_a(model, task, expert):
    """Proposition 1's triangle inequality, rho_L = rho + rho_a: with rho_a given, and with rho_a estimated under
    the expert (the same Monte Carlo as estimate_rho_a's, same seed and law)."""
    given = resolve_rho(TrainConfig(method="drs-tasil", rho=0.03, rho_a=0.02), model, task, expert, 0)
    assert given["rho_L"] == pytest.approx(0.05, abs=1e-15) and given["rho_a_source"] == "config"
    cfg = TrainConfig(method="drs-tasil", rho=0.03, rho_a_initial=2, rho_a_noise=4)
    est = resolve_rho(cfg, model, task, expert, 7)
    rho_a = estimate_rho_a(model, expert, task=task, law=DEMO_LAW, n_initial=2, n_noise=4, seed=7,
                           components=cfg.rho_a_components).value
    assert est["rho_a"] == rho_a > 0 and est["rho_L"] == 0.03 + rho_a


def test_bad_arguments(model, expert):
    with pytest.raises(ConfigError, match="components"):
        estimate_rho_a(model, expert, components="velocity")
    with pytest.raises(ConfigError, match="n_noise"):
        estimate_rho_a(model, expert, n_noise=0)
