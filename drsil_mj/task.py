"""The case study's task (paper, Section IV): follow a circle next to an unsafe region.

The UAV follows the horizontal circle of radius 0.8 m centred at the origin,
counter-clockwise, at a fixed altitude and yaw. The safe region is the polytope
{c_j^T x <= d_j} of Section III-C; the paper's is {x <= 0.8, y <= 0.8}, i.e.
the unsafe region is x > 0.8 or y > 0.8. The circle touches both boundaries.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .config import Config, ConfigError, check_finite, check_positive, check_sequence

__all__ = ["TaskConfig"]


@dataclasses.dataclass(frozen=True)
class TaskConfig(Config):
    """Geometry of the circle-following task and its safe set."""

    radius: float = 0.8
    """Circle radius R in m (> 0)."""
    center: tuple[float, float] = (0.0, 0.0)
    """Circle centre (x, y) in m."""
    altitude: float = 1.0
    """Flight altitude z in m (finite; 1 m keeps the MuJoCo body above its floor)."""
    yaw: float = 0.0
    """Yaw to hold, rad (finite)."""
    angular_speed: float = 4.0 * math.pi / 15.0
    """Angular speed along the circle in rad/s (> 0, counter-clockwise); default: two laps in 15 s."""
    safe_halfplanes: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.8), (0.0, 1.0, 0.8))
    """Safe set as half-planes (c_x, c_y, b): c_x x + c_y y <= b; default x <= 0.8, y <= 0.8."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_positive(o, "radius", self.radius)
        if len(check_sequence(o, "center", self.center, "(x, y)")) != 2:
            raise ConfigError(f"{o}.center must be (x, y), got {self.center!r}")
        for i, c in enumerate(self.center):
            check_finite(o, f"center[{i}]", c)
        check_finite(o, "altitude", self.altitude)
        check_finite(o, "yaw", self.yaw)
        check_positive(o, "angular_speed", self.angular_speed)
        if len(check_sequence(o, "safe_halfplanes", self.safe_halfplanes, "of (c_x, c_y, b) half-planes")) == 0:
            raise ConfigError(f"{o}.safe_halfplanes must hold at least one (c_x, c_y, b) half-plane")
        planes = []
        for j, h in enumerate(self.safe_halfplanes):
            if len(check_sequence(o, f"safe_halfplanes[{j}]", h, "(c_x, c_y, b)")) != 3:
                raise ConfigError(f"{o}.safe_halfplanes[{j}] must be (c_x, c_y, b), got {h!r}")
            cx, cy, b = (check_finite(o, f"safe_halfplanes[{j}][{i}]", v) for i, v in enumerate(h))
            if cx == 0.0 and cy == 0.0:
                raise ConfigError(f"{o}.safe_halfplanes[{j}] has c = (0, 0); a half-plane needs a non-zero normal")
            planes.append((cx, cy, b))
        object.__setattr__(self, "center", tuple(float(c) for c in self.center))
        object.__setattr__(self, "safe_halfplanes", tuple(planes))

    @property
    def n_constraints(self) -> int:
        """n_c."""
        return len(self.safe_halfplanes)

    def constraint_matrix(self, dim: int = 12) -> tuple[np.ndarray, np.ndarray]:
        """(C, d) with rows c_j^T over a state of size ``dim`` whose first entries are (p_x, p_y)."""
        C = np.zeros((self.n_constraints, dim))
        C[:, 0] = [h[0] for h in self.safe_halfplanes]
        C[:, 1] = [h[1] for h in self.safe_halfplanes]
        return C, np.array([h[2] for h in self.safe_halfplanes])

    def constraint_values(self, positions: np.ndarray) -> np.ndarray:
        """c_j^T p - d_j for positions (..., >=2): > 0 means outside the safe set. Returns (..., n_c)."""
        p = np.asarray(positions)[..., :2]
        c = np.array([h[:2] for h in self.safe_halfplanes])
        b = np.array([h[2] for h in self.safe_halfplanes])
        return p @ c.T - b

    def violation_depth(self, positions: np.ndarray) -> np.ndarray:
        """Signed distance past the nearest active constraint, max_j (c_j^T p - d_j) / ||c_j|| (>0: unsafe)."""
        norms = np.linalg.norm([h[:2] for h in self.safe_halfplanes], axis=1)
        return (self.constraint_values(positions) / norms).max(axis=-1)

    def radial_error(self, positions: np.ndarray) -> np.ndarray:
        """| ||p_xy - centre|| - R | for positions (..., >=2)."""
        p = np.asarray(positions)[..., :2] - np.asarray(self.center)
        return np.abs(np.linalg.norm(p, axis=-1) - self.radius)
