"""Demonstrations: shapes, labels, determinism, file format."""

import numpy as np
import pytest
import torch

from drsil_mj.demos import DemoConfig, Demonstrations, generate_demonstrations
from drsil_mj.initial_conditions import DEMO_LAW, InitialConditionConfig, sample_initial_conditions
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
    # another law: on the circle exactly (no radial spread), at angles in [2, 3] rad only
    law = InitialConditionConfig(radial_halfwidth=0.0, angle_range=(2.0, 3.0))
    d = generate_demonstrations(DemoConfig(n_rollouts=4, steps=2, seed=7, initial=law))
    p0 = d.s[:, 0, :2]
    np.testing.assert_allclose(np.linalg.norm(p0, axis=1), TaskConfig().radius, rtol=0, atol=1e-12)
    angles = np.arctan2(p0[:, 1], p0[:, 0])
    assert ((angles >= 2.0) & (angles <= 3.0)).all(), angles
    assert d.config["demos"]["initial"]["angle_range"] == [2.0, 3.0]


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


def test_each_field_is_checked_on_construction_and_load(tmp_path):
    """Every array's shape is checked against s's (n, L), each with a message naming the field; a file lacking
    any field lists it, and a file of another format is refused."""
    d = generate_demonstrations(DemoConfig(n_rollouts=2, steps=3, hessian=True))
    fields = dict(s=d.s, a=d.a, jacobian=d.jacobian, x=d.x, t=d.t, config={}, hessian=d.hessian)
    for key, bad, message in [("s", d.s[..., :12], r"'s' must have shape \(n, L, 16\)"),
                              ("a", d.a[:1], r"'a' must have shape \(2, 3, 4\)"),
                              ("jacobian", d.jacobian[..., :12], r"'jacobian' must have shape \(2, 3, 4, 16\)"),
                              ("t", d.t[:2], r"'t' must have shape \(3,\)"),
                              ("hessian", d.hessian[:, :2], r"'hessian' must have shape \(2, 3, 4, 16, 16\)"),
                              ("x", d.x[:1], r"'x' must have shape \(2, K, 12\)"),
                              ("x", d.x[..., :9], r"'x' must have shape \(2, K, 12\)")]:
        with pytest.raises(ValueError, match=message):
            Demonstrations(**{**fields, key: bad})
    path = d.save(tmp_path / "d.npz")
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    for key in ("format", "s", "a", "jacobian", "x", "t", "config"):
        np.savez(tmp_path / "partial.npz", **{k: v for k, v in arrays.items() if k != key})
        with pytest.raises(ValueError, match=f"lacks the demonstrations field\\(s\\) {key}$"):
            Demonstrations.load(tmp_path / "partial.npz")
    np.savez(tmp_path / "v0.npz", **{**arrays, "format": np.array("drsil-mj/demonstrations/v0")})
    with pytest.raises(ValueError, match="has format 'drsil-mj/demonstrations/v0', expected "
                                         "'drsil-mj/demonstrations/v1'"):
        Demonstrations.load(tmp_path / "v0.npz")


def test_diverged_demonstrations_are_an_error_not_a_dataset():
    """A circle beyond the rollout's position bound (10 m): every expert rollout starts out of bounds."""
    with pytest.raises(RuntimeError, match="2 expert demonstration\\(s\\) diverged; check the configuration"):
        generate_demonstrations(DemoConfig(n_rollouts=2, steps=3), task=TaskConfig(radius=12.0))
