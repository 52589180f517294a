"""Every metric of DESIGN.md's table (and the two additions) on hand-made trajectories, against values
worked out by hand from the definitions in drsil_mj/evaluation/metrics.py."""

import math

import numpy as np
import pytest

from drsil_mj.evaluation.metrics import METRIC_KEYS, evaluate_metrics
from drsil_mj.rollout import Trajectory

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


def test_intervals_bracket_the_values(cases):
    for key in METRIC_KEYS:
        lo, hi = cases[key]["ci95"]
        assert lo <= cases[key]["value"] <= hi, key
    assert cases["violation_rate"]["ci95"][0] < 0.75 < cases["violation_rate"]["ci95"][1]  # 4 rollouts: wide
