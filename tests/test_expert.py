"""The expert planner: convergence to the circle, direction, autodiff derivatives."""

import numpy as np
import torch

from drsil_mj.planner.base import as_planner
from drsil_mj.planner.expert import ExpertConfig, ExpertPlanner
from drsil_mj.planner.derivatives import batched_hessian, batched_jacobian
from drsil_mj.rollout import rollout
from drsil_mj.task import TaskConfig


def _starts(task, n_angles=24, offsets=(-0.15, -0.1, -0.05, 0.0, 0.05, 0.1, 0.15)):
    ang, off = np.meshgrid(np.linspace(0, 2 * np.pi, n_angles, endpoint=False), offsets)
    r = task.radius + off.ravel()
    x0 = np.zeros((r.size, 12))
    x0[:, 0] = r * np.cos(ang.ravel())
    x0[:, 1] = r * np.sin(ang.ravel())
    x0[:, 2] = task.altitude
    return x0


def test_converges_to_the_circle_within_5s(model, task, expert):
    x0 = _starts(task)
    tr = rollout(model, expert, x0)
    err = task.radial_error(tr.positions)
    late = tr.t >= 5.0
    assert err[:, late].max() < 0.01  # the requirement
    assert err[:, tr.t >= 2.0].max() < 0.001  # measured: it settles well before
    z_err = np.abs(tr.positions[..., 2] - task.altitude)
    assert z_err.max() < 1e-9 and np.abs(tr.x[..., 8]).max() < 1e-9


def test_goes_counter_clockwise_at_the_set_speed(model, task, expert):
    tr = rollout(model, expert, _starts(task, n_angles=8, offsets=(0.0, 0.1)))
    ang = np.unwrap(np.arctan2(tr.positions[..., 1], tr.positions[..., 0]), axis=1)
    rate = np.diff(ang, axis=1) / np.diff(tr.t)
    assert (rate[:, tr.t[1:] > 2.0] > 0).all()
    # Steady angular speed equals the task's (two laps in 15 s by default).
    np.testing.assert_allclose(rate[:, tr.t[1:] > 5.0].mean(1), task.angular_speed, rtol=1e-3)
    laps = (ang[:, -1] - ang[:, 0]) / (2 * np.pi)
    assert ((laps > 1.7) & (laps < 2.05)).all()


def test_jacobian_and_hessian_match_finite_differences(expert, rng):
    s = torch.from_numpy(np.hstack([rng.normal(scale=0.5, size=(5, 12)), rng.normal(scale=0.5, size=(5, 4))]))
    s[:, 0:2] += 0.8
    s[:, 12:14] += 0.8
    J = batched_jacobian(expert, s)
    H = batched_hessian(expert, s)
    h = 1e-6
    for i in range(16):
        e = torch.zeros(16, dtype=torch.float64)
        e[i] = h
        fd = (expert(s + e) - expert(s - e)) / (2 * h)
        np.testing.assert_allclose(J[:, :, i].numpy(), fd.numpy(), rtol=1e-6, atol=1e-8)
        fd2 = (batched_jacobian(expert, s + e) - batched_jacobian(expert, s - e)) / (2 * h)
        np.testing.assert_allclose(H[:, :, :, i].numpy(), fd2.numpy(), rtol=1e-5, atol=1e-6)


def test_expert_is_an_integrator_of_the_errors(expert, task):
    """On the circle, at rest with d on the circle, the action is the pure rotation of d."""
    ang = 0.3
    s = torch.zeros(1, 16, dtype=torch.float64)
    s[0, 0:2] = torch.tensor([np.cos(ang), np.sin(ang)]) * task.radius
    s[0, 2] = task.altitude
    s[0, 12:14] = s[0, 0:2]
    s[0, 14] = task.altitude
    a = expert(s)[0].numpy()
    w = task.angular_speed * expert.planner_period
    expected = task.radius * np.array([np.cos(ang + w) - np.cos(ang), np.sin(ang + w) - np.sin(ang)])
    np.testing.assert_allclose(a[:2], expected, atol=1e-12)
    np.testing.assert_allclose(a[2:], 0.0, atol=1e-15)


def test_action_equals_the_documented_formula_at_a_generic_state():
    """The module docstring's formula, at a state where nothing coincides: p off the circle and off d, z != z_d,
    psi != psi_d, and a circle centre off the origin. (At the states of the test above, p = d, z = z_d and
    psi = psi_d, so an expert that used z_d for z, psi_d for psi, or R for r_d gave the same action.)"""
    task = TaskConfig(center=(0.1, -0.05))
    cfg = ExpertConfig()
    expert = ExpertPlanner(task, cfg)
    s = np.zeros(16)
    s[0:3] = (0.5, 0.3, 0.9)
    s[8] = 0.2
    s[12:16] = (0.4, 0.2, 1.1, 0.1)
    c = np.array(task.center)
    w = task.angular_speed * expert.planner_period
    rotation = np.array([[np.cos(w), -np.sin(w)], [np.sin(w), np.cos(w)]])
    r_p, r_d = np.linalg.norm(s[0:2] - c), np.linalg.norm(s[12:14] - c)
    d_xy_next = c + (1.0 + cfg.radial_gain * (task.radius - r_p) / r_d) * rotation @ (s[12:14] - c)
    expected = np.r_[d_xy_next - s[12:14], cfg.altitude_gain * (task.altitude - s[2]), cfg.yaw_gain * (task.yaw - s[8])]
    # the softening (1e-6) under the square roots moves r_p and r_d by ~1e-12 at these radii
    np.testing.assert_allclose(expert(torch.tensor(s)[None])[0].numpy(), expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(expert.act(s[None])[0], expected, rtol=0, atol=1e-9)
    # altitude and yaw act on the measured state only (exact: they are linear in it)
    J = batched_jacobian(expert, torch.tensor(s)[None])[0].numpy()
    assert J[2, 2] == -cfg.altitude_gain and J[3, 8] == -cfg.yaw_gain
    assert J[2, 14] == 0.0 and J[3, 15] == 0.0


def test_numpy_act_is_the_torch_map(expert, rng):
    """The closed loop's numpy path and the differentiable torch module are one formula."""
    s = rng.normal(size=(64, 16))
    s[:, 12:14] += 0.8
    a = expert.act(s)
    np.testing.assert_allclose(a, expert(torch.as_tensor(s)).numpy(), rtol=1e-14, atol=1e-15)
    assert as_planner(expert) is expert  # used as is, with no torch round trip
    # a float32 state is promoted to the buffers' float64, as the module's (..., 16) -> (..., 4) float64 map says
    single = expert(torch.as_tensor(s, dtype=torch.float32))
    assert single.dtype == torch.float64
    torch.testing.assert_close(single, expert(torch.as_tensor(s, dtype=torch.float32).double()), rtol=0, atol=0)


def test_numpy_act_follows_the_buffers_after_a_load_or_an_in_place_change():
    """act() keeps numpy copies of the centre and rotation: a load_state_dict (which copies into the buffers) or an
    in-place change of a buffer is seen by the next act(), as by forward(); it kept the old rotation before."""
    a, b = ExpertPlanner(planner_period=0.1), ExpertPlanner(TaskConfig(center=(0.1, -0.2)), planner_period=0.05)
    s = np.zeros((1, 16))
    s[0, :2] = s[0, 12:14] = (0.8, 0.0)
    s[0, 2] = s[0, 14] = 1.0
    before = a.act(s)
    a.load_state_dict(b.state_dict())
    np.testing.assert_allclose(a.act(s), a(torch.as_tensor(s)).numpy(), rtol=1e-14, atol=1e-15)
    assert np.abs(a.act(s) - before).max() > 0.01
    with torch.no_grad():
        a.center.zero_()
    np.testing.assert_allclose(a.act(s), a(torch.as_tensor(s)).numpy(), rtol=1e-14, atol=1e-15)


def test_holds_the_task_s_altitude_and_yaw(model):
    """A task at 1.1 m and yaw 0.1 rad (the defaults, 1 m and 0, hide a target taken from elsewhere): from starts
    on the circle at 1 m and yaw 0, the expert brings both to the task's values. The yaw settles within 5 s
    (measured 1e-9 rad after 5 s), the altitude more slowly (measured 4.5 mm after 10 s, 1.3 mm after 14 s)."""
    task = TaskConfig(altitude=1.1, yaw=0.1)
    x0 = _starts(TaskConfig(), n_angles=4, offsets=(0.0,))
    tr = rollout(model, ExpertPlanner(task), x0)
    assert np.abs(tr.x[:, tr.t >= 5.0, 8] - task.yaw).max() < 1e-6
    z_err = np.abs(tr.positions[..., 2] - task.altitude)
    assert z_err[:, tr.t >= 10.0].max() < 0.01 and z_err[:, tr.t >= 14.0].max() < 0.002
    assert np.abs(tr.x[:, 0, 8]).max() == 0.0 and np.abs(tr.positions[:, 0, 2] - 1.0).max() == 0.0  # really moved


def test_each_gain_acts_on_its_own_channel():
    """On the circle with the reference at the position, 0.2 m above the altitude and 0.2 rad off the yaw, the
    expert's step is the module's closed form: the reference rotated by w T_p, and -k_z 0.2, -k_psi 0.2. The
    gains differ here (the defaults' k_z = k_psi = 0.3 hide one used for the other)."""
    from drsil_mj.planner.expert import ExpertConfig

    task = TaskConfig()
    cfg = ExpertConfig(radial_gain=0.2, altitude_gain=0.5, yaw_gain=0.1)
    expert = ExpertPlanner(task, cfg)
    s = np.zeros(16)
    s[0:3], s[8] = (task.radius, 0.0, task.altitude + 0.2), task.yaw + 0.2
    s[12:16] = (task.radius, 0.0, task.altitude, task.yaw)
    a = expert.act(s[None])[0]
    w = task.angular_speed * expert.planner_period
    np.testing.assert_allclose(a[:2], task.radius * np.array([np.cos(w) - 1.0, np.sin(w)]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(a[2:], [-0.5 * 0.2, -0.1 * 0.2], rtol=0, atol=1e-12)


def test_smooth_at_the_centre():
    """With the position or the reference at the circle's centre (r = 0) the softened radii keep the action and its
    first and second derivatives finite (sqrt(r^2) would give a 0 / 0 or an infinite slope there): a reference at
    the centre stays there (scaled and rotated, 0 is 0), and the position's radius, flat at the centre, has no
    first-order effect on the horizontal step."""
    task = TaskConfig(center=(0.1, -0.05))
    expert = ExpertPlanner(task)
    s = np.zeros((2, 16))
    s[:, 2] = s[:, 14] = task.altitude
    s[0, 0:2], s[0, 12:14] = task.center, (0.5, 0.2)  # the position at the centre
    s[1, 0:2], s[1, 12:14] = (0.5, 0.3), task.center  # the reference at the centre
    a = expert.act(s)
    J = batched_jacobian(expert, torch.tensor(s)).numpy()
    H = batched_hessian(expert, torch.tensor(s)).numpy()
    assert np.isfinite(a).all() and np.isfinite(J).all() and np.isfinite(H).all()
    np.testing.assert_array_equal(a[1, :2], 0.0)
    np.testing.assert_array_equal(J[0, :2, 0:2], 0.0)  # d r_p / d p = p / sqrt(p^2 + eps^2) = 0 at p = c
