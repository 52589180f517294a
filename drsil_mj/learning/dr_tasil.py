"""Distributionally robust TaSIL (paper, Section III-B, eq. 10 ``eq:Rloss``).

    l^r_p(xi, pi) = sum_{j=0}^{p} max_k  sup_{nu_k in B_rho_L(delta_{x_k})}  E_{y ~ nu_k} || d^j pi(y) - d^j pi*(y) ||   (eq. 10)

with x_k = x_k(xi, pi*) the expert states and B_rho_L the 2-Wasserstein ball of
radius rho_L around the Dirac at x_k. As the paper says (following Sinha et al.,
2017), the inner supremum is replaced by its Lagrangian relaxation and solved by
gradient ascent (DESIGN.md: "gradient ascent on loss(y) - gamma ||y - x||^2"): for
each expert state x_k,

    y*_k = argmax_y  l(y) - gamma_k || y - x_k ||^2,     l(y) = sum_{j=0}^{p} e_j(y),
    e_j(y) = || d^j pi(y) - d^j pi~*(y) ||,

because for a ball around a Dirac W2(nu, delta_x)^2 = E_nu ||y - x||^2, and the
relaxed sup over distributions is attained by a Dirac at y*. One worst case per
state serves all orders (the paper: "trajectories are sampled from the worst-case
distribution within this ball, and the learned policy (and its derivatives) are
aligned along them"); eq. (10) as printed takes the sup of each order separately,
whose sum is at least the joint sup used here. ``ascent_objective="value"`` ascends
on the order-0 term e_0 alone (one forward and backward per step, like a BC step)
and evaluates every order at its worst case: cheaper, a lower bound of the former.

The expert is replaced by its Taylor surrogate around x_k (its value and
derivatives are known only on the expert states):

    pi~*(y) = pi*(x) + J*(x) (y - x) [+ 1/2 H*(x)[y - x, y - x] when p = 2],

first order as DESIGN.md asks, and second order for p = 2 ("up to order p", paper),
so that the Hessian term of order 2 has a non-trivial target. The loss is the TaSIL
loss evaluated at the worst-case states (Danskin: its gradient in the weights is the
gradient of the relaxed supremum), aggregated over time as in eq. (3).

Ascent. Starting at y = x, ``steps`` gradient steps of size ``step_size / (2 gamma)``
on the relaxed objective: with step_size = 1 a step is the fixed-point map
y <- x + grad l(y) / (2 gamma), the exact maximizer when l is linear near x. The ascent
is safeguarded per state (where l curves faster than 2 gamma, e.g. for the second-order
surrogate of p = 2, a plain fixed-point step can overshoot): a step that lowers a state's
relaxed objective is undone and that state's step halved, and each state keeps the best
point it evaluated, so the relaxed objective never ends below its value at x. Only
the physical state x of s = (x, d) is perturbed by default (DESIGN.md: the
uncertainty acts on x; the planner knows its own reference); ``perturb="all"``
perturbs all of s, and ``perturb="position"`` the position p alone: the coordinates on which
rho_L is measured by default (position W2, :mod:`drsil_mj.evaluation.l1_bound`), so that the
ball's radius and what it moves agree. The achieved transport is sqrt(E || y* - x ||^2) over all states.
The ascent differentiates in y only: the policy's weights are frozen meanwhile. For a
:class:`~drsil_mj.learning.tasil.CompiledPolicy` (``TrainConfig.compile``) each step (errors,
relaxed objective, gradient) runs as compiled graphs.

Dual update. gamma is the multiplier of the transport constraint E||y - x||^2 <= rho_L^2.
The ascent's displacement scales like 1 / gamma, so each training iteration updates
log gamma <- log gamma + dual_rate * log(displacement / rho_L) (the change clipped to a
factor of 2 per iteration; states the ascent did not move keep their gamma), so that the
transport meets rho_L. ``gamma_mode="per-state"`` keeps one gamma per expert state, so
each state's own ball of eq. (10) is met; ``"shared"`` keeps one gamma for all states
(Sinha et al.'s single ball around the empirical distribution), driven by the transport.
``dual_rate = 0`` keeps gamma fixed.

rho_L = 0: the ball is {delta_{x_k}}, the supremum is attained at x_k itself, no ascent
runs, and the loss is exactly the TaSIL loss (the paper's Theorem).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from typing import Callable, Iterator, Optional

import torch

from ..config import ConfigError, check_choice, check_int, check_nonnegative, check_positive, check_range
from .expert_data import ExpertData
from .tasil import CompiledPolicy, aggregate, check_order, tasil_errors

__all__ = ["ASCENT_OBJECTIVES", "GAMMA_BOUNDS", "GAMMA_MODES", "PERTURB", "AscentResult", "DRTerms",
           "WassersteinAdversary", "dr_tasil_loss", "frozen_weights", "taylor_targets"]

PERTURB = ("state", "all", "position")
"""Which part of s = (x, d) the adversary moves: the physical state x (12 entries), all of s (16), or the
position p (3)."""
GAMMA_MODES = ("per-state", "shared")
ASCENT_OBJECTIVES = ("loss", "value")
"""What the ascent maximizes: the whole per-state TaSIL loss l(y), or its order-0 term e_0(y)."""
_MAX_DUAL_FACTOR = 2.0  # largest change of gamma per dual update
GAMMA_BOUNDS = (1e-6, 1e9)  # the range gamma is kept in (its initial value included)


def taylor_targets(data: ExpertData, delta: torch.Tensor, order: int, surrogate_order: int) -> list[torch.Tensor]:
    """d^j pi~*(x + delta) for j = 0..order: the expert's Taylor surrogate of ``surrogate_order`` around x.

    ``delta`` has the shape of ``data.s`` (n, L, 16). Returns the value (n, L, 4), Jacobian
    (n, L, 4, 16) and Hessian (n, L, 4, 16, 16) up to ``order``.
    """
    a, J, H = data.a, data.jacobian, data.hessian
    if surrogate_order >= 2 and H is None:
        raise ConfigError("a second-order Taylor surrogate needs the expert Hessians ('hessian' field)")
    value = a + torch.einsum("nlij,nlj->nli", J, delta)
    jac = J
    if surrogate_order >= 2:
        H_delta = torch.einsum("nlijk,nlk->nlij", H, delta)
        value = value + 0.5 * torch.einsum("nlij,nlj->nli", H_delta, delta)
        jac = J + H_delta
    return [value, jac, H][: order + 1]


@dataclasses.dataclass(frozen=True)
class AscentResult:
    """The worst-case states of the inner maximization."""

    y: torch.Tensor
    """(n, L, 16) worst-case states y*_k (detached)."""
    displacement: torch.Tensor
    """(n, L) || y* - x ||."""
    transport: torch.Tensor
    """Scalar: the achieved transport sqrt(E || y* - x ||^2)."""
    inner_start: torch.Tensor
    """Scalar: mean relaxed inner objective at y = x (there it equals the mean per-state loss; the order-0 term
    alone for ascent_objective = "value")."""
    inner_end: torch.Tensor
    """Scalar: mean relaxed inner objective at y*, l(y*) - gamma || y* - x ||^2."""


class WassersteinAdversary:
    """The inner sup of eq. (10) by Lagrangian relaxation and gradient ascent, with its dual variable gamma."""

    def __init__(self, data: ExpertData, p: int, rho_L: float, *, steps: int = 5, step_size: float = 1.0,
                 gamma: float = 1.0, dual_rate: float = 0.5, gamma_mode: str = "per-state",
                 perturb: str = "state", objective: str = "loss",
                 gamma_bounds: tuple[float, float] = GAMMA_BOUNDS) -> None:
        o = type(self).__name__
        self.p = check_order(p)
        self.rho_L = check_nonnegative(o, "rho_L", rho_L)
        self.steps = check_int(o, "steps", steps)
        self.step_size = check_range(o, "step_size", step_size, 0.0, 1.0, lo_open=True)
        check_positive(o, "gamma", gamma)
        self.dual_rate = check_range(o, "dual_rate", dual_rate, 0.0, 1.0)
        self.gamma_mode = check_choice(o, "gamma_mode", gamma_mode, GAMMA_MODES)
        self.perturb = check_choice(o, "perturb", perturb, PERTURB)
        self.objective = check_choice(o, "objective", objective, ASCENT_OBJECTIVES)
        lo, hi = (check_positive(o, f"gamma_bounds[{i}]", g) for i, g in enumerate(gamma_bounds))
        if not lo <= gamma <= hi:
            raise ConfigError(f"{o}.gamma = {gamma} must lie in gamma_bounds [{lo}, {hi}]")
        self.gamma_bounds = (lo, hi)
        self.surrogate_order = max(1, self.p)
        if self.surrogate_order == 2 and data.hessian is None:
            raise ConfigError("DR-TaSIL of order p = 2 needs the expert Hessians ('hessian' field)")
        n, L, dim = data.s.shape
        shape = (n, L) if gamma_mode == "per-state" else (1, 1)
        self.log_gamma = torch.full(shape, math.log(gamma), dtype=data.s.dtype, device=data.s.device)
        mask = torch.zeros(dim, dtype=data.s.dtype, device=data.s.device)
        mask[: {"state": 12, "all": dim, "position": 3}[perturb]] = 1.0
        self.mask = mask
        self._compiled: Optional[Callable[..., tuple[torch.Tensor, torch.Tensor]]] = None

    @property
    def gamma(self) -> torch.Tensor:
        """The Lagrange multipliers, (n, L) per state or (1, 1) shared."""
        return self.log_gamma.exp()

    def errors(self, policy: Callable[[torch.Tensor], torch.Tensor], data: ExpertData, y: torch.Tensor,
               order: Optional[int] = None) -> torch.Tensor:
        """e_j(y) for j = 0..order (default p) against the Taylor surrogate around x: (order + 1, n, L)."""
        order = self.p if order is None else order
        return tasil_errors(policy, y, taylor_targets(data, y - data.s, order, self.surrogate_order))

    def relaxed_objective(self, errors: torch.Tensor, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """l(y) - gamma || y - x ||^2 per state (n, L), from per-order ``errors`` (j, n, L)."""
        return errors.sum(0) - self.gamma * ((y - x) ** 2).sum(-1)

    def at_center(self, data: ExpertData, errors: torch.Tensor) -> AscentResult:
        """The trivial worst case y = x (rho_L = 0), given the TaSIL ``errors`` (p + 1, n, L) at x."""
        x = data.s
        inner = errors.detach().sum(0).mean()
        return AscentResult(y=x, displacement=torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device),
                            transport=torch.zeros_like(inner), inner_start=inner, inner_end=inner)

    def maximize(self, policy: Callable[[torch.Tensor], torch.Tensor], data: ExpertData) -> AscentResult:
        """Gradient ascent on the relaxed inner objective from y = x (no gradient reaches the weights).

        Safeguarded per state: a step that lowers a state's relaxed objective is undone and that
        state's step halved, and each state returns the best point it evaluated (x included), so
        the relaxed objective at y* is never below its value at x.
        """
        x = data.s
        if self.rho_L == 0.0:
            with torch.no_grad():
                errors = tasil_errors(policy, x, [data.label(j) for j in range(self.p + 1)])
            return self.at_center(data, errors)
        with frozen_weights(policy):  # gradients in y only: no graph for the weights (nor compiled work for them)
            return self._ascend(policy, data)

    def _ascend(self, policy: Callable[[torch.Tensor], torch.Tensor], data: ExpertData) -> AscentResult:
        """The safeguarded ascent of :meth:`maximize`."""
        x = data.s
        order = self.p if self.objective == "loss" else 0
        rate = (self.step_size / (2.0 * self.gamma)).expand(x.shape[:-1]).unsqueeze(-1)
        value_and_grad, module = self._value_and_grad, policy
        if isinstance(policy, CompiledPolicy):  # the whole step (errors, objective, gradient) compiled
            value_and_grad, module = self._compiled_value_and_grad(), policy.policy
        y = x.clone()
        best_y, best = x.clone(), torch.full(x.shape[:-1], -math.inf, dtype=x.dtype, device=x.device)
        inner_start = None
        for step in range(self.steps + 1):
            last = step == self.steps
            if last:
                with torch.no_grad():
                    objective = self.relaxed_objective(self.errors(policy, data, y, order), y, x)
            else:
                objective, grad = value_and_grad(module, data, y, order)
            if inner_start is None:
                inner_start = objective.mean()
            better = objective >= best
            best_y = torch.where(better.unsqueeze(-1), y, best_y)
            best = torch.where(better, objective, best)
            if last:
                break
            rate = torch.where(better.unsqueeze(-1), rate, 0.5 * rate)
            y = torch.where(better.unsqueeze(-1), y + rate * grad * self.mask, best_y)
        displacement = torch.linalg.vector_norm(best_y - x, dim=-1)
        transport = (displacement**2).mean().sqrt()
        return AscentResult(y=best_y, displacement=displacement, transport=transport, inner_start=inner_start,
                            inner_end=best.mean())

    def _value_and_grad(self, policy: Callable[[torch.Tensor], torch.Tensor], data: ExpertData, y: torch.Tensor,
                        order: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The relaxed objective per state at ``y`` (n, L) and its gradient in y (n, L, 16), both detached."""
        with torch.enable_grad():
            y = y.detach().requires_grad_(True)
            objective = self.relaxed_objective(self.errors(policy, data, y, order), y, data.s)
            (grad,) = torch.autograd.grad(objective.sum(), y)
        return objective.detach(), grad

    def _compiled_value_and_grad(self) -> Callable[..., tuple[torch.Tensor, torch.Tensor]]:
        """:meth:`_value_and_grad` by ``torch.compile``, built once per adversary.

        With dynamo's ``trace_autograd_ops`` the ``torch.autograd.grad`` call is traced into the graph
        instead of breaking it (a step measured 1.59 ms against 1.94 ms with the break).
        """
        if self._compiled is None:
            from torch._dynamo import config as dynamo_config

            compiled = torch.compile(self._value_and_grad, dynamic=False)
            self._compiled = dynamo_config.patch(trace_autograd_ops=True)(compiled)
        return self._compiled

    def update_dual(self, result: AscentResult) -> None:
        """log gamma += dual_rate * log(displacement / rho_L) per state (or with the transport, shared)."""
        if self.rho_L == 0.0 or self.dual_rate == 0.0:
            return
        moved = result.displacement if self.gamma_mode == "per-state" else result.transport.reshape(1, 1)
        ratio = (moved / self.rho_L).clamp(1.0 / _MAX_DUAL_FACTOR, _MAX_DUAL_FACTOR)
        step = torch.where(moved > 0, self.dual_rate * ratio.log(), torch.zeros_like(ratio))
        lo, hi = self.gamma_bounds
        self.log_gamma = (self.log_gamma + step).clamp(math.log(lo), math.log(hi))


@contextlib.contextmanager
def frozen_weights(policy: Callable[[torch.Tensor], torch.Tensor]) -> Iterator[None]:
    """Within the block, the parameters of a ``torch.nn.Module`` policy do not require gradients."""
    params = [w for w in policy.parameters() if w.requires_grad] if isinstance(policy, torch.nn.Module) else []
    for w in params:
        w.requires_grad_(False)
    try:
        yield
    finally:
        for w in params:
            w.requires_grad_(True)


@dataclasses.dataclass(frozen=True)
class DRTerms:
    """A distributionally robust TaSIL loss and its parts."""

    total: torch.Tensor
    """Scalar loss: the sum over orders of ``per_order``."""
    per_order: torch.Tensor
    """(p + 1,) aggregated worst-case discrepancy of each order."""
    errors: torch.Tensor
    """(p + 1, n, L) per-state discrepancies e_j(y*) at the worst-case states."""
    ascent: AscentResult
    """The worst-case states and the achieved transport."""


def dr_tasil_loss(policy: Callable[[torch.Tensor], torch.Tensor], data: ExpertData,
                  adversary: WassersteinAdversary, aggregation: str = "mean", temperature: float = 1e-3,
                  ascent: Optional[AscentResult] = None) -> DRTerms:
    """The distributionally robust TaSIL loss (eq. 10) at the adversary's worst-case states.

    With ``adversary.rho_L == 0`` this is the TaSIL loss of eq. (3) exactly.
    """
    if adversary.rho_L == 0.0:  # the ball is {delta_x}: the errors at x against the expert's own derivatives
        errors = tasil_errors(policy, data.s, [data.label(j) for j in range(adversary.p + 1)])
        ascent = adversary.at_center(data, errors)
    else:
        ascent = ascent if ascent is not None else adversary.maximize(policy, data)
        errors = adversary.errors(policy, data, ascent.y)
    per_order = aggregate(errors, aggregation, temperature)
    return DRTerms(total=per_order.sum(), per_order=per_order, errors=errors, ascent=ascent)
