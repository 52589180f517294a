"""The initial-condition distribution D of Section II-A (DESIGN.md, "Demonstrations").

Initial positions lie uniformly within ``radial_halfwidth`` of the circle
(radius R + U[-w, w]) at angles uniform in ``angle_range``, at the task's
altitude and yaw, at rest; the planner's reference starts at the initial
position and yaw, d_0 = (p_0, psi_0). Demonstrations draw angles from the whole
circle, evaluations from its left quarter [3 pi/4, 5 pi/4] (paper, Fig. 1).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .config import Config, ConfigError, check_finite, check_nonnegative, check_int, check_sequence
from .seeding import rollout_uniforms
from .task import TaskConfig

__all__ = ["InitialConditionConfig", "DEMO_LAW", "EVAL_LAW", "sample_initial_conditions"]


@dataclasses.dataclass(frozen=True)
class InitialConditionConfig(Config):
    """The law of the initial conditions (positions near the circle, at rest)."""

    radial_halfwidth: float = 0.1
    """w in m (>= 0): the initial radius is uniform in [R - w, R + w]."""
    angle_range: tuple[float, float] = (0.0, 2.0 * math.pi)
    """[low, high) of the uniform initial angle in rad (low < high)."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_nonnegative(o, "radial_halfwidth", self.radial_halfwidth)
        if len(check_sequence(o, "angle_range", self.angle_range, "(low, high)")) != 2:
            raise ConfigError(f"{o}.angle_range must be (low, high), got {self.angle_range!r}")
        lo = check_finite(o, "angle_range[0]", self.angle_range[0])
        hi = check_finite(o, "angle_range[1]", self.angle_range[1])
        if not lo < hi:
            raise ConfigError(f"{o}.angle_range must have low < high, got {self.angle_range!r}")
        object.__setattr__(self, "angle_range", (lo, hi))


DEMO_LAW = InitialConditionConfig()
EVAL_LAW = InitialConditionConfig(angle_range=(0.75 * math.pi, 1.25 * math.pi))


def sample_initial_conditions(
    law: InitialConditionConfig, task: TaskConfig, n: int, seed: int, purpose: str, *, start: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(x0 (n, 12), d0 (n, 4)) for rollouts start..start+n-1, each from its own stream."""
    check_int("sample_initial_conditions", "n", n)
    if task.radius - law.radial_halfwidth <= 0:
        raise ConfigError(
            f"InitialConditionConfig.radial_halfwidth = {law.radial_halfwidth} must be < the circle radius "
            f"{task.radius}"
        )
    x0 = np.zeros((n, 12))
    u = rollout_uniforms(seed, n, "initial", purpose, 2, start=start)  # each rollout's first two, of its own stream
    (r_lo, r_hi), (a_lo, a_hi) = (-law.radial_halfwidth, law.radial_halfwidth), law.angle_range
    for i in range(n):  # as Generator.uniform(low, high) maps them: low + (high - low) u
        r = task.radius + (r_lo + (r_hi - r_lo) * u[i, 0])
        ang = a_lo + (a_hi - a_lo) * u[i, 1]
        x0[i, 0] = task.center[0] + r * math.cos(ang)
        x0[i, 1] = task.center[1] + r * math.sin(ang)
    x0[:, 2] = task.altitude
    x0[:, 8] = task.yaw
    d0 = x0[:, [0, 1, 2, 8]].copy()
    return x0, d0
