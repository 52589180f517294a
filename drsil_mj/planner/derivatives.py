"""Per-sample derivatives of a planner s -> a by torch.func (vmap of jacrev / jacfwd)."""

from __future__ import annotations

from typing import Callable

import torch
from torch.func import jacfwd, jacrev, vmap

__all__ = ["batched_jacobian", "batched_hessian"]


def batched_jacobian(fn: Callable[[torch.Tensor], torch.Tensor], s: torch.Tensor) -> torch.Tensor:
    """d fn / d s per sample: (B, 16) -> (B, 4, 16). Differentiable (create_graph-like)."""
    return vmap(jacrev(fn))(s)


def batched_hessian(fn: Callable[[torch.Tensor], torch.Tensor], s: torch.Tensor) -> torch.Tensor:
    """d^2 fn / d s^2 per sample: (B, 16) -> (B, 4, 16, 16)."""
    return vmap(jacfwd(jacrev(fn)))(s)
