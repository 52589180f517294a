"""Bad input is rejected at construction with the field's name and the allowed values."""

import math

import pytest

from drsil_mj.config import ConfigError
from drsil_mj.demos import DemoConfig
from drsil_mj.initial_conditions import InitialConditionConfig
from drsil_mj.planner.expert import ExpertConfig
from drsil_mj.plant.uav import UAVConfig
from drsil_mj.plant.uncertainty import UncertaintyConfig
from drsil_mj.task import TaskConfig
from drsil_mj.timing import TimingConfig


@pytest.mark.parametrize(
    "build, fragments",
    [
        (lambda: TimingConfig(dt=0.03), ["planner_period", "multiple of", "dt"]),
        (lambda: TimingConfig(horizon=15.05), ["horizon", "multiple of", "planner_period"]),
        (lambda: TimingConfig(dt=0.0), ["dt", "> 0"]),
        (lambda: DemoConfig(n_rollouts=0), ["n_rollouts", ">= 1"]),
        (lambda: DemoConfig(steps=-3), ["steps", ">= 1"]),
        (lambda: UncertaintyConfig(n_sinusoids=0), ["n_sinusoids", ">= 1"]),
        (lambda: UAVConfig(psi_0=math.inf), ["psi_0", "finite"]),
        (lambda: UAVConfig(J_x=math.nan), ["J_x", "finite"]),
        (lambda: UAVConfig(J_z=-0.02), ["J_z", "> 0"]),
        (lambda: UAVConfig(R=(1.0, 0.1, 0.1)), ["R", "4 entries"]),
        (lambda: UAVConfig(R=(1.0, 0.0, 0.1, 0.1)), ["R[1]", "> 0"]),
        # No weight on p_y (or all weights zero): no LQR gain stabilizes the UAV (python-control failed with an
        # error naming no field, or, for Q = 0, returned K = 0 and a B_c without rank).
        (lambda: UAVConfig(Q=(10.0, 0.0, 100.0) + (0.0,) * 5 + (10.0,) + (0.0,) * 3), ["Q[1]", "p_y", "> 0"]),
        (lambda: UAVConfig(Q=(0.0,) * 12), ["Q[0]", "p_x", "> 0"]),
        (lambda: UAVConfig(Q=(1.0,) * 8 + (0.0,) + (1.0,) * 3), ["Q[8]", "psi", "> 0"]),
        (lambda: ExpertConfig(radial_gain=1.5), ["radial_gain", "(0.0, 1.0]"]),
        (lambda: TaskConfig(safe_halfplanes=((0.0, 0.0, 1.0),)), ["safe_halfplanes[0]", "non-zero"]),
        (lambda: InitialConditionConfig(angle_range=(1.0, 0.5)), ["angle_range", "low < high"]),
        (lambda: UncertaintyConfig(amplitude_ranges=((0.1, 0.0),) * 4), ["amplitude_ranges[0]", "low <= high"]),
    ],
)
def test_bad_values_name_the_field_and_range(build, fragments):
    with pytest.raises(ConfigError) as e:
        build()
    for f in fragments:
        assert f in str(e.value), (f, str(e.value))


def test_unknown_option_lists_the_allowed_ones():
    with pytest.raises(ConfigError) as e:
        UAVConfig.from_dict({"mass": 1.0, "masss": 2.0})
    msg = str(e.value)
    assert "'masss'" in msg and "allowed" in msg and "psi_0" in msg


def test_from_dict_round_trip():
    cfg = UncertaintyConfig(n_sinusoids=3, amplitude_scale=2.0)
    assert UncertaintyConfig.from_dict(cfg.to_dict()) == cfg
    d = DemoConfig(n_rollouts=3, initial=InitialConditionConfig(radial_halfwidth=0.05))
    assert DemoConfig.from_dict(d.to_dict()) == d


def test_configs_are_frozen():
    cfg = UAVConfig()
    with pytest.raises(Exception):
        cfg.mass = 2.0  # type: ignore[misc]
