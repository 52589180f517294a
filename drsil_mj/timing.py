"""The time scales of the layered loop (DESIGN.md, "The time scales").

| loop     | default | what runs                                                        |
|----------|---------|------------------------------------------------------------------|
| control  | 0.01 s  | linear plant Euler-Maruyama step; the input U is updated (L1)    |
| planner  | 0.1 s   | the expert or learned planner outputs Delta d, held until next   |
| horizon  | 15 s    | one rollout (150 planner steps)                                  |

The MuJoCo plant integrates each control interval in physics substeps of its
own timestep (0.002 s), and L1-DRAC adapts every T_s, an integer multiple of dt.
Periods must divide each other exactly; a config where they don't is rejected.
"""

from __future__ import annotations

import dataclasses

from .config import Config, check_positive, periods_ratio

__all__ = ["TimingConfig"]


@dataclasses.dataclass(frozen=True)
class TimingConfig(Config):
    """Time scales of a rollout."""

    dt: float = 0.01
    """Control interval Delta T in s (> 0): the linear plant's Euler-Maruyama step, held input interval on both plants."""
    planner_period: float = 0.1
    """Planner period in s (> 0, an integer multiple of dt): Delta d is produced and held this long."""
    horizon: float = 15.0
    """Rollout length T_h in s (> 0, an integer multiple of planner_period)."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_positive(o, "dt", self.dt)
        check_positive(o, "planner_period", self.planner_period)
        check_positive(o, "horizon", self.horizon)
        periods_ratio(f"{o}.dt", self.dt, f"{o}.planner_period", self.planner_period)
        periods_ratio(f"{o}.planner_period", self.planner_period, f"{o}.horizon", self.horizon)

    @property
    def steps_per_planner(self) -> int:
        """Control steps per planner period (10 by default)."""
        return periods_ratio("dt", self.dt, "planner_period", self.planner_period)

    @property
    def planner_steps(self) -> int:
        """Planner steps in the horizon, L_d (150 by default)."""
        return periods_ratio("planner_period", self.planner_period, "horizon", self.horizon)

    @property
    def control_steps(self) -> int:
        """Control steps in the horizon (1500 by default)."""
        return self.planner_steps * self.steps_per_planner
