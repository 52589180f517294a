"""The Monte Carlo estimate of the L1-DRAC bound rho."""

import pytest

from drsil_mj.config import ConfigError
from drsil_mj.evaluation.l1_bound import RhoConfig, estimate_rho


@pytest.fixture(scope="module")
def estimate(model, expert, task):
    return estimate_rho(model, expert, task=task, config=RhoConfig(n_samples=120, n_initial=2, every=2,
                                                                   n_bootstrap=20), seed=1)


def test_l1_shrinks_the_wasserstein_bound(estimate):
    print(f"rho_hat = {estimate.rho:.4f} {estimate.ci95}, without L1 {estimate.rho_without_l1:.4f}, "
          f"floor {estimate.floor:.4f}")
    assert estimate.rho < 0.75 * estimate.rho_without_l1
    assert estimate.floor < estimate.rho  # the estimate stands above the estimator's floor
    lo, hi = estimate.ci95
    # The estimate is biased upward at finite sample size; the interval is for the true rho.
    assert lo <= estimate.rho_bias_corrected <= hi and hi > lo and lo <= estimate.rho
    assert estimate.diverged == 0


def test_curves_have_one_point_per_compared_tick(estimate, model):
    assert estimate.curves.shape == (2, model.timing.planner_steps // 2)
    assert estimate.curves[:, 0] == pytest.approx(0.0, abs=1e-12)  # same initial condition at t = 0
    d = estimate.to_dict()
    assert d["coordinates"] == "position" and len(d["t"]) == estimate.curves.shape[1]


def test_bad_config():
    with pytest.raises(ConfigError, match="n_samples"):
        RhoConfig(n_samples=1)
    with pytest.raises(ConfigError, match="coordinates"):
        RhoConfig(coordinates="positions")
