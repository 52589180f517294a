"""The one step interface that the closed loop, L1-DRAC and both plants share.

A plant holds N rollouts and owns their randomness (the Brownian increments of the
batch, :mod:`drsil_mj.plant.noise`). Each call of :meth:`Plant.step` advances all of
them by one control interval dt with the reference input U (the planner's reference d
plus the L1-DRAC input) held, and returns the states after each of its physics
substeps, time-major (one substep for the linear plant, dt / 0.002 for MuJoCo). The
last of those is the measured state that the planner and L1-DRAC read. A plant may
also offer ``nominal_step(x, U)``, its own nominal one-step model, which L1-DRAC then
uses for its predictor (otherwise the exact zero-order-hold map of (A_mu, B_c)), and
``advance(U, steps, out)``, several control steps with U held in one call (the linear
plant), which the closed loop uses for a whole planner period when L1-DRAC is off, and
``lanes``, (rows, plant) pairs over contiguous rows with ``stop()`` to release them (the
MuJoCo plant's :class:`~drsil_mj.plant.mujoco.MujocoLanes`), which the closed loop runs
as concurrent loops for a row-wise planner.
"""

from __future__ import annotations

from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from ..config import ConfigError

__all__ = ["Plant", "check_input", "check_initial_state", "check_plant_options"]


def check_input(U: np.ndarray, n: int) -> None:
    """A plant's step takes one held input per rollout: U of shape (n, 4) (a (4,) input is not broadcast)."""
    if np.shape(U) != (n, 4):
        raise ValueError(f"U must have shape ({n}, 4), got {np.shape(U)}")


def check_initial_state(x0: np.ndarray, n: int) -> np.ndarray:
    """A plant's reset takes one finite 12-state per rollout: x0 of shape (n, 12), as floats."""
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (n, 12):
        raise ValueError(f"x0 must have shape ({n}, 12), got {x0.shape}")
    if not np.isfinite(x0).all():
        raise ValueError("x0 must be finite")
    return x0


def check_plant_options(plant: str, options: Mapping[str, Any], allowed: tuple[str, ...], hint: str = "") -> None:
    """A plant factory's keyword options (``rollout(..., plant_options=...)``): only those it takes."""
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ConfigError(f"{plant} plant: unknown plant option(s) {', '.join(map(repr, unknown))}; "
                          f"allowed: {', '.join(allowed)}{hint}")


@runtime_checkable
class Plant(Protocol):
    name: str
    """"linear" or "mujoco"."""
    n: int
    """Number of rollouts."""
    dt: float
    """Control interval in s: U is held over one step() call."""
    substeps: int
    """Physics steps per control interval."""
    t: float
    """Simulated time of the current state."""

    def reset(self, x0: np.ndarray) -> np.ndarray:
        """Set the N initial 12-states, time 0; return the measured state (N, 12)."""
        ...

    def step(self, U: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Advance by dt under reference input U (N, 4), drawing the plant's own noise.

        Returns the (substeps, N, 12) states after each physics substep (time-major),
        written into ``out`` when given (the closed loop passes its record; a plant that returns a
        new array instead has it copied into the record).
        """
        ...

    def quarantine(self, mask: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """Put the masked (diverged) rollouts back to their x0; return the measured state."""
        ...
