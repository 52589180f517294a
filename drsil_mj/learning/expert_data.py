"""The expert data of the learning problem: the demonstrations as torch tensors (paper, Section II-A).

The demonstrations (:class:`drsil_mj.demos.Demonstrations`, numpy) hold, for each
of the n rollouts and L_d planner steps, the expert state s_k = x_k(xi, pi*),
its label pi*(s_k) and the expert Jacobian (and Hessian, on request). Training is
full batch, so they are moved to the learning dtype and device once, here, and
kept rollout-major, (n, L, ...), because the paper's aggregation (eq. 3) takes a
max over time per trajectory.

Everything the training needs is checked before it starts: the shapes (through
``Demonstrations.validate``), and that TaSIL of order p = 2 has the expert
Hessians it matches.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import torch

from ..config import ConfigError
from ..demos import Demonstrations

__all__ = ["ExpertData"]


@dataclasses.dataclass(frozen=True)
class ExpertData:
    """Expert states and labels up to order p, rollout-major torch tensors."""

    s: torch.Tensor
    """(n, L, 16) expert planner states x_k(xi_i, pi*) (the paper's x: here s = (x, d))."""
    a: torch.Tensor
    """(n, L, 4) expert actions pi*(s)."""
    jacobian: torch.Tensor
    """(n, L, 4, 16) d pi* / d s."""
    hessian: Optional[torch.Tensor] = None
    """(n, L, 4, 16, 16) d^2 pi* / d s^2 (needed for p = 2)."""

    @property
    def n_rollouts(self) -> int:
        return self.s.shape[0]

    @property
    def steps(self) -> int:
        return self.s.shape[1]

    @property
    def n_samples(self) -> int:
        return self.s.shape[0] * self.s.shape[1]

    @classmethod
    def from_demonstrations(cls, demos: Demonstrations, p: int, *, dtype: torch.dtype = torch.float32,
                            device: "str | torch.device" = "cpu") -> "ExpertData":
        """Validate ``demos`` for TaSIL of order ``p`` and move it to ``dtype`` / ``device``."""
        if not isinstance(demos, Demonstrations):
            raise TypeError(f"demos must be a Demonstrations dataset, got {type(demos).__name__}")
        demos.validate()
        if p == 2 and demos.hessian is None:
            raise ConfigError("TaSIL of order p = 2 needs the expert Hessians, but the demonstrations lack the "
                              "field 'hessian' (generate them with `drsil-mj demos --hessian`)")
        to = dict(dtype=dtype, device=device)
        return cls(
            s=torch.as_tensor(demos.s).to(**to), a=torch.as_tensor(demos.a).to(**to),
            jacobian=torch.as_tensor(demos.jacobian).to(**to),
            hessian=torch.as_tensor(demos.hessian).to(**to) if p == 2 else None,
        )

    def label(self, order: int) -> torch.Tensor:
        """The expert's derivative of ``order`` (0: actions, 1: Jacobians, 2: Hessians)."""
        labels = (self.a, self.jacobian, self.hessian)
        if order not in (0, 1, 2) or labels[order] is None:
            raise ValueError(f"no expert label of order {order} in this data")
        return labels[order]
