"""Your own controller in L1-DRAC's slot, U = U* + U_a (drsil_mj.control.augmentation): the protocol, L1-DRAC
through it, a user's disturbance observer, lanes, and wrong input."""

import functools

import numpy as np
import pytest

from drsil_mj.config import ConfigError
from drsil_mj.control.augmentation import l1_drac
from drsil_mj.control.l1_drac import L1DRAC, L1Config
from drsil_mj.evaluation.monte_carlo import evaluate
from drsil_mj.model import UAVModel
from drsil_mj.plant.uncertainty import Uncertainty, UncertaintyConfig
from drsil_mj.rollout import rollout
from drsil_mj.task import TaskConfig
from drsil_mj.timing import TimingConfig


@pytest.fixture(scope="module")
def short():
    return UAVModel(timing=TimingConfig(horizon=2.0))


def _x0(n):
    x0 = np.zeros((n, 12))
    x0[:, 0], x0[:, 1], x0[:, 2] = -0.8, 0.05 * np.arange(n), 1.0
    return x0


class Hold:
    """Keeps the reference where it is (Delta d = 0); row-wise."""

    rowwise = True

    def act(self, s):
        return np.zeros((s.shape[0], 4))


class Observer:
    """A user's disturbance observer: the step's input disturbance that the Euler model x+ = A x + B U did not
    predict, by least squares through B, cancelled through a first-order filter (gain ``a`` per step)."""

    rowwise = True
    built: list = []

    def __init__(self, model, n, plant, a=0.1):
        self.A, self.B, self.n, self.a = model.A, model.B, n, a
        self.B_pinv = np.linalg.pinv(model.B)
        self.resets = []
        Observer.built.append(n)

    def reset(self, x0, mask=None):
        self.resets.append(None if mask is None else mask.copy())
        if mask is None:
            self.x, self.u = x0.copy(), np.zeros((self.n, 4))
        else:
            self.x[mask], self.u[mask] = x0[mask], 0.0

    def input(self):
        return self.u

    def update(self, x_next, U_star):
        residual = x_next - self.x @ self.A.T - (U_star + self.u) @ self.B.T
        self.u = (1 - self.a) * self.u - self.a * (residual @ self.B_pinv.T)
        self.x = x_next.copy()
        return residual  # recorded as predictor_error


def _same(a, b):
    for f in ("x", "s", "a", "u_l1", "predictor_error", "diverged_step"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_l1_drac_through_the_slot_is_l1_drac(short):
    """augmentation=l1_drac(cfg), and a plain function that builds L1DRAC (the checked path of a user's
    factory), give l1=cfg's trajectory bit for bit: the slot adds nothing of its own."""
    cfg, unc, x0 = L1Config(), UncertaintyConfig(), _x0(6)
    ref = rollout(short, Hold(), x0, uncertainty=unc, l1=cfg, seed=3)
    assert np.abs(ref.u_l1).max() > 1e-3 and np.isfinite(ref.predictor_error).all()
    _same(rollout(short, Hold(), x0, uncertainty=unc, augmentation=l1_drac(cfg), seed=3), ref)
    _same(rollout(short, Hold(), x0, uncertainty=unc, augmentation=lambda m, n, p: L1DRAC(m, cfg, n, plant=p),
                  seed=3), ref)


@pytest.mark.parametrize("plant", ["linear", "mujoco"])
def test_a_zero_augmentation_changes_nothing(short, expert, plant):
    """An augmentation whose input is always zero leaves the states bit for bit as without one (both plants,
    under the paper's uncertainty); its u_l1 is recorded as zeros, its predictor_error (update returns None) NaN."""

    class Zero:
        rowwise = True

        def __init__(self, model, n, plant):
            self.n = n

        def reset(self, x0, mask=None):
            pass

        def input(self):
            return np.zeros((self.n, 4))

        def update(self, x_next, U_star):
            return None

    x0, unc = _x0(4), UncertaintyConfig()
    plain = rollout(short, expert, x0, plant=plant, uncertainty=unc, seed=1)
    zero = rollout(short, expert, x0, plant=plant, uncertainty=unc, augmentation=Zero, seed=1)
    np.testing.assert_array_equal(zero.x, plain.x)
    assert (zero.u_l1 == 0).all() and np.isnan(zero.predictor_error).all()


def test_a_users_disturbance_observer_cancels_a_constant_matched_disturbance(short):
    """Under a constant disturbance H in the reference channels (no noise), the observer's input converges to
    -H (its residual is exactly B H while it has not: a first-order filter of gain 0.1 per step, so within
    0.9^100 < 3e-5 of -H after 1 s) and the state returns toward the undisturbed one: what is left at 2 s is the
    transient of the first tenths of a second, before U_a has converged, decaying through the LQR loop (measured
    0.7 % of the deviation without the observer). The residual it returns is recorded as predictor_error."""
    H = np.array([0.04, -0.03, 0.02, 0.05])
    const = Uncertainty(H_mu=lambda x, t: np.broadcast_to(H, (x.shape[0], 4)).copy(), aleatoric=False)
    x0 = _x0(3)
    tr = rollout(short, Hold(), x0, uncertainty=const, augmentation=Observer)
    k = round(1.0 / short.dt)
    np.testing.assert_allclose(tr.u_l1[:, k:], np.broadcast_to(-H, tr.u_l1[:, k:].shape), atol=3e-5 * 0.05)
    np.testing.assert_allclose(tr.predictor_error[:, 0], np.broadcast_to(H @ short.B.T, (3, 12)), atol=1e-15)
    nominal = rollout(short, Hold(), x0)
    plain = rollout(short, Hold(), x0, uncertainty=const)
    dev, dev_plain = (np.abs(t.x[:, -1] - nominal.x[:, -1]).max() for t in (tr, plain))
    assert dev < 0.02 * dev_plain and dev_plain > 1e-2


def test_factories_run_per_lane_only_when_row_wise(short, expert):
    """On the MuJoCo plant's lanes (2 for 4 rows), a row-wise factory is built once per lane with its rows; one
    that does not declare rowwise is built once for all rows, and the closed loop is then a single loop."""

    class Coupled(Observer):
        rowwise = False

    Observer.built.clear()
    rollout(short, expert, _x0(4), plant="mujoco", augmentation=Observer)
    assert Observer.built == [2, 2]
    Observer.built.clear()
    rollout(short, expert, _x0(4), plant="mujoco", augmentation=Coupled)
    assert Observer.built == [4]
    Observer.built.clear()  # a functools.partial of a row-wise class is row-wise, and named after the class
    tr = rollout(short, expert, _x0(4), plant="mujoco", augmentation=functools.partial(Observer, a=0.2))
    assert Observer.built == [2, 2] and tr.augmentation.endswith("Observer")


def test_a_diverged_rollout_restarts_its_rows_only(short):
    """A rollout that diverges under the augmentation is flagged, put back to x0, and the augmentation is told
    which rows restart (reset(x0, mask)), after its first reset(x0) of all rows."""
    built = []

    class Kick(Observer):
        def __init__(self, model, n, plant):
            super().__init__(model, n, plant)
            built.append(self)

        def input(self):
            u = self.u.copy()
            u[0, 2] += 1e3  # a thrust reference far off on row 0 alone
            return u

    tr = rollout(short, Hold(), _x0(3), augmentation=Kick)
    assert tr.diverged.tolist() == [True, False, False]
    (aug,) = built
    assert aug.resets[0] is None and [m.tolist() for m in aug.resets[1:]] == [[True, False, False]]
    assert np.isnan(tr.u_l1[0, -1]).all() and np.isfinite(tr.u_l1[1:]).all()


def test_evaluate_takes_an_augmentation(short):
    """evaluate(augmentation=...) runs it: the observer shrinks the imitation gap under the paper's uncertainty
    (n = 10, 2 s on the linear plant, seed 0: measured 0.092 m without it, 0.036 m with it; L1-DRAC 0.059 m)."""
    task = TaskConfig()
    from drsil_mj.planner.expert import ExpertPlanner

    expert = ExpertPlanner(task)
    gaps = [evaluate(expert, model=short, task=task, uncertainty=UncertaintyConfig(), n=10, n_bootstrap=0,
                     **kw).metrics["imitation_gap_mean"]["value"] for kw in ({}, {"augmentation": Observer})]
    assert gaps[1] < 0.6 * gaps[0]


def test_wrong_augmentations_are_refused_before_the_loop(short, expert):
    x0 = _x0(2)

    class NoUpdate:
        def __init__(self, model, n, plant):
            pass

        def reset(self, x0, mask=None):
            pass

        def input(self):
            return np.zeros((2, 4))

    class BadShape(Observer):
        def input(self):
            return np.zeros(4)

    class BadError(Observer):
        def update(self, x_next, U_star):
            super().update(x_next, U_star)
            return np.zeros((2, 4))

    class TwoArgs(Observer):
        def __init__(self, model, n):
            super().__init__(model, n, None)

    class NoMask(Observer):
        def reset(self, x0):
            super().reset(x0)

    class OneArgUpdate(Observer):
        def update(self, x_next):
            return None

    class MaskRequired(Observer):
        def reset(self, x0, mask):
            super().reset(x0, mask)

    with pytest.raises(ConfigError, match="not both"):
        rollout(short, expert, x0, l1=L1Config(), augmentation=Observer)
    with pytest.raises(TypeError, match="an instance: pass its class"):
        rollout(short, expert, x0, augmentation=Observer(short, 2, None))
    with pytest.raises(TypeError, match="must be a factory"):
        rollout(short, expert, x0, augmentation="observer")
    with pytest.raises(TypeError, match="lacks update"):
        rollout(short, expert, x0, augmentation=NoUpdate)
    with pytest.raises(ValueError, match=r"input\(\) returned shape \(4,\), expected \(2, 4\)"):
        rollout(short, expert, x0, augmentation=BadShape)
    with pytest.raises(ValueError, match=r"update\(\) returned shape \(2, 4\), expected \(2, 12\)"):
        rollout(short, expert, x0, augmentation=BadError)
    with pytest.raises(ConfigError, match="l1 must be an L1Config"):
        rollout(short, expert, x0, l1=0.5)
    with pytest.raises(ConfigError, match="got type: your own controller's factory goes in augmentation="):
        rollout(short, expert, x0, l1=Observer)
    with pytest.raises(TypeError, match=r"pass l1=L1Config\(...\)"):
        rollout(short, expert, x0, augmentation=L1DRAC)
    # signatures, checked when the augmentation is built (a reset without mask would otherwise fail only when a
    # rollout first diverges, mid-run)
    with pytest.raises(TypeError, match=r"factory must be callable as factory\(model, n, plant\)"):
        rollout(short, expert, x0, augmentation=TwoArgs)
    with pytest.raises(TypeError, match=r"NoMask's reset must be callable as reset\(x0, mask=None\)"):
        rollout(short, expert, x0, augmentation=NoMask)
    with pytest.raises(TypeError, match=r"update must be callable as update\(x_next, U_star\)"):
        rollout(short, expert, x0, augmentation=OneArgUpdate)
    with pytest.raises(TypeError, match=r"MaskRequired's reset must be callable as reset\(x0, mask=None\)"):
        rollout(short, expert, x0, augmentation=MaskRequired)
    with pytest.raises(ConfigError, match=r"got type: pass l1=L1Config\(...\)"):
        rollout(short, expert, x0, l1=L1DRAC)
    with pytest.raises(ConfigError, match="not both"):  # evaluate: before its expert reference runs
        evaluate(expert, model=short, task=TaskConfig(), n=2, l1=L1Config(), augmentation=Observer)


def test_the_readmes_controller_example_runs_as_written(tmp_path):
    """The README's own-controller example, verbatim, in a fresh interpreter: on both plants L1-DRAC and the
    observer each shrink the expert's imitation gap under the paper's uncertainty (the README quotes the
    measured 0.166 / 0.098 / 0.055 m linear, 0.160 / 0.093 / 0.053 m rigid body), with no rollout diverged."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    (snippet,) = [b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "class DisturbanceObserver" in b]
    r = subprocess.run([sys.executable, "-c", snippet], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rows = [ln.split() for ln in r.stdout.splitlines()]
    assert [row[:2] for row in rows] == [[p, m] for p in ("linear", "mujoco") for m in ("none", "L1-DRAC", "observer")]
    assert all(row[3] == "0" for row in rows)
    for none, l1, observer in (rows[:3], rows[3:]):
        assert max(float(l1[2]), float(observer[2])) < 0.7 * float(none[2])


def test_what_an_augmentation_is_given_is_its_own_copy(short):
    """x_next is a view of the trajectory's record (on the linear plant's general path, its state too), U_star
    the loop's own reference, x0 the plant's state: a controller that writes into what it is given changes
    nothing of the run (the same trajectory as the same controller without the writes), on the fast path and
    on the general one (a callable H_mu)."""

    class Writes(Observer):
        def reset(self, x0, mask=None):
            super().reset(x0, mask)
            x0 += 1.0

        def update(self, x_next, U_star):
            err = super().update(x_next, U_star)
            x_next[:, 5] += 0.5
            U_star += 0.001
            return err

    const = Uncertainty(H_mu=lambda x, t: np.full((x.shape[0], 4), 0.03), aleatoric=False)
    for unc in (UncertaintyConfig(), const):
        clean = rollout(short, Hold(), _x0(2), uncertainty=unc, augmentation=Observer, seed=5)
        _same(rollout(short, Hold(), _x0(2), uncertainty=unc, augmentation=Writes, seed=5), clean)


def test_a_non_finite_input_is_named_as_the_cause(short):
    """An augmentation's NaN (or inf) input on a healthy rollout is flagged diverged, and an
    AugmentationOutputWarning names the augmentation, the rollout and the time (as a planner's NaN gets a
    PlannerOutputWarning); L1-DRAC on a healthy run gives none."""
    import warnings

    from drsil_mj.rollout import AugmentationOutputWarning

    class NaNAt(Observer):
        def input(self):
            self.k = getattr(self, "k", -1) + 1
            u = self.u.copy()
            if self.k == 54:
                u[1] = np.inf
            return u

    with pytest.warns(AugmentationOutputWarning, match=r"non-finite inputs in 1 of 3 rollouts \(first at "
                      r"t = 0.54 s, rollout 1\)"):
        tr = rollout(short, Hold(), _x0(3), augmentation=NaNAt)
    assert tr.diverged.tolist() == [False, True, False]
    with warnings.catch_warnings():
        warnings.simplefilter("error", AugmentationOutputWarning)
        rollout(short, Hold(), _x0(3), uncertainty=UncertaintyConfig(), l1=L1Config())


def test_the_record_names_the_augmentation_and_a_saved_evaluation_keeps_it(short, tmp_path):
    """Trajectory.augmentation says what filled the slot ("L1-DRAC", the factory's name, None); Evaluation.save
    and load keep it, with u_l1 and predictor_error."""
    from drsil_mj.evaluation.monte_carlo import Evaluation
    from drsil_mj.planner.expert import ExpertPlanner

    task = TaskConfig()
    expert = ExpertPlanner(task)
    assert rollout(short, Hold(), _x0(2)).augmentation is None
    assert rollout(short, Hold(), _x0(2), l1=L1Config()).augmentation == "L1-DRAC"
    ev = evaluate(expert, model=short, task=task, uncertainty=UncertaintyConfig(), n=3, n_bootstrap=0,
                  augmentation=Observer)
    assert ev.trajectory.augmentation.endswith("test_augmentation.Observer")
    back = Evaluation.load(ev.save(tmp_path / "ev")).trajectory
    assert back.augmentation == ev.trajectory.augmentation
    np.testing.assert_array_equal(back.u_l1, ev.trajectory.u_l1)
    np.testing.assert_array_equal(back.predictor_error, ev.trajectory.predictor_error)
    assert np.isfinite(back.predictor_error).all()
