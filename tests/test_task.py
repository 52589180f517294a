"""The circle-following task's geometry and its validation (drsil_mj.task)."""

import numpy as np
import pytest

from drsil_mj.config import ConfigError
from drsil_mj.task import TaskConfig


def test_the_radial_error_is_measured_from_the_centre():
    """Points 0.1 m outside and 0.3 m inside a circle centred off the origin (a centre at the origin hides a
    missing offset)."""
    task = TaskConfig(center=(1.0, -0.5))
    angles = np.array([0.3, 2.0, 4.0])
    ring = np.stack([np.cos(angles), np.sin(angles)], -1)
    for r, expected in ((0.9, 0.1), (0.5, 0.3)):
        p = np.concatenate([np.array([1.0, -0.5]) + r * ring, np.ones((3, 1))], -1)  # (3, 3): z is ignored
        np.testing.assert_allclose(task.radial_error(p), expected, atol=1e-12)


@pytest.mark.parametrize("field", ["radius", "angular_speed"])
@pytest.mark.parametrize("value", [0.0, -0.8])
def test_radius_and_angular_speed_must_be_positive(field, value):
    with pytest.raises(ConfigError, match=f"TaskConfig.{field}"):
        TaskConfig(**{field: value})
