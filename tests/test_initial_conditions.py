"""The initial-condition laws of DESIGN.md ("Expert planner"), and the seed streams that draw them."""

import math

import numpy as np
import pytest

from drsil_mj import seeding
from drsil_mj.initial_conditions import DEMO_LAW, EVAL_LAW, sample_initial_conditions
from drsil_mj.plant.uncertainty import SumOfSinusoids, UncertaintyConfig
from drsil_mj.task import TaskConfig


def _ks_uniform(u: np.ndarray) -> float:
    """Kolmogorov-Smirnov distance between the samples u and the uniform law on [0, 1]."""
    u = np.sort(u.ravel())
    k = np.arange(1, u.size + 1) / u.size
    return float(max(np.abs(k - u).max(), np.abs(k - 1 / u.size - u).max()))


# 2000 draws: the KS distance of a correct law exceeds 0.044 with probability 1e-3 (Kolmogorov's asymptotic
# law, 1.95 / sqrt(2000)); 0.05 leaves margin, and a law off by a shift of a tenth of its range fails it.
N = 2000


@pytest.mark.parametrize("law, angles", [(DEMO_LAW, (0.0, 2 * math.pi)), (EVAL_LAW, (0.75 * math.pi, 1.25 * math.pi))])
def test_positions_are_uniform_near_the_circle_at_rest(law, angles):
    """Radius uniform within 0.1 m of the circle, angle uniform in the law's range (all of it for the
    demonstrations, the left quarter [3pi/4, 5pi/4] for evaluation), at rest, at the task's altitude and yaw,
    and d_0 = the initial position and yaw."""
    task = TaskConfig(center=(0.2, -0.1), altitude=1.3, yaw=0.25)
    x0, d0 = sample_initial_conditions(law, task, N, seed=4, purpose="test")
    rel = x0[:, 0:2] - np.array(task.center)
    r = np.linalg.norm(rel, axis=1)
    ang = np.mod(np.arctan2(rel[:, 1], rel[:, 0]) - angles[0], 2 * math.pi) + angles[0]
    assert np.all(np.abs(r - task.radius) <= 0.1 + 1e-12)
    assert _ks_uniform((r - task.radius + 0.1) / 0.2) < 0.05
    assert np.all((ang >= angles[0] - 1e-12) & (ang <= angles[1] + 1e-12))
    assert _ks_uniform((ang - angles[0]) / (angles[1] - angles[0])) < 0.05
    assert np.all(x0[:, 2] == 1.3) and np.all(x0[:, 8] == 0.25)
    assert np.all(x0[:, [3, 4, 5, 6, 7, 9, 10, 11]] == 0.0)
    np.testing.assert_array_equal(d0, x0[:, [0, 1, 2, 8]])


def test_the_streams_of_one_rollout_are_independent():
    """Rollout i's initial-condition and epistemic streams are different streams (as are other purposes' and
    other seeds'), so the realization of H_mu is not a function of where the rollout starts."""
    first = {(stream, purpose, seed): seeding.rollout_generators(seed, 3, stream, purpose)[2].random(8)
             for stream in seeding.STREAMS for purpose in ("evaluate", "demos") for seed in (0, 1)}
    draws = list(first.values())
    assert all(not np.array_equal(a, b) for i, a in enumerate(draws) for b in draws[i + 1:])
    # ... and in the samplers that use them: the initial radius's uniform and the first frequency's uniform
    # of the same rollouts are uncorrelated (|r| < 0.15 is ~5 standard errors at 1000 rollouts; sharing one
    # stream makes them equal draws, r = 1)
    x0, _ = sample_initial_conditions(DEMO_LAW, TaskConfig(), 1000, seed=3, purpose="evaluate")
    cfg = UncertaintyConfig()
    h = SumOfSinusoids.sample(cfg, seed=3, n=1000, purpose="evaluate")
    u_r = np.linalg.norm(x0[:, 0:2], axis=1)
    u_f = h.frequency[:, 0, 0]
    assert abs(np.corrcoef(u_r, u_f)[0, 1]) < 0.15


def test_a_range_with_equal_ends_is_a_fixed_value():
    """frequency_range = (3.5, 3.5) fixes every frequency (low <= high, not low < high)."""
    h = SumOfSinusoids.sample(UncertaintyConfig(frequency_range=(3.5, 3.5)), seed=0, n=4, purpose="evaluate")
    np.testing.assert_array_equal(h.frequency, 3.5)


def test_a_halfwidth_that_reaches_the_centre_and_an_empty_angle_range_are_refused():
    """w = R would allow an initial radius of 0 (a start at the centre); low = high is no range of angles."""
    from drsil_mj.config import ConfigError
    from drsil_mj.initial_conditions import InitialConditionConfig

    with pytest.raises(ConfigError, match="radial_halfwidth = 0.8 must be < the circle radius 0.8"):
        sample_initial_conditions(InitialConditionConfig(radial_halfwidth=0.8), TaskConfig(), 2, 0, "evaluate")
    x0, _ = sample_initial_conditions(InitialConditionConfig(radial_halfwidth=0.79), TaskConfig(), 2, 0, "evaluate")
    assert np.isfinite(x0).all()
    with pytest.raises(ConfigError, match="angle_range must have low < high"):
        InitialConditionConfig(angle_range=(1.0, 1.0))


def test_an_initial_condition_is_the_documented_map_of_its_rollout_s_uniforms():
    """Rollout i's (radius, angle) are, in that order, the first two uniforms of its own initial stream mapped onto
    [R - w, R + w] and the angle range (a swap keeps both laws but redraws every initial condition, so that the
    committed results would no longer be reproduced); a chunk from start = 2 is those rollouts of a full draw."""
    task = TaskConfig(center=(0.2, -0.1))
    x0, d0 = sample_initial_conditions(EVAL_LAW, task, 3, seed=4, purpose="test", start=2)
    lo, hi = EVAL_LAW.angle_range
    for i, g in enumerate(seeding.rollout_generators(4, 3, "initial", "test", start=2)):
        u = g.random(2)
        r, ang = task.radius - 0.1 + 0.2 * u[0], lo + (hi - lo) * u[1]
        np.testing.assert_allclose(x0[i, :2], [0.2 + r * math.cos(ang), -0.1 + r * math.sin(ang)], rtol=0, atol=1e-14)
    x_all, d_all = sample_initial_conditions(EVAL_LAW, task, 5, seed=4, purpose="test")
    np.testing.assert_array_equal(x0, x_all[2:])
    np.testing.assert_array_equal(d0, d_all[2:])
