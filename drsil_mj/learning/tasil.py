"""Taylor Series Imitation Learning, TaSIL (paper, Section II-B, eq. 3 ``eq:loss``).

For an expert rollout xi and a policy pi, with Delta_k = pi(x_k) - pi*(x_k) on the
expert states x_k = x_k(xi, pi*), TaSIL of order p penalizes

    l_p(xi, pi) = sum_{j=0}^{p}  max_{0 <= k <= L_d - 1}  || d^j_x Delta_k ||             (eq. 3)

with non-squared norms: the Euclidean norm of the action error (j = 0), the
Frobenius norm of the Jacobian error (j = 1), the Frobenius norm of the (4 x 16 x 16)
Hessian error (j = 2). p = 0 is behaviour cloning, BC. Derivatives are taken with
respect to the whole planner state s = (x, d), the policy's input (DESIGN.md).

The per-sample norms are aggregated, per order, by one of
  * ``"mean"``: the mean over all samples (the TaSIL authors' practice);
  * ``"max"``: the paper's max over time per trajectory (eq. 3), then the mean over trajectories;
  * ``"smooth-max"``: tau log sum_k exp(e_k / tau) per trajectory (a smooth upper bound
    on the max, within tau log L_d of it: "any surrogate loss that upper bounds the
    supremum loss can be used"), then the mean over trajectories.
The paper's empirical risk sums over the n trajectories; the mean divides it by n,
which changes the scale of the loss only.

The policy's per-sample Jacobian is ``torch.func.vmap(jacrev(pi))`` (its Hessian
``vmap(jacfwd(jacrev(pi)))``), computed in one pass together with the value (``has_aux``);
torch.func transforms compose with autograd, so the loss is differentiable in the
policy's weights (the Jacobian term's gradient is a second derivative of the network).
"""

from __future__ import annotations

import dataclasses
import warnings
from numbers import Integral
from typing import Callable, Sequence

import torch
from torch.func import jacfwd, jacrev, vmap

from ..config import ConfigError, check_choice, check_positive
from .expert_data import ExpertData

__all__ = ["AGGREGATIONS", "CompiledPolicy", "TaSILTerms", "aggregate", "check_order", "discrepancy_norm",
           "discrepancy_norms", "policy_derivatives", "tasil_errors", "tasil_loss"]

AGGREGATIONS = ("mean", "max", "smooth-max")
STATE_DIM = 16
#: trailing dims of the derivative of each order: value (4,), Jacobian (4, 16), Hessian (4, 16, 16)
_ORDER_DIMS = ((-1,), (-2, -1), (-3, -2, -1))


def check_order(p: object) -> int:
    """TaSIL's order p must be 0, 1 or 2."""
    if isinstance(p, bool) or not isinstance(p, Integral) or p not in (0, 1, 2):
        raise ConfigError(f"TaSIL order p must be one of 0, 1, 2 (an integer; 0 is BC); got {p!r}")
    return int(p)


def policy_derivatives(policy: Callable[[torch.Tensor], torch.Tensor], s: torch.Tensor,
                       order: int) -> list[torch.Tensor]:
    """[pi(s), d pi/ds (s), d^2 pi/ds^2 (s)] up to ``order``, per sample, for s of shape (..., 16).

    Returns tensors of shape (..., 4), (..., 4, 16), (..., 4, 16, 16). Differentiable
    in the policy's parameters and in ``s``. A :class:`CompiledPolicy` computes them with
    its compiled graphs (the same formula).
    """
    check_order(order)
    if isinstance(policy, CompiledPolicy):
        return policy.derivatives(s, order)
    return _derivatives(policy, s, order)


def _derivatives(policy: Callable[[torch.Tensor], torch.Tensor], s: torch.Tensor, order: int) -> list[torch.Tensor]:
    """The body of :func:`policy_derivatives` (what a :class:`CompiledPolicy` compiles)."""
    lead = s.shape[:-1]
    flat = s.reshape(-1, STATE_DIM)
    if order == 0:
        out = [policy(flat)]
    else:
        def value_twice(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            v = policy(x)
            return v, v

        if order == 1:
            jac, value = vmap(jacrev(value_twice, has_aux=True))(flat)
            out = [value, jac]
        else:
            def jacobian_twice(x: torch.Tensor):
                jac, value = jacrev(value_twice, has_aux=True)(x)
                return jac, (jac, value)

            hess, (jac, value) = vmap(jacfwd(jacobian_twice, has_aux=True))(flat)
            out = [value, jac, hess]
    return [t.reshape(*lead, *t.shape[1:]) for t in out]


class CompiledPolicy(torch.nn.Module):
    """A policy whose per-sample derivatives (:func:`policy_derivatives`) run as ``torch.compile`` graphs.

    Calling it is calling the wrapped policy (eager); only the derivatives of order >= 1 are compiled,
    one graph per derivative order and autograd pattern (weights and/or states requiring gradients, or none),
    built at first use. :class:`~drsil_mj.learning.dr_tasil.WassersteinAdversary` compiles its whole
    ascent step (errors, relaxed objective, gradient in the states) for such a policy. The values are
    those of the eager functions up to float rounding. Orders 0 and 1 only: torch 2.13's compiler fails
    on the ``jacfwd(jacrev)`` Hessian (``TrainConfig`` refuses ``compile`` with p = 2).
    """

    def __init__(self, policy: torch.nn.Module) -> None:
        super().__init__()
        self.policy = policy
        self._compiled = torch.compile(_derivatives, dynamic=False)
        # torch's own inductor warns about one of its internal calls while it compiles; not ours to act on
        warnings.filterwarnings("ignore", message=r"`torch\._prims_common\.check` is deprecated",
                                category=FutureWarning)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.policy(s)

    def derivatives(self, s: torch.Tensor, order: int) -> list[torch.Tensor]:
        """[pi(s), d pi/ds, d^2 pi/ds^2] up to ``order``: by the compiled graph for order >= 1.

        Order 0 is the plain forward, which compiling does not speed up (a BC iteration measured 2.99 ms
        compiled against 2.52 ms eager, in two runs of ``benchmarks/bench_training.py``): it runs eager.
        """
        return self._compiled(self.policy, s, order) if order >= 1 else _derivatives(self.policy, s, order)


def discrepancy_norm(derivative: torch.Tensor, target: torch.Tensor, order: int) -> torch.Tensor:
    """|| d^order pi - target || per sample (non-squared; Euclidean / Frobenius): (...)."""
    return torch.linalg.vector_norm(derivative - target, dim=_ORDER_DIMS[order])


def discrepancy_norms(derivatives: Sequence[torch.Tensor], targets: Sequence[torch.Tensor]) -> torch.Tensor:
    """|| d^j pi - target_j || per sample and order j = 0..p: (p + 1, ...)."""
    if len(derivatives) != len(targets):
        raise ValueError(f"{len(derivatives)} derivative orders but {len(targets)} targets")
    return torch.stack([discrepancy_norm(d, t, j) for j, (d, t) in enumerate(zip(derivatives, targets))])


def aggregate(errors: torch.Tensor, aggregation: str = "mean", temperature: float = 1e-3) -> torch.Tensor:
    """Per-order aggregate of per-sample errors (..., n, L) over trajectories n and time L -> (...)."""
    check_choice("TaSIL", "aggregation", aggregation, AGGREGATIONS)
    if aggregation == "mean":
        return errors.mean(dim=(-2, -1))
    if aggregation == "max":  # eq. (3): max over time per trajectory
        return errors.amax(dim=-1).mean(dim=-1)
    tau = check_positive("TaSIL", "temperature", temperature)
    return (tau * torch.logsumexp(errors / tau, dim=-1)).mean(dim=-1)


def tasil_errors(policy: Callable[[torch.Tensor], torch.Tensor], s: torch.Tensor,
                 targets: Sequence[torch.Tensor]) -> torch.Tensor:
    """Per-sample discrepancies (p + 1, ...) of the policy at ``s`` against ``targets`` of orders 0..p."""
    return discrepancy_norms(policy_derivatives(policy, s, len(targets) - 1), targets)


@dataclasses.dataclass(frozen=True)
class TaSILTerms:
    """A TaSIL loss and its parts."""

    total: torch.Tensor
    """Scalar loss: the sum over orders of ``per_order``."""
    per_order: torch.Tensor
    """(p + 1,) aggregated discrepancy of each derivative order."""
    errors: torch.Tensor
    """(p + 1, n, L) per-sample discrepancies."""


def tasil_loss(policy: Callable[[torch.Tensor], torch.Tensor], data: ExpertData, p: int,
               aggregation: str = "mean", temperature: float = 1e-3) -> TaSILTerms:
    """The TaSIL loss of order ``p`` (eq. 3) on the expert data; p = 0 is BC."""
    p = check_order(p)
    targets = [data.label(j) for j in range(p + 1)]
    errors = tasil_errors(policy, data.s, targets)
    per_order = aggregate(errors, aggregation, temperature)
    return TaSILTerms(total=per_order.sum(), per_order=per_order, errors=errors)
