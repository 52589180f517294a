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


def test_constraints_of_unequal_half_planes():
    """Rows c_j^T and offsets d_j of two half-planes that differ in normal, norm and offset (the paper's two share
    d_j = 0.8, which hides an offset taken from the wrong plane), and the depth normalized by ||c_j||."""
    task = TaskConfig(safe_halfplanes=((1.0, 0.0, 0.8), (0.0, 2.0, 0.5)))
    C, d = task.constraint_matrix()
    expected = np.zeros((2, 12))
    expected[0, 0], expected[1, 1] = 1.0, 2.0
    np.testing.assert_array_equal(C, expected)
    np.testing.assert_array_equal(d, [0.8, 0.5])
    p = np.array([[0.3, 0.1, 1.0], [0.9, 0.0, 1.0]])
    np.testing.assert_allclose(task.constraint_values(p), [[-0.5, -0.3], [0.1, -0.5]], atol=1e-15)
    np.testing.assert_allclose(task.violation_depth(p), [-0.15, 0.1], atol=1e-15)
