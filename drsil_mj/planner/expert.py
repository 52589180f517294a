"""The expert planner pi*(s) -> Delta d (DESIGN.md, "Expert planner").

A smooth function of the planner state s = (x, d), written in torch so that its
Jacobian and Hessian come from autodiff. With p the position, d_xy the reference's
horizontal part (both relative to the circle's centre c), r_p = ||p_xy||,
r_d = ||d_xy|| (each softened as sqrt(r^2 + eps^2)), T the planner period,
w the angular speed and R the radius, the next reference is

    d_xy+  = c + (1 + k_r (R - r_p) / r_d) Rot(w T) d_xy
    z_d+   = z_d + k_z (z* - p_z)
    psi_d+ = psi_d + k_psi (psi* - psi)

and the action is Delta d = d+ - d. The reference rotates counter-clockwise at w
while its radius integrates the UAV's radial error (integral action through the
reference, which is part of s), so the closed loop settles on the circle with
zero steady-state radial error whatever the LQR loop's gain at w; altitude and
yaw are held the same way. On the nominal plant it reaches the circle within
1 cm in under 1 s from any start within 0.15 m (tests/test_expert.py).

The formula is written once (``_delta``) with operations that tensors and arrays share:
``forward`` runs it on torch tensors (for the Jacobians and Hessians of the
demonstrations), ``act`` on numpy arrays (the closed loop, with no torch round trip).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from ..config import Config, check_positive, check_range
from ..task import TaskConfig

__all__ = ["ExpertConfig", "ExpertPlanner"]


@dataclasses.dataclass(frozen=True)
class ExpertConfig(Config):
    """Gains of the expert planner (the geometry is the task's)."""

    radial_gain: float = 0.2
    """k_r in (0, 1]: fraction of the radial error added to the reference radius per planner step."""
    altitude_gain: float = 0.3
    """k_z in (0, 1]: same for altitude."""
    yaw_gain: float = 0.3
    """k_psi in (0, 1]: same for yaw."""
    softening: float = 1e-6
    """eps in m (> 0): radii are sqrt(r^2 + eps^2), smooth at the centre."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        for name in ("radial_gain", "altitude_gain", "yaw_gain"):
            check_range(o, name, getattr(self, name), 0.0, 1.0, lo_open=True)
        check_positive(o, "softening", self.softening)


class ExpertPlanner(torch.nn.Module):
    """pi*(s): (..., 16) -> (..., 4), float64, differentiable to any order."""

    rowwise = True
    """Each row's action depends on that row alone (the closed loop may run groups of rows concurrently)."""

    def __init__(self, task: TaskConfig | None = None, config: ExpertConfig | None = None,
                 planner_period: float = 0.1) -> None:
        super().__init__()
        self.task = task if task is not None else TaskConfig()
        self.config = config if config is not None else ExpertConfig()
        check_positive("ExpertPlanner", "planner_period", planner_period)
        self.planner_period = float(planner_period)
        angle = self.task.angular_speed * self.planner_period
        self.register_buffer("center", torch.tensor(self.task.center, dtype=torch.float64))
        self.register_buffer(
            "rotation", torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]],
                                     dtype=torch.float64)
        )
        self._numpy: tuple[tuple, tuple, tuple] | None = None  # (buffer key, centre, rotation) as floats

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        # The buffers' dtype promotes the input's (a float32 state gives float64), as in type promotion with them.
        s = s.to(torch.promote_types(s.dtype, self.center.dtype))
        return self._delta(s, self.center, self.rotation, torch.stack)

    def act(self, s: np.ndarray) -> np.ndarray:
        """The same map on a numpy batch (the closed loop's planner interface, no torch round trip)."""
        # The buffers' numpy copies, made again whenever a buffer is replaced (a move or cast) or changed in
        # place (load_state_dict copies into them; each in-place change bumps a tensor's version).
        key = tuple((b.data_ptr(), b._version) for b in (self.center, self.rotation))
        if self._numpy is None or self._numpy[0] != key:
            self._numpy = (key, tuple(self.center.tolist()), tuple(map(tuple, self.rotation.tolist())))
        _, center, rotation = self._numpy
        return self._delta(np.asarray(s, dtype=np.float64), center, rotation, np.stack)

    def _apply(self, fn, *args, **kwargs):  # a move or cast of the buffers invalidates their numpy copies
        self._numpy = None
        return super()._apply(fn, *args, **kwargs)

    def _delta(self, s, center, rotation, stack):
        """Delta d = d+ - d of the module docstring, for a torch tensor or a numpy array s (..., 16).

        Written column by column (the rotation by its four entries), so that both run the same
        element-wise operations: on numpy, 1000 rows take a third of the time of the same map on
        (..., 2) slices with a matrix product, whose sums over an axis of 2 are slow.
        """
        cfg, task = self.config, self.task
        eps2 = cfg.softening**2
        px, py = s[..., 0] - center[0], s[..., 1] - center[1]
        dx, dy = s[..., 12] - center[0], s[..., 13] - center[1]
        r_p = (px * px + py * py + eps2) ** 0.5
        r_d = (dx * dx + dy * dy + eps2) ** 0.5
        scale = 1.0 + cfg.radial_gain * (task.radius - r_p) / r_d
        delta_x = scale * (rotation[0][0] * dx + rotation[0][1] * dy) - dx
        delta_y = scale * (rotation[1][0] * dx + rotation[1][1] * dy) - dy
        delta_z = cfg.altitude_gain * (task.altitude - s[..., 2])
        delta_psi = cfg.yaw_gain * (task.yaw - s[..., 8])
        return stack([delta_x, delta_y, delta_z, delta_psi], -1)
