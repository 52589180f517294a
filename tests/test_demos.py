"""Demonstrations: shapes, labels, determinism, file format."""

import numpy as np
import pytest
import torch

from drsil_mj.demos import DemoConfig, Demonstrations, generate_demonstrations
from drsil_mj.initial_conditions import DEMO_LAW, sample_initial_conditions
from drsil_mj.planner.derivatives import batched_hessian, batched_jacobian
from drsil_mj.planner.expert import ExpertPlanner
from drsil_mj.task import TaskConfig
from drsil_mj.timing import TimingConfig


@pytest.fixture(scope="module")
def demos():
    return generate_demonstrations(DemoConfig(seed=3))


def test_default_sizes_and_labels(demos):
    assert demos.s.shape == (10, 150, 16) and demos.a.shape == (10, 150, 4)
    assert demos.jacobian.shape == (10, 150, 4, 16) and demos.hessian is None
    assert demos.x.shape == (10, 1501, 12)
    pi = ExpertPlanner()
    s = torch.from_numpy(demos.s.reshape(-1, 16))
    np.testing.assert_allclose(pi(s).numpy(), demos.a.reshape(-1, 4), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(batched_jacobian(pi, s).numpy(), demos.jacobian.reshape(-1, 4, 16))  # all 1500
    # Initial law: radius within 0.1 m of the circle, at rest, at the task altitude, d0 = p0.
    r0 = np.linalg.norm(demos.s[:, 0, :2], axis=1)
    assert (np.abs(r0 - 0.8) <= 0.1).all()
    np.testing.assert_array_equal(demos.s[:, 0, 3:6], 0.0)
    np.testing.assert_array_equal(demos.s[:, 0, 12:15], demos.s[:, 0, 0:3])


def test_same_seed_bit_identical_different_seed_differs(demos):
    again = generate_demonstrations(DemoConfig(seed=3))
    for k in ("s", "a", "jacobian", "x"):
        assert np.array_equal(getattr(again, k), getattr(demos, k)), k
    other = generate_demonstrations(DemoConfig(seed=4, n_rollouts=2, steps=20))
    assert not np.allclose(other.s[:, 0], demos.s[:2, 0])
    assert other.s.shape == (2, 20, 16)


def test_save_load_round_trip_and_config(demos, tmp_path):
    path = demos.save(tmp_path / "d.npz")
    back = Demonstrations.load(path)
    for k in ("s", "a", "jacobian", "x", "t"):
        np.testing.assert_array_equal(getattr(back, k), getattr(demos, k))
    assert back.config["demos"]["seed"] == 3 and back.config["uav"]["mass"] == 1.0
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_hessians_on_request(tmp_path):
    d = generate_demonstrations(DemoConfig(n_rollouts=2, steps=3, hessian=True))
    assert d.hessian.shape == (2, 3, 4, 16, 16)
    np.testing.assert_allclose(d.hessian, np.swapaxes(d.hessian, -1, -2), atol=1e-12)  # symmetric
    # the expert's Hessian at the recorded states, and kept by a save and a load
    H = batched_hessian(ExpertPlanner(), torch.from_numpy(d.s.reshape(-1, 16))).numpy()
    np.testing.assert_allclose(d.hessian.reshape(-1, 4, 16, 16), H, rtol=1e-10, atol=1e-12)
    back = Demonstrations.load(d.save(tmp_path / "h.npz"))
    np.testing.assert_array_equal(back.hessian, d.hessian)
    for key in ("jacobian", "hessian"):
        bad = getattr(d, key).copy()
        bad[0, 0, 0, 0] = np.nan
        fields = dict(s=d.s, a=d.a, jacobian=d.jacobian, x=d.x, t=d.t, config={}, hessian=d.hessian)
        with pytest.raises(ValueError, match=f"'{key}' holds non-finite"):
            Demonstrations(**{**fields, key: bad})


def test_demonstrations_start_from_the_demonstration_law_at_the_planner_times():
    """Rollout i starts at sample_initial_conditions(DEMO_LAW, ..., seed, "demos")'s i-th draw, and t is the
    planner tick times 0, 0.1, ..."""
    d = generate_demonstrations(DemoConfig(n_rollouts=3, steps=5, seed=7))
    x0, d0 = sample_initial_conditions(DEMO_LAW, TaskConfig(), 3, 7, "demos")
    np.testing.assert_array_equal(d.s[:, 0, :12], x0)
    np.testing.assert_array_equal(d.s[:, 0, 12:], d0)
    np.testing.assert_allclose(d.t, np.arange(5) * TimingConfig().planner_period, rtol=0, atol=1e-12)


def test_bad_files_are_clear_errors(demos, tmp_path):
    with pytest.raises(FileNotFoundError):
        Demonstrations.load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable"):
        Demonstrations.load(bad)
    partial = tmp_path / "partial.npz"
    np.savez(partial, format=np.array("drsil-mj/demonstrations/v1"), s=demos.s)
    with pytest.raises(ValueError, match="lacks the demonstrations field"):
        Demonstrations.load(partial)
    with pytest.raises(ValueError, match="'a' must have shape"):
        Demonstrations(s=demos.s, a=demos.a[:, :5], jacobian=demos.jacobian, x=demos.x, t=demos.t, config={})
