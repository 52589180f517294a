"""The Monte Carlo estimate of the L1-DRAC bound rho."""

import numpy as np
import pytest

from drsil_mj.config import ConfigError
from drsil_mj.control.l1_drac import L1Config
from drsil_mj.evaluation.l1_bound import RhoConfig, RhoDiverged, RhoDivergenceWarning, estimate_rho
from drsil_mj.evaluation.wasserstein import empirical_w2
from drsil_mj.initial_conditions import EVAL_LAW, sample_initial_conditions
from drsil_mj.plant.uncertainty import UncertaintyConfig
from drsil_mj.rollout import rollout


@pytest.fixture(scope="module")
def estimate(model, expert, task):
    return estimate_rho(model, expert, task=task, config=RhoConfig(n_samples=120, n_initial=2, every=2,
                                                                   n_bootstrap=20), seed=1)


def test_l1_shrinks_the_wasserstein_bound(estimate):
    print(f"rho_hat = {estimate.rho:.4f} {estimate.ci95}, without L1 {estimate.rho_without_l1:.4f}, "
          f"floor {estimate.floor:.4f}")
    assert estimate.rho < 0.75 * estimate.rho_without_l1
    assert estimate.floor < estimate.rho  # the estimate stands above the estimator's floor
    # The floor compares two independent 120-sample clouds of the nominal law: never zero (measured 0.0098,
    # 23 % of rho; a floor computed from one cloud against itself would be 0).
    assert estimate.floor > 0.1 * estimate.rho
    lo, hi = estimate.ci95
    # Consistency of the basic bootstrap (by its construction: the bias-corrected estimate lies inside its
    # interval, which does not lie above the upward-biased estimate); its statistics are checked below.
    assert lo <= estimate.rho_bias_corrected <= hi and hi > lo and lo <= estimate.rho
    assert estimate.diverged == 0


def test_the_interval_narrows_like_one_over_root_n(model, expert, task):
    """Four times the samples halve the bootstrap interval, as a sampling interval should (measured: 0.0121
    at n = 60, 0.0063 at n = 240, ratio 0.52; the bounds allow for the 20 replicates' own noise)."""
    widths = []
    for n in (60, 240):
        lo, hi = estimate_rho(model, expert, task=task, seed=1,
                              config=RhoConfig(n_samples=n, n_initial=1, every=2, n_bootstrap=20)).ci95
        widths.append(hi - lo)
    assert 0.35 < widths[1] / widths[0] < 0.75, widths


def test_curves_have_one_point_per_compared_tick(estimate, model):
    assert estimate.curves.shape == (2, model.timing.planner_steps // 2)
    assert estimate.curves[:, 0] == pytest.approx(0.0, abs=1e-12)  # same initial condition at t = 0
    d = estimate.to_dict()
    assert d["coordinates"] == "position" and len(d["t"]) == estimate.curves.shape[1]
    # rho is the maximum over the initial conditions and the compared ticks, with and without L1-DRAC
    assert estimate.rho == estimate.curves.max() and estimate.rho_without_l1 == estimate.curves_without_l1.max()


class _HoldReference:
    """Delta d = 0: the loop is linear and time-invariant, so every initial condition's W2 curve has one law."""

    def act(self, s):
        return np.zeros((s.shape[0], 4))


def test_each_initial_condition_draws_its_own_noise(model, task):
    """With the reference held, the distance does not depend on the initial condition: two initial conditions
    that shared their noise streams would give the same curve to rounding (measured 2e-15); their own streams
    give curves that differ by the sampling error (measured 4.8e-3)."""
    est = estimate_rho(model, _HoldReference(), task=task, seed=1,
                       config=RhoConfig(n_samples=30, n_initial=2, every=5, n_bootstrap=0))
    assert np.abs(est.curves[0] - est.curves[1]).max() > 1e-6


def test_the_floor_is_the_largest_over_the_initial_conditions(model, task):
    """Like rho, the estimator's floor must hold for every initial condition: it is their maximum, so drawing one
    more initial condition never lowers it (initial condition i's draws depend on i alone). Measured: 0.01083,
    0.01083 and 0.01124 for 1, 2 and 3 initial conditions (the second's floor is below the first's)."""
    floors = [estimate_rho(model, _HoldReference(), task=task, seed=1,
                           config=RhoConfig(n_samples=30, n_initial=k, every=5, n_bootstrap=0)).floor
              for k in (1, 2, 3)]
    assert floors[0] <= floors[1] <= floors[2] and floors[0] < floors[2], floors


def test_bad_config():
    with pytest.raises(ConfigError, match="n_samples"):
        RhoConfig(n_samples=1)
    with pytest.raises(ConfigError, match="coordinates"):
        RhoConfig(coordinates="positions")


def test_fixed_realizations_estimate_the_papers_law_for_one_H_mu(model, expert, task):
    """realizations = k: each true-system cloud holds one epistemic realization fixed (the paper's law, over the
    noise alone), k of them per initial condition. Its phase then does not average out over the cloud, so the
    distance is larger (measured with the expert: 0.102 against 0.046 over the mixture)."""
    sizes = dict(n_samples=60, n_initial=2, every=2, n_bootstrap=0)
    mixture = estimate_rho(model, expert, task=task, seed=1, config=RhoConfig(**sizes))
    fixed = estimate_rho(model, expert, task=task, seed=1, config=RhoConfig(**sizes, realizations=3))
    assert fixed.curves.shape == (2 * 3, mixture.curves.shape[1]) and fixed.to_dict()["realizations"] == 3
    assert fixed.rho > 1.5 * mixture.rho
    assert fixed.rho < 0.75 * fixed.rho_without_l1  # L1-DRAC shrinks it as well
    assert fixed.floor == mixture.floor  # the same nominal clouds
    with pytest.raises(ConfigError, match="realizations"):
        estimate_rho(model, expert, task=task, uncertainty=UncertaintyConfig.aleatoric_only(),
                     config=RhoConfig(**sizes, realizations=2))
    with pytest.raises(ConfigError, match="realizations"):
        RhoConfig(realizations=-1)


class _Runaway:
    """The reference of the rollouts ``rows`` runs away (they diverge within a few seconds); the others hover."""

    def __init__(self, rows):
        self.rows = rows

    def act(self, s):
        a = np.zeros((s.shape[0], 4))
        a[self.rows, 0] = 5.0
        return a


def test_diverged_rollouts_are_warned_about_and_a_cloud_with_none_left_is_refused(model, task):
    """Rollouts that leave the bounds cannot enter an empirical W2: the estimate is over the bounded ones, and says
    so (it was silent: only calibration.json's "diverged" count told); with fewer than two left it is refused
    with the count and the system (it was a shape error from the W2 solver)."""
    cfg = RhoConfig(n_samples=4, n_initial=1, every=2, n_bootstrap=0)
    with pytest.warns(RhoDivergenceWarning, match=r"rollouts of the rho Monte Carlo diverged \(2 of 8 of the "
                                                  r"nominal system, 1 of 4 of the true system under L1-DRAC, 1 of 4 "
                                                  r"of the true system without L1-DRAC, plant linear\)"):
        est = estimate_rho(model, _Runaway(0), task=task, seed=0, config=cfg)
    assert est.diverged == 4 and np.isfinite(est.rho)
    # the estimate is the largest W2 over the compared ticks between the clouds of the bounded rollouts alone
    # (a diverged rollout's record goes on, parked at its start, so it would otherwise enter them unnoticed)
    xi = sample_initial_conditions(EVAL_LAW, task, 1, 0, "calibrate")[0]

    def bounded_cloud(**kw):
        tr = rollout(model, _Runaway(0), np.repeat(xi, 4, axis=0), seed=0, **kw)
        return tr.s[~tr.diverged][:, ::2, :3]  # every 2nd tick, position

    nominal = bounded_cloud(uncertainty=UncertaintyConfig.aleatoric_only(), purpose="calibrate_nominal")
    true = bounded_cloud(uncertainty=UncertaintyConfig(), l1=L1Config(), purpose="calibrate")
    assert len(nominal) == len(true) == 3
    assert est.rho == pytest.approx(max(empirical_w2(true[:, j], nominal[:, j]) for j in range(true.shape[1])),
                                    rel=1e-12)
    # and the floor the largest over the ticks between the nominal cloud and a second, independent one
    floor_cloud = bounded_cloud(uncertainty=UncertaintyConfig.aleatoric_only(), purpose="calibrate_floor")
    assert est.floor == pytest.approx(max(empirical_w2(floor_cloud[:, j], nominal[:, j])
                                          for j in range(nominal.shape[1])), rel=1e-12)

    with pytest.raises(RhoDiverged, match=r"4 of 4 rollouts of the nominal system diverged \(plant linear"):
        estimate_rho(model, _Runaway(slice(None)), task=task, seed=0, config=cfg)
    with pytest.raises(RhoDiverged, match=r"3 of 4 rollouts of the nominal system diverged"):  # one is not a cloud
        estimate_rho(model, _Runaway(slice(1, None)), task=task, seed=0, config=cfg)


def test_the_interval_is_the_basic_bootstrap_of_the_largest_curve_points(monkeypatch, task):
    """On synthetic clouds (the rollouts replaced by Gaussian samples whose distance grows with t), the interval is
    the documented basic bootstrap, replicate for replicate: each replicate resamples the two clouds of every
    initial condition independently (the L1 cloud's indices, then the nominal's) from the stream
    generator(seed, "calibrate", KEYS["rho_bootstrap"]) and takes the max W2 over the bootstrap_times largest
    points of each curve; ci95 = (2 rho - q97.5, 2 rho - q2.5) of the replicates, rho_bias_corrected = 2 rho -
    their mean."""
    from drsil_mj.evaluation import l1_bound
    from drsil_mj.seeding import KEYS, generator

    T, n, made = 6, 25, {}

    def fake_clouds(model, planner, xi, n_samples, *, seed, l1, what, **_):
        shift = 0.0 if what == "the nominal system" else 0.05 if l1 is not None else 0.1
        cloud = np.random.default_rng([seed, len(made.get(seed, []))]).normal(0.0, 0.1, (n_samples, T, 2))
        made.setdefault(seed, []).append(cloud + shift * np.arange(T)[None, :, None])
        return made[seed][-1], 0, 0.1 * np.arange(T)

    monkeypatch.setattr(l1_bound, "_clouds", fake_clouds)
    est = estimate_rho(None, None, task=task, seed=4, config=RhoConfig(n_samples=n, n_initial=2, n_bootstrap=40,
                                                                       bootstrap_times=2))
    # per initial condition (seed 4000 + i) the clouds in call order: nominal, floor, under L1-DRAC, without
    pairs = [(made[s][2], made[s][0]) for s in (4000, 4001)]
    curves = np.array([[empirical_w2(a[:, j], b[:, j]) for j in range(T)] for a, b in pairs])
    assert est.rho == curves.max()
    rng, tops, boot = generator(4, "calibrate", KEYS["rho_bootstrap"]), [np.argsort(c)[-2:] for c in curves], []
    for _ in range(40):
        best = 0.0
        for (a, b), top in zip(pairs, tops):
            ia, ib = rng.integers(0, n, n), rng.integers(0, n, n)
            best = max([best] + [empirical_w2(a[ia, j], b[ib, j]) for j in top])
        boot.append(best)
    q_lo, q_hi = np.percentile(boot, [2.5, 97.5])
    assert est.ci95 == pytest.approx((2 * est.rho - q_hi, 2 * est.rho - q_lo), rel=1e-12)
    assert est.rho_bias_corrected == pytest.approx(2 * est.rho - np.mean(boot), rel=1e-12)
    assert est.ci95[0] > 0 and est.rho_bias_corrected > 0  # the clamps at 0 do not act here


def test_the_interval_of_identical_laws_is_zero(monkeypatch, task):
    """Every cloud the same sample: rho = 0, and the resampled distances are all >= 0, so the basic interval's
    2 rho - q would be negative at both ends. A distance is never negative: the interval is (0, 0), with the
    bias-corrected estimate inside it (the upper end was left unclamped, below the corrected estimate)."""
    from drsil_mj.evaluation import l1_bound

    cloud = np.random.default_rng(0).normal(0.0, 0.1, (60, 4, 2))
    monkeypatch.setattr(l1_bound, "_clouds", lambda *a, **k: (cloud, 0, 0.1 * np.arange(4)))
    est = estimate_rho(None, None, task=task, config=RhoConfig(n_samples=60, n_initial=1, n_bootstrap=50))
    assert est.rho == pytest.approx(0.0, abs=1e-8)  # the exact transport of a sample onto itself, up to rounding
    assert est.ci95 == (0.0, 0.0) and est.rho_bias_corrected == 0.0
