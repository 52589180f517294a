"""The closed loop: planner period, reference hold, planner-rate consistency, divergence."""

import numpy as np
import pytest

from drsil_mj.config import ConfigError
from drsil_mj.plant.uncertainty import UncertaintyConfig
from drsil_mj.rollout import RolloutConfig, _BoundsCheck, bad_states, rollout


class Constant:
    def __init__(self, a):
        self.a, self.calls = np.asarray(a, float), 0

    def act(self, s):
        self.calls += 1
        return np.broadcast_to(self.a, (s.shape[0], 4)).copy()


class NaNAtThirdTick:
    """Zero actions, except a NaN thrust reference for rollout ``row`` at the third planner tick (tick 2)."""

    def __init__(self, row):
        self.row = row

    def reset(self, n):
        self.k = 0

    def act(self, s):
        self.k += 1
        a = np.zeros((s.shape[0], 4))
        if self.k == 3:
            a[self.row, 0] = np.nan
        return a


def test_planner_runs_every_period_and_reference_is_held(model, rng):
    n = 3
    x0 = np.zeros((n, 12))
    x0[:, 2] = 1.0
    x0[:, 5], x0[:, 8] = [0.1, -0.1, 0.05], [0.3, -0.2, 0.1]  # a z-velocity and a yaw: d0 takes the yaw
    pl = Constant([0.01, -0.02, 0.0, 0.001])
    tr = rollout(model, pl, x0)
    P = model.timing.planner_steps
    assert pl.calls == P and tr.s.shape == (n, P, 16) and tr.a.shape == (n, P, 4)
    # The first tick reads (x0, d0), d0 by default x0's position and yaw (DESIGN.md).
    np.testing.assert_array_equal(tr.s[:, 0], np.hstack([x0, x0[:, [0, 1, 2, 8]]]))
    np.testing.assert_allclose(tr.reference[:, -1], x0[:, [0, 1, 2, 8]] + P * pl.a, rtol=1e-12)
    np.testing.assert_allclose(tr.s[:, 1:, 12:], tr.reference[:, :-1])
    np.testing.assert_array_equal(tr.t_planner, np.arange(P) * 0.1)
    assert tr.x.shape == (n, P * 10 + 1, 12) and tr.t[-1] == pytest.approx(15.0)


def test_planner_ticks_follow_the_planner_rate_model(model, expert, task):
    x0 = np.zeros((4, 12))
    x0[:, 0] = [0.7, -0.75, 0.0, 0.5]
    x0[:, 1] = [0.0, 0.1, 0.85, -0.6]
    x0[:, 2] = task.altitude
    tr = rollout(model, expert, x0)
    pred = tr.s[:, :-1] @ model.A_p.T + tr.a[:, :-1] @ model.B_p.T
    np.testing.assert_allclose(tr.s[:, 1:], pred, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(tr.x[:, ::10], np.concatenate([tr.s[..., :12], tr.x[:, -1:]], 1))


def test_diverging_rollouts_are_flagged_not_dropped(model):
    class Runaway:
        def __init__(self):
            self.seen = []

        def act(self, s):
            self.seen.append(s.copy())
            a = np.zeros((s.shape[0], 4))
            a[0, 0] = 5.0  # rollout 0's reference runs away
            return a

    x0 = np.zeros((3, 12))
    x0[:, 5], x0[:, 8] = -0.1, 0.25  # a z-velocity and a yaw: the parked reference takes the yaw
    planner = Runaway()
    tr = rollout(model, planner, x0)
    assert tr.n == 3
    assert tr.diverged.tolist() == [True, False, False]
    k = tr.diverged_step[0]
    assert k > 0 and np.isnan(tr.x[0, k:]).all() and np.isfinite(tr.x[0, :k]).all()
    assert np.abs(tr.x[0, k - 1, 0]) <= 10.0
    assert not bad_states(tr.x[0, :k][:, None], RolloutConfig()).any()  # k is the first bad step: none before it
    assert np.isfinite(tr.x[1:]).all() and np.isfinite(tr.s[1:]).all() and np.isfinite(tr.a[1:]).all()
    # Flagged at the end of its planner period p, it is parked at x0 with its reference reset to d0 (so it
    # cannot overflow): the next tick sees exactly (x0, d0). The record of that tick and of every later one is
    # NaN, as the states are: it is the parked rollout's, not a real one.
    p = (k - 1) // (tr.steps_per_planner * tr.substeps)
    np.testing.assert_array_equal(planner.seen[p + 1][0], np.r_[x0[0], x0[0, [0, 1, 2, 8]]])
    assert np.isfinite(tr.s[0, :p + 1]).all() and np.isfinite(tr.a[0, :p + 1]).all()
    assert np.isnan(tr.s[0, p + 1:]).all() and np.isnan(tr.a[0, p + 1:]).all()
    np.testing.assert_array_equal(tr.s[0, :p + 1], np.stack(planner.seen[:p + 1])[:, 0])


def test_l1_drac_restarts_for_a_rollout_parked_after_a_divergence(model, monkeypatch):
    """At the quarantine L1-DRAC restarts that rollout (predictor at x0, U_L1 = 0): the first U_L1 of the next
    planner period is exactly 0 and the later ones are of the size of a healthy rollout's, not the stale
    estimate of the runaway (uncertain system, so that L1-DRAC has something to estimate). The record holds
    none of it: U_L1 and the predictor error are NaN from the divergence on, as the states are."""
    from drsil_mj.control.l1_drac import L1DRAC, L1Config

    applied = []  # every U_L1 that L1-DRAC hands the loop, recorded or not
    plain_input = L1DRAC.input
    monkeypatch.setattr(L1DRAC, "input", lambda self: applied.append(plain_input(self).copy()) or applied[-1])

    class Runaway:
        def act(self, s):
            a = np.zeros((s.shape[0], 4))
            a[0, 0] = 0.8
            return a

    x0 = np.zeros((2, 12))
    x0[:, 2] = 1.0
    tr = rollout(model, Runaway(), x0, l1=L1Config(), uncertainty=UncertaintyConfig(), seed=3)
    assert tr.diverged.tolist() == [True, False]
    k, sub = tr.diverged_step[0], tr.substeps
    applied = np.stack(applied)
    assert applied.shape == tr.u_l1.transpose(1, 0, 2).shape
    c = ((k - 1) // (tr.steps_per_planner * sub) + 1) * tr.steps_per_planner
    np.testing.assert_array_equal(applied[c, 0], 0.0)
    assert np.abs(applied[c:, 0]).max() < 3 * np.abs(tr.u_l1[1]).max()
    first = -(-k // sub)  # the first control step that starts at or after the divergence
    np.testing.assert_array_equal(tr.u_l1[0, :first], applied[:first, 0])
    np.testing.assert_array_equal(tr.u_l1[1], applied[:, 1])
    assert np.isnan(tr.u_l1[0, first:]).all() and np.isnan(tr.predictor_error[0, first - 1:]).all()
    assert np.isfinite(tr.predictor_error[0, :first - 1]).all() and np.isfinite(tr.predictor_error[1]).all()
    # Only the parked rollout restarts: the healthy one's L1-DRAC runs on as in a batch where nothing diverged
    # (same seed and N: same realizations and noise; every operation is row by row, so bit for bit).
    monkeypatch.undo()
    calm = rollout(model, Constant(np.zeros(4)), x0, l1=L1Config(), uncertainty=UncertaintyConfig(), seed=3)
    assert not calm.diverged.any()
    np.testing.assert_array_equal(tr.u_l1[1], calm.u_l1[1])
    np.testing.assert_array_equal(tr.x[1], calm.x[1])


@pytest.mark.parametrize("plant", ["linear", "mujoco"])
def test_a_planners_non_finite_action_is_flagged_and_named(plant, tmp_path, monkeypatch):
    """A NaN from the planner diverges that rollout on either plant, from the first physics step it reaches,
    and a PlannerOutputWarning names the planner as the cause, with the rollout and the tick."""
    import warnings

    import torch

    from drsil_mj.model import UAVModel
    from drsil_mj.plant.uav import UAVConfig
    from drsil_mj.rollout import PlannerOutputWarning
    from drsil_mj.timing import TimingConfig

    monkeypatch.chdir(tmp_path)  # MuJoCo logs the NaN control to MUJOCO_LOG.TXT in the working directory
    model = UAVModel(UAVConfig(), TimingConfig(horizon=1.0))
    x0 = np.zeros((3, 12))
    x0[:, 2] = 1.0
    with pytest.warns(PlannerOutputWarning, match=r"in 1 of 3 rollouts \(first at t = 0.2 s, rollout 1\)"):
        tr = rollout(model, NaNAtThirdTick(1), x0, plant=plant)
    assert tr.diverged.tolist() == [False, True, False]
    first = 1 + 2 * model.timing.steps_per_planner * tr.substeps  # the first physics step of tick 2's period
    assert tr.diverged_step[1] == first and np.isfinite(tr.x[1, :first]).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error", PlannerOutputWarning)
        rollout(model, Constant(np.zeros(4)), x0, plant=plant)  # finite actions: no warning
        # An unstable planner diverges the plant first (tick 0 or 1); the reference of a flagged rollout keeps
        # integrating its actions until they overflow (tick ~25): the plant's divergence, not the planner's NaN.
        net = torch.nn.Linear(16, 4)
        with torch.no_grad():
            net.weight.fill_(3.0)
            net.bias.zero_()
        tr = rollout(UAVModel(UAVConfig(), TimingConfig(horizon=4.0)), net, x0, plant=plant)
    assert tr.diverged.all() and not np.isfinite(tr.a).all()


def test_same_seed_same_numbers_and_plants_paired(model, expert, task):
    x0 = np.zeros((5, 12))
    x0[:, 0] = -0.8
    x0[:, 2] = 1.0
    unc = UncertaintyConfig()
    a = rollout(model, expert, x0, uncertainty=unc, seed=7)
    b = rollout(model, expert, x0, uncertainty=unc, seed=7)
    c = rollout(model, expert, x0, uncertainty=unc, seed=8)
    np.testing.assert_array_equal(a.x, b.x)
    assert not np.allclose(a.x, c.x)
    # Epistemic realizations are per rollout: rollouts 0-2 are the same in a batch of 3 or 5
    # (to rounding: BLAS picks its kernels by batch size).
    det = UncertaintyConfig(aleatoric=False)
    full = rollout(model, expert, x0, uncertainty=det, seed=7)
    part = rollout(model, expert, x0[:3], uncertainty=det, seed=7)
    np.testing.assert_allclose(part.x, full.x[:3], rtol=0, atol=1e-12)


def test_bad_inputs_are_rejected(model, expert):
    with pytest.raises(ValueError, match=r"x0 must have shape \(N, 12\)"):
        rollout(model, expert, np.zeros((3, 11)))
    with pytest.raises(ValueError, match="finite"):
        rollout(model, expert, np.full((2, 12), np.nan))
    import drsil_mj.plant.mujoco  # noqa: F401  (registered: the list must still name it once)

    with pytest.raises(Exception, match="plant must be one of linear, mujoco; got 'nonesuch'"):
        rollout(model, expert, np.zeros((2, 12)), plant="nonesuch")


def test_transient_excursion_is_flagged_whatever_the_other_rollouts_do(model):
    """A tilt beyond the bound that recovers within a planner period is still caught, by itself."""
    from drsil_mj.plant.linear import LinearPlant

    class Kick:
        """The linear plant stepped one control step at a time, with a one-step excursion of rollout 0."""

        name, substeps = "linear", 1

        def __init__(self, inner):
            self.inner, self.n, self.dt = inner, inner.n, inner.dt

        t = property(lambda self: self.inner.t)
        reset = property(lambda self: self.inner.reset)
        quarantine = property(lambda self: self.inner.quarantine)

        def step(self, U, out=None):
            res = self.inner.step(U, out)
            if self.inner._k == 13:  # mid-way through the second planner period
                res[-1][0, 6] = 2.0  # rollout 0 tilts past 1.2 rad for one step...
            elif self.inner._k == 14:
                res[-1][0, 6] = 0.0  # ...and comes back
            return res

    class Hold:
        def act(self, s):
            return np.zeros((s.shape[0], 4))

    x0 = np.zeros((3, 12))
    tr = rollout(model, Hold(), x0, plant=Kick(LinearPlant(model, 3)))
    assert tr.diverged.tolist() == [True, False, False] and tr.diverged_step[0] == 13


class Substepped:
    """The linear plant seen as a plant of two physics substeps per control step (the first the midpoint), as the
    MuJoCo plant has several, with rollout 0's recorded state tilted past the bound at physics step ``kick`` only."""

    name, substeps = "linear", 2

    def __init__(self, model, n, kick=None):
        from drsil_mj.plant.linear import LinearPlant

        self.inner, self.n, self.dt, self.kick = LinearPlant(model, n), n, model.dt, kick

    t = property(lambda self: self.inner.t)

    def reset(self, x0):
        self.last = self.inner.reset(x0)
        return self.last.copy()

    def step(self, U, out=None):
        out = np.empty((2, self.n, 12)) if out is None else out
        x = self.inner.step(U)[-1]
        out[0], out[1] = 0.5 * (self.last + x), x
        self.last = x.copy()
        for j in range(2):  # out[j] is physics step 2 k - 1 + j after k control steps
            if self.kick == 2 * self.inner._k - 1 + j:
                out[j, 0, 6] = 2.0
        return out

    def quarantine(self, mask, x0):
        self.last = self.inner.quarantine(mask, x0)
        return self.last.copy()


def test_a_plant_with_substeps_is_timed_and_blanked_on_its_physics_steps():
    """With 2 physics steps per control step: t is the physics-step grid, and a rollout out of bounds at physics step
    k = 35 (the midpoint of control step 17, which starts at step 34) keeps its U_L1 up to control step 17 (it started
    before k) and its predictor error up to control step 16 (it ends at step 34); all later records are NaN."""
    from drsil_mj.control.l1_drac import L1Config
    from drsil_mj.model import UAVModel
    from drsil_mj.plant.uav import UAVConfig
    from drsil_mj.timing import TimingConfig

    model = UAVModel(UAVConfig(), TimingConfig(horizon=1.0))
    x0 = np.zeros((2, 12))
    x0[:, 2] = 1.0
    tr = rollout(model, Constant(np.zeros(4)), x0, plant=Substepped(model, 2, kick=35), l1=L1Config())
    np.testing.assert_array_equal(tr.t, np.arange(201) * (model.dt / 2))
    assert tr.diverged.tolist() == [True, False] and tr.diverged_step[0] == 35
    assert np.isfinite(tr.x[0, :35]).all() and np.isnan(tr.x[0, 35:]).all() and np.isfinite(tr.x[1]).all()
    assert np.isfinite(tr.u_l1[0, :18]).all() and np.isnan(tr.u_l1[0, 18:]).all()
    assert np.isfinite(tr.predictor_error[0, :17]).all() and np.isnan(tr.predictor_error[0, 17:]).all()
    assert np.isfinite(tr.s[0, :2]).all() and np.isnan(tr.s[0, 2:]).all()  # tick 2 reads step 40 >= 35


def test_a_planners_nan_after_the_plant_diverged_is_not_blamed_on_the_planner():
    """Rollout 0 out of bounds at physics step 40, the last of tick 1's period (2 substeps per control step): the
    planner's NaN for it at tick 2, on the parked rollout, is no PlannerOutputWarning; the same NaN on a healthy
    rollout is one, and diverges it from tick 2's first physics step, 41."""
    import warnings

    from drsil_mj.model import UAVModel
    from drsil_mj.plant.uav import UAVConfig
    from drsil_mj.rollout import PlannerOutputWarning
    from drsil_mj.timing import TimingConfig

    model = UAVModel(UAVConfig(), TimingConfig(horizon=1.0))
    x0 = np.zeros((2, 12))
    x0[:, 2] = 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", PlannerOutputWarning)
        tr = rollout(model, NaNAtThirdTick(0), x0, plant=Substepped(model, 2, kick=40))
    assert tr.diverged.tolist() == [True, False] and tr.diverged_step[0] == 40
    with pytest.warns(PlannerOutputWarning, match=r"in 1 of 2 rollouts \(first at t = 0.2 s, rollout 0\)"):
        tr = rollout(model, NaNAtThirdTick(0), x0, plant=Substepped(model, 2))
    assert tr.diverged.tolist() == [True, False] and tr.diverged_step[0] == 41


def test_a_plant_instance_with_an_uncertainty_is_refused(model):
    """A Plant instance carries its own uncertainty: one given beside it was sampled and dropped (a nominal
    run that looked uncertain)."""
    from drsil_mj.plant.linear import LinearPlant

    with pytest.raises(ConfigError, match="a Plant instance carries its own, so pass uncertainty=None"):
        rollout(model, lambda s: np.zeros((s.shape[0], 4)), np.zeros((3, 12)), plant=LinearPlant(model, 3),
                uncertainty=UncertaintyConfig(), seed=1)


def test_metrics_skip_empty_windows_but_count_the_divergence(model, task):
    from drsil_mj.evaluation.metrics import per_rollout, summarize

    class Runaway:
        def act(self, s):
            a = np.zeros((s.shape[0], 4))
            a[0, 0] = 50.0  # rollout 0 is out of bounds within the first planner period
            return a

    x0 = np.zeros((4, 12))
    x0[:, 0], x0[:, 2] = -0.8, 1.0
    tr = rollout(model, Runaway(), x0)
    ref = rollout(model, Runaway(), x0)  # any reference on the same grid
    stats = per_rollout(tr, ref, task)
    assert np.isnan(stats.tracking_mse[0]) and np.isfinite(stats.tracking_mse[1:]).all()
    assert np.isnan(stats.imitation_gap[0]) and np.isfinite(stats.imitation_gap[1:]).all()
    m = summarize(stats, seed=0, n_bootstrap=50)
    assert m["diverged_rate"]["value"] == 0.25 and m["n_diverged"] == 1
    assert np.isfinite(m["tracking_rmse"]["value"])


def _out_of_bounds(block, cfg):
    """The loop's fast whole-block check (rollout._BoundsCheck) on one (T, N, 12) block."""
    return _BoundsCheck(cfg, block.shape[1])(block)


@pytest.mark.parametrize("bound", [3.0, 0.7, 9.9, 1.2])
def test_a_state_one_float_step_past_a_bound_is_flagged(bound):
    """The fast whole-block check agrees with the exact one at the bound itself (x / b rounds to 1 there)."""
    cfg = RolloutConfig(position_bound=bound, tilt_bound=bound)
    for col in (0, 1, 2, 6, 7):
        for sign in (1.0, -1.0):
            block = np.zeros((2, 3, 12))
            block[1, 1, col] = sign * bound  # on the bound: inside
            assert not _out_of_bounds(block, cfg).any() and not bad_states(block, cfg).any()
            block[1, 1, col] = sign * np.nextafter(bound, np.inf)  # one step past it: out
            assert _out_of_bounds(block, cfg).tolist() == [False, True, False] == bad_states(block, cfg).any(0).tolist()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_value_in_any_column_is_flagged_also_in_a_lanes_rows(bad):
    """The fast check's maximum and minimum over time carry a NaN or an infinity of any column (checked or not) into
    a failed comparison; on a lane's rows (a strided view of the record) it flags the same rollouts."""
    cfg = RolloutConfig()
    for col in range(12):
        for t in (0, 2):
            record = np.zeros((3, 6, 12))
            record[t, 4, col] = bad
            lane = record[:, 3:]  # rows 3..5, as MujocoLanes' record views
            assert _out_of_bounds(record, cfg).tolist() == [False] * 4 + [True, False]
            assert _out_of_bounds(lane, cfg).tolist() == [False, True, False] == bad_states(lane, cfg).any(0).tolist()


def test_yaw_is_not_bounded():
    """Only position, roll and pitch have bounds (RolloutConfig): a yaw far beyond the tilt bound is not a divergence,
    a roll just past it is."""
    cfg = RolloutConfig()
    block = np.zeros((2, 2, 12))
    block[1, 0, 8] = 3.0  # yaw, rad
    block[1, 1, 6] = np.nextafter(cfg.tilt_bound, np.inf)  # roll
    assert bad_states(block, cfg).any(0).tolist() == [False, True] == _out_of_bounds(block, cfg).tolist()


def test_a_stateful_planner_is_reset_before_every_rollout(model, expert, task):
    """A planner that integrates its error (state across calls) gives the same rollout twice: the loop calls its
    reset(n) first (without it the second run started from the first run's integral)."""

    class Integrating:
        def __init__(self):
            self.resets = []

        def reset(self, n):
            self.resets.append(n)
            self.integral = np.zeros((n, 4))

        def act(self, s):
            a = expert.act(s)
            self.integral += 0.01 * (s[:, [0, 1, 2, 8]] - s[:, 12:16])
            return a - 0.1 * self.integral

    planner = Integrating()
    x0 = np.zeros((3, 12))
    x0[:, 0], x0[:, 2] = [0.7, -0.6, 0.2], task.altitude
    first, second = rollout(model, planner, x0), rollout(model, planner, x0)
    assert planner.resets == [3, 3]
    np.testing.assert_array_equal(first.x, second.x)


def test_a_planner_that_changes_its_input_in_place_cannot_change_the_record(model, expert):
    class Centering:
        def act(self, s):
            a = expert.act(s)
            s -= 1.0  # e.g. a normalization written in place
            return a

    x0 = np.zeros((2, 12))
    x0[:, 2] = 1.0
    tr = rollout(model, Centering(), x0)
    np.testing.assert_array_equal(tr.s[..., :12], tr.x[:, :-1:10])  # the recorded inputs are the states
    np.testing.assert_array_equal(tr.x, rollout(model, expert, x0).x)


def test_a_torch_policy_with_a_reset_is_reset_too(model):
    import torch

    class Zero(torch.nn.Module):
        resets: list = []

        def reset(self, n):
            self.resets.append(n)

        def forward(self, s):
            return torch.zeros(s.shape[0], 4, dtype=s.dtype)

    module = Zero()
    rollout(model, module, np.zeros((2, 12)))
    assert module.resets == [2]


def test_the_readmes_planner_example_runs_as_written(tmp_path):
    """The README's own-planner example, verbatim, in a fresh interpreter: both plants, metrics printed."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    (snippet,) = [b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "class Margin" in b]
    r = subprocess.run([sys.executable, "-c", snippet], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert [ln.split()[0] for ln in lines] == ["linear", "mujoco"] and all(ln.endswith(" 0") for ln in lines), lines
    assert all("'ci95'" in ln for ln in lines)
    # The baseline keeps its reference 0.1 m inside the safe set: no rollout violates on either plant (measured
    # 0.0 on both, imitation gap ~0.17 m), while the expert itself violates in every rollout.
    assert [float(ln.split()[-2]) for ln in lines] == [0.0, 0.0]


def test_the_loop_runs_numpy_s_blas_on_one_thread_and_restores_it(model, expert):
    """While the closed loop runs, numpy's BLAS has one thread (its own threads only spin against the plant's
    background thread on products this small); the caller's setting is back afterwards, also after an error."""
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads():
        return {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    seen = []

    class Watching:
        def act(self, s):
            seen.append(blas_threads())
            return expert.act(s)

    x0 = np.zeros((4, 12))
    with threadpool_limits(limits=2, user_api="blas"):
        before = blas_threads()
        assert before and set(before.values()) == {2}
        rollout(model, Watching(), x0, uncertainty=UncertaintyConfig())
        assert seen and all(set(s.values()) == {1} for s in seen)
        assert blas_threads() == before

        class Failing:
            def act(self, s):
                raise RuntimeError("planner failed")

        with pytest.raises(RuntimeError, match="planner failed"):
            rollout(model, Failing(), x0)
        assert blas_threads() == before
