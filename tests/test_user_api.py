"""What a first-time user of the Python API meets: own planners, own plants, wrong inputs (README, "Your own
planner, from Python"). Each case is small: a horizon of 0.5 s and a few rollouts."""

import numpy as np
import pytest
import torch

from drsil_mj.config import ConfigError
from drsil_mj.evaluation.monte_carlo import evaluate
from drsil_mj.initial_conditions import EVAL_LAW, sample_initial_conditions
from drsil_mj.model import UAVModel
from drsil_mj.planner.expert import ExpertConfig, ExpertPlanner
from drsil_mj.plant.linear import LinearPlant
from drsil_mj.plant.uncertainty import UncertaintyConfig
from drsil_mj.rollout import rollout
from drsil_mj.task import TaskConfig
from drsil_mj.timing import TimingConfig


@pytest.fixture(scope="module")
def short():
    return UAVModel(timing=TimingConfig(horizon=0.5)), TaskConfig()


class SlowPlant:
    """A user's plant of the Plant protocol: x+ = A' x + B U with a slower A' = I + 0.8 A_mu dt."""

    name, substeps = "slow", 1

    def __init__(self, model, n, write_out=True):
        self.n, self.dt, self.t = n, model.dt, 0.0
        self.A, self.B, self.write_out = np.eye(12) + 0.8 * model.A_mu * model.dt, model.B, write_out

    def reset(self, x0):
        self.x, self.t = np.array(x0, dtype=float), 0.0
        return self.x.copy()

    def step(self, U, out=None):
        self.x = self.x @ self.A.T + U @ self.B.T
        self.t += self.dt
        if out is not None and self.write_out:
            out[0] = self.x
            return out
        return self.x[None].copy()  # a new array, not written into `out`

    def quarantine(self, mask, x0):
        self.x[mask] = x0[mask]
        return self.x.copy()


def test_a_plant_that_returns_its_states_is_recorded(short):
    """The record was np.empty: a plant that returned its states rather than writing them into `out` left
    uninitialized memory in the trajectory (zeros, or NaN flagged as divergence), silently."""
    model, task = short
    expert = ExpertPlanner(task)
    x0, d0 = sample_initial_conditions(EVAL_LAW, task, 3, 0, "evaluate")
    writes = rollout(model, expert, x0, d0, plant=SlowPlant(model, 3))
    returns = rollout(model, expert, x0, d0, plant=SlowPlant(model, 3, write_out=False))
    assert not returns.diverged.any()
    np.testing.assert_array_equal(returns.x, writes.x)


def test_a_plant_of_the_wrong_kind_is_named(short):
    model, task = short
    x0, d0 = sample_initial_conditions(EVAL_LAW, task, 2, 0, "evaluate")
    for plant in (None, SlowPlant, object()):
        with pytest.raises(TypeError, match="Plant protocol"):
            rollout(model, ExpertPlanner(task), x0, d0, plant=plant)


def test_linear_plant_options_are_checked(short):
    model, task = short
    with pytest.raises(ConfigError, match="linear plant: unknown plant option.*'foo'.*allowed: block, background"):
        evaluate(ExpertPlanner(task), model=model, task=task, n=2, plant_options={"foo": 1})


def test_linear_plant_takes_a_realization_of_its_size(short):
    model, _ = short
    with pytest.raises(TypeError, match=r"not its law: pass uncertainty.sample\(seed, 3\)"):
        LinearPlant(model, 3, UncertaintyConfig())
    with pytest.raises(ValueError, match="holds 5 rollouts; the LinearPlant holds 3"):
        LinearPlant(model, 3, UncertaintyConfig().sample(0, 5))


def test_the_rigid_body_plants_take_a_realization_of_their_size(short):
    """The same checks on MujocoPlant and on MujocoLanes (whose realization is split over its lanes), before
    anything is compiled."""
    from drsil_mj.plant.mujoco import MujocoLanes, MujocoPlant

    model, _ = short
    for cls in (MujocoPlant, MujocoLanes):
        with pytest.raises(TypeError, match=rf"{cls.__name__} takes a realization of the uncertainty, not its law"):
            cls(model, 4, UncertaintyConfig())
        with pytest.raises(ValueError, match=rf"holds 5 rollouts; the {cls.__name__} holds 4"):
            cls(model, 4, UncertaintyConfig().sample(0, 5))


class Dropout(torch.nn.Module):
    """A planner module with dropout, left in training mode (a fresh module's state)."""

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(16, 4)
        self.drop = torch.nn.Dropout(0.5)
        with torch.no_grad():
            self.lin.weight.mul_(1e-3)

    def forward(self, s):
        return self.drop(self.lin(s))


def test_a_torch_planner_runs_in_eval_mode(short):
    """In training mode dropout drew from torch's global generator: the same seed gave other numbers."""
    model, task = short
    net = Dropout()
    assert net.training
    a = evaluate(net, model=model, task=task, n=2, seed=0, n_bootstrap=0)
    b = evaluate(net, model=model, task=task, n=2, seed=0, n_bootstrap=0)
    np.testing.assert_array_equal(a.trajectory.x, b.trajectory.x)
    assert net.training and net.drop.training  # the user's flags are given back
    net.lin.eval()
    evaluate(net, model=model, task=task, n=2, seed=0, n_bootstrap=0)
    assert net.training and not net.lin.training and net.drop.training


def test_overlapping_rollouts_of_one_module_share_its_eval_mode():
    """Two rollouts of one module that overlap (two threads, or one inside another) each wrap it in its own
    TorchPlanner: the first to end must not put the module back in training mode under the other, and the last
    gives back the user's flags."""
    from drsil_mj.planner.base import TorchPlanner

    net = Dropout()
    first, second = TorchPlanner(net), TorchPlanner(net)
    with first.evaluating():
        with second.evaluating():
            assert not net.training and not net.drop.training
        assert not net.training and not net.drop.training  # the other rollout still runs
    first_ctx, second_ctx = first.evaluating(), second.evaluating()
    first_ctx.__enter__()
    second_ctx.__enter__()
    first_ctx.__exit__(None, None, None)  # the first to start ends first (threads): the second still in eval
    assert not net.training
    second_ctx.__exit__(None, None, None)
    assert net.training and net.drop.training


def test_a_torch_planner_returning_no_tensor_is_named(short):
    model, task = short

    class Pair(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(16, 4)

        def forward(self, s):
            return self.lin(s), None

    with pytest.raises(TypeError, match="Pair returned a tuple; its forward must return one tensor"):
        evaluate(Pair(), model=model, task=task, n=2, n_bootstrap=0)


def test_evaluate_names_its_own_arguments(short):
    model, task = short
    with pytest.raises(ConfigError, match="evaluate.n must be an integer >= 1, got 0"):
        evaluate(ExpertPlanner(task), model=model, task=task, n=0)
    with pytest.raises(TypeError, match="evaluate's model must be a UAVModel .*got NoneType"):
        evaluate(ExpertPlanner(task), model=None, task=task, n=2)
    with pytest.raises(TypeError, match="evaluate's task must be a TaskConfig .*got NoneType"):
        evaluate(ExpertPlanner(task), model=model, task=None, n=2)


def test_an_expert_of_another_planner_period_is_refused():
    """README: pass expert=ExpertPlanner(task, ExpertConfig(...)); at a planner period other than the default 0.1 s
    that expert's reference rotated at the wrong rate, and the gap of the right expert came out 0.9 m."""
    task = TaskConfig()
    model = UAVModel(timing=TimingConfig(planner_period=0.2, horizon=0.6))
    right = ExpertPlanner(task, planner_period=0.2)
    ev = evaluate(right, model=model, task=task, n=2, n_bootstrap=0, expert=ExpertPlanner(task, planner_period=0.2))
    assert ev.metrics["imitation_gap_mean"]["value"] == 0.0
    with pytest.raises(ConfigError, match="planner_period = 0.1 s differs from the model's"):
        evaluate(right, model=model, task=task, n=2, expert=ExpertPlanner(task, ExpertConfig()))


def test_clips_from_an_evaluation(short, tmp_path):
    from drsil_mj.presentation.video import Clip, render_video

    model, task = short
    ev = evaluate(ExpertPlanner(task), model=model, task=task, n=2, n_bootstrap=0)
    clip = Clip.from_trajectory(ev, 1)
    np.testing.assert_array_equal(clip.x, ev.trajectory.x[1])
    with pytest.raises(TypeError, match="render_video takes Clips, got Trajectory"):
        render_video([ev.trajectory], tmp_path / "v.mp4", task=task, announce=None)
