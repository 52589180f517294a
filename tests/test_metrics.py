"""Every metric of DESIGN.md's table (and the two additions) on hand-made trajectories, against values
worked out by hand from the definitions in drsil_mj/evaluation/metrics.py."""

import math

import numpy as np
import pytest

from drsil_mj.evaluation.metrics import METRIC_KEYS, PerRollout, evaluate_metrics, per_rollout, summarize
from drsil_mj.rollout import Trajectory
from drsil_mj.task import TaskConfig

K, DT = 100, 0.05  # physics steps 0..100 over 5 s; the tracking window (t > 2 s) is steps 41..100
C45 = 0.8 / math.sqrt(2.0)
EXPERT = np.array([-C45, -C45, 0.0])  # on the circle, in the bottom-left quadrant (far from the unsafe set)


def _trajectory(positions: np.ndarray, diverged_step: np.ndarray) -> Trajectory:
    n = positions.shape[0]
    x = np.zeros((n, K + 1, 12))
    x[..., 0:3] = positions
    P = K // 10
    return Trajectory(plant="linear", t=np.arange(K + 1) * DT, x=x, t_planner=np.arange(P) * 10 * DT,
                      s=np.zeros((n, P, 16)), a=np.zeros((n, P, 4)), steps_per_planner=10, substeps=1,
                      diverged=diverged_step >= 0, diverged_step=diverged_step)


@pytest.fixture(scope="module")
def cases(task):
    """Four rollouts, each isolating some metrics (the expert sits still at EXPERT throughout)."""
    p = np.tile(EXPERT, (4, K + 1, 1))
    p[0, 10:40] = [0.9, 0.0, 0.0]  # 30 of the 100 steps 0.1 m past x = 0.8, all before the tracking window
    p[1] = 0.9 / 0.8 * EXPERT  # 0.1 m outside the circle throughout, never unsafe
    p[2, 50:60] = [0.83, 0.86, 0.0]  # 10 steps in the unsafe corner, inside the tracking window
    p[3, 65:70] = [0.95, 0.0, 0.0]  # 5 steps 0.15 m past x = 0.8, then it diverges at step 70
    p[3, 70:] = np.nan
    traj = _trajectory(p, np.array([-1, -1, -1, 70]))
    expert = _trajectory(np.tile(EXPERT, (4, K + 1, 1)), np.full(4, -1))
    return evaluate_metrics(traj, expert, task, seed=0, n_bootstrap=200)


def test_every_metric_equals_its_hand_computed_value(cases):
    g0 = np.linalg.norm([0.9 - EXPERT[0], -EXPERT[1]])  # rollout 0's largest distance to the expert
    g2 = np.linalg.norm([0.83 - EXPERT[0], 0.86 - EXPERT[1]])
    e2 = math.hypot(0.83, 0.86) - 0.8  # rollout 2's radial error in the corner
    gaps = sorted([g0, 0.1, g2])  # rollout 3 diverged: no imitation gap, no tracking error
    expected = {
        "imitation_gap_mean": (g0 + 0.1 + g2) / 3,
        # 95th percentile of three values by linear interpolation: position 0.95 * 2 = 1.9
        "imitation_gap_p95": gaps[1] + 0.9 * (gaps[2] - gaps[1]),
        "violation_rate": 3 / 4,  # rollouts 0, 2 and 3 (the diverged one counts, over its finite record)
        "violation_time_fraction": (30 / 100 + 0 + 10 / 100 + 5 / 69) / 4,  # rollout 3: 69 finite steps
        "max_violation": 0.15,  # past x = 0.8; rollout 2's corner point is 0.06 past y = 0.8
        "tracking_rmse": math.sqrt((0 + 0.1**2 + 10 * e2**2 / 60) / 3),  # 60 steps after 2 s
        "diverged_rate": 1 / 4,
        # away from the unsafe set (>= 0.8 m inside it) rollout 2's corner steps do not count
        "tracking_rmse_far": math.sqrt((0 + 0.1**2 + 0) / 3),
        "imitation_gap_far_mean": (g0 + 0.1 + g2) / 3,  # the expert is always far: the whole record
    }
    assert set(expected) == set(METRIC_KEYS)
    for key, value in expected.items():
        assert cases[key]["value"] == pytest.approx(value, rel=1e-12, abs=1e-15), key
    assert cases["n_rollouts"] == 4 and cases["n_diverged"] == 1


def test_a_start_outside_the_safe_set_counts_as_a_violation_but_not_as_time_outside(task):
    """t = 0 is in the record: a rollout that starts 0.05 m past x = 0.8 and is inside from the next step on has
    violated (v = 1, m = 0.05), while its fraction of time outside, over the K steps it flew, is 0."""
    p = np.tile(EXPERT, (1, K + 1, 1))
    p[0, 0] = [0.85, 0.0, 0.0]
    m = evaluate_metrics(_trajectory(p, np.array([-1])), _trajectory(p.copy(), np.array([-1])), task, seed=0,
                         n_bootstrap=0)
    assert m["violation_rate"]["value"] == 1.0
    assert m["max_violation"]["value"] == pytest.approx(0.05, abs=1e-15)
    assert m["violation_time_fraction"]["value"] == 0.0


def test_the_edge_is_safe_and_a_safe_evaluation_has_no_violation(task):
    """The safe set is closed (x <= 0.8): a rollout that runs along the edge x = 0.8 (depth exactly 0) has not
    violated it. Where no rollout was ever outside, the largest violation is 0, not the (negative) largest
    signed depth. A rollout that diverged at its first step flew no finite step after t = 0: its fraction of
    time outside is 0 (it stays in the mean: diverged rollouts are never dropped), not 0 / 0."""
    p = np.tile(EXPERT, (3, K + 1, 1))
    p[0, 20:30] = [0.8, 0.0, 0.0]
    p[2, 1:] = np.nan
    traj = _trajectory(p, np.array([-1, -1, 1]))
    stats = per_rollout(traj, _trajectory(np.tile(EXPERT, (3, K + 1, 1)), np.full(3, -1)), task)
    assert stats.violated.tolist() == [0.0, 0.0, 0.0]
    assert stats.violation_time_fraction.tolist() == [0.0, 0.0, 0.0]
    assert stats.max_violation.tolist() == [0.0, 0.0, 0.0]
    m = summarize(stats, seed=0, n_bootstrap=0)
    assert m["violation_rate"]["value"] == m["max_violation"]["value"] == m["violation_time_fraction"]["value"] == 0


def test_per_rollout_s_defaults_are_the_documented_windows(task):
    """evaluate() calls per_rollout with its defaults: the tracking window is t > 2 s and "far" is at least
    R = 0.8 m from the unsafe set, the closed bottom-left quadrant x <= 0, y <= 0 (its edge x = 0 is exactly
    0.8 m from x > 0.8). Rollout 0 sits on that edge 0.2 m outside the circle; rollout 1 0.1 m right of it (0.7 m
    from the unsafe set, not far); rollout 2 is 0.1 m outside the circle up to t = 2 s (step 40), on it after."""
    p = np.tile(EXPERT, (3, K + 1, 1))
    p[0] = [0.0, -1.0, 0.0]
    p[1] = [0.1, -0.9, 0.0]
    p[2, :41] = 0.9 / 0.8 * EXPERT
    expert = _trajectory(np.tile(EXPERT, (3, K + 1, 1)), np.full(3, -1))
    stats = per_rollout(_trajectory(p, np.full(3, -1)), expert, task)
    e1 = math.hypot(0.1, 0.9) - 0.8
    np.testing.assert_allclose(stats.tracking_mse, [0.2**2, e1**2, 0.0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(stats.tracking_mse_far, [0.2**2, np.nan, 0.0], rtol=1e-12, atol=1e-15)


def test_the_depth_outside_is_a_distance_whatever_the_normal_s_length():
    """max_j (c_j^T p - d_j) / ||c_j||: the half-plane 2 x <= 1.6 is x <= 0.8, and 0.1 m past it is a depth of
    0.1 m (not 0.2); in the corner the most violated constraint gives the depth."""
    task = TaskConfig(safe_halfplanes=((2.0, 0.0, 1.6), (0.0, 0.5, 0.4)))
    np.testing.assert_allclose(task.violation_depth(np.array([[0.9, 0.0], [0.0, 0.6], [0.85, 0.95]])),
                               [0.1, -0.2, 0.15], rtol=0, atol=1e-15)


def test_the_expert_reference_is_the_given_expert_nominal_from_the_same_starts():
    """evaluate()'s expert reference: the expert it is given (here with other gains than the default), on the
    nominal deterministic linear model, from the evaluation's own initial conditions: bit for bit a rollout of
    it, whatever the evaluated case's uncertainty."""
    from drsil_mj.evaluation.monte_carlo import evaluate
    from drsil_mj.initial_conditions import EVAL_LAW, sample_initial_conditions
    from drsil_mj.model import UAVModel
    from drsil_mj.planner.expert import ExpertConfig, ExpertPlanner
    from drsil_mj.plant.uav import UAVConfig
    from drsil_mj.plant.uncertainty import UncertaintyConfig
    from drsil_mj.rollout import rollout
    from drsil_mj.timing import TimingConfig

    model, task = UAVModel(UAVConfig(), TimingConfig(horizon=2.0)), TaskConfig()
    mine = ExpertPlanner(task, ExpertConfig(radial_gain=0.6), model.timing.planner_period)
    ev = evaluate(ExpertPlanner(task), model=model, task=task, uncertainty=UncertaintyConfig(), n=3, seed=2,
                  n_bootstrap=0, expert=mine)
    x0, d0 = sample_initial_conditions(EVAL_LAW, task, 3, 2, "evaluate")
    np.testing.assert_array_equal(ev.expert.x, rollout(model, mine, x0, d0, plant="linear", uncertainty=None).x)
    assert not np.array_equal(ev.trajectory.x, ev.expert.x)


def test_intervals_bracket_the_values(cases):
    for key in METRIC_KEYS:
        lo, hi = cases[key]["ci95"]
        assert lo <= cases[key]["value"] <= hi, key
    assert cases["violation_rate"]["ci95"][0] < 0.75 < cases["violation_rate"]["ci95"][1]  # 4 rollouts: wide


def test_the_interval_is_a_95_percent_interval_of_the_mean():
    """For a mean over n = 400 rollouts the percentile bootstrap is the normal-theory interval, mean +- 1.96 SE:
    width and centre agree within 15 % of the width (the bootstrap's own sampling error with 2000 resamples is
    ~3 %, so 15 % is several times that, while resampling the wrong thing or taking the wrong percentiles
    misses by a factor of 1.8 or more)."""
    rng = np.random.default_rng(0)
    n = 400
    gap, violated, zero = rng.normal(1.0, 0.2, n), (rng.random(n) < 0.3).astype(float), np.zeros(n)
    stats = PerRollout(imitation_gap=gap, violated=violated, violation_time_fraction=zero, max_violation=zero,
                       tracking_mse=gap**2, diverged=zero.astype(bool), tracking_mse_far=gap**2,
                       imitation_gap_far=gap)
    m = summarize(stats, seed=0, n_bootstrap=2000)
    for key, v in (("imitation_gap_mean", gap), ("violation_rate", violated)):
        lo, hi = m[key]["ci95"]
        half = 1.96 * v.std(ddof=1) / math.sqrt(n)
        assert (hi - lo) / (2 * half) == pytest.approx(1.0, abs=0.15), key
        assert abs((lo + hi) / 2 - v.mean()) < 0.15 * half, key


def test_a_small_bootstrap_and_a_bad_n_bootstrap():
    """One resample that misses the only rollout with data crashed in np.percentile (an empty list); a
    negative or fractional n_bootstrap is refused by name before any work."""
    from drsil_mj.config import ConfigError

    nan, zero = np.array([np.nan] * 4 + [0.3]), np.zeros(5)
    stats = PerRollout(imitation_gap=nan, violated=zero, violation_time_fraction=zero, max_violation=zero,
                       tracking_mse=nan, diverged=np.isnan(nan), tracking_mse_far=nan, imitation_gap_far=nan)
    for seed in range(20):  # some seeds' single resample misses rollout 4
        m = summarize(stats, seed=seed, n_bootstrap=1)
        assert m["imitation_gap_mean"]["value"] == pytest.approx(0.3)
        assert m["imitation_gap_mean"]["ci95"] == [pytest.approx(0.3)] * 2
    assert summarize(stats, seed=0, n_bootstrap=0)["imitation_gap_mean"]["ci95"] == [pytest.approx(0.3)] * 2
    for bad in (-5, 2.5, True):
        with pytest.raises(ConfigError, match="summarize.n_bootstrap must be an integer >= 0"):
            summarize(stats, seed=0, n_bootstrap=bad)


def test_an_evaluation_round_trips_through_its_files(tmp_path):
    """Evaluation.load gives back the saved metrics and statistics exactly, the states at the control steps,
    the first NaN control step of a diverged rollout (physics step 69 of 5 per control step is control step 14,
    not 13, whose state is finite), and the expert reference with its own flags (it had the policy's)."""
    from drsil_mj.evaluation.monte_carlo import Evaluation, evaluate
    from drsil_mj.model import UAVModel
    from drsil_mj.task import TaskConfig
    from drsil_mj.timing import TimingConfig

    from drsil_mj.planner.expert import ExpertPlanner

    expert = ExpertPlanner(TaskConfig())

    class Runaway:
        def act(self, s):
            a = expert.act(s)
            a[0, 0] += 0.5  # rollout 0's reference runs away: it tilts out of bounds inside a control step
            return a

    model = UAVModel(timing=TimingConfig(horizon=3.0))
    ev = evaluate(Runaway(), model=model, task=TaskConfig(), plant="mujoco", n=3, seed=1, n_bootstrap=20)
    back = Evaluation.load(ev.save(tmp_path / "ev"))
    assert back.metrics == ev.metrics
    for f in ("imitation_gap", "violated", "diverged", "max_violation"):
        np.testing.assert_array_equal(getattr(back.stats, f), getattr(ev.stats, f))
    tr, sub = ev.trajectory, ev.trajectory.substeps
    np.testing.assert_array_equal(back.trajectory.x, tr.control_states)
    assert tr.diverged.tolist() == [True, False, False] and tr.diverged_step[0] % sub  # mid-control-step
    c = back.trajectory.diverged_step[0]
    assert c == -(-tr.diverged_step[0] // sub) and back.trajectory.diverged_step[1:].tolist() == [-1, -1]
    assert np.isfinite(back.trajectory.x[0, c - 1]).all() and not np.isfinite(back.trajectory.x[0, c]).all()
    assert not back.expert.diverged.any() and (back.expert.diverged_step == -1).all()
    np.testing.assert_array_equal(back.expert.x, ev.expert.control_states)
    assert np.isnan(back.expert.a).all() and back.expert.a.shape == ev.expert.a.shape
