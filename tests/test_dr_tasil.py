"""Distributionally robust TaSIL (eq. 10): the Theorem at rho_L = 0, the inner ascent, the dual update."""

import copy
import math

import pytest
import torch

from drsil_mj.config import ConfigError
from drsil_mj.learning.dr_tasil import AscentResult, WassersteinAdversary, dr_tasil_loss, taylor_targets
from drsil_mj.learning.expert_data import ExpertData
from drsil_mj.learning.tasil import tasil_loss
from drsil_mj.planner.expert import ExpertPlanner


@pytest.mark.parametrize("p", [0, 1, 2])
@pytest.mark.parametrize("aggregation", ["mean", "max", "smooth-max"])
def test_rho_zero_is_exactly_tasil(p2_policy, p2_data, p, aggregation):
    """The paper's Theorem: without uncertainty the DR loss coincides with TaSIL's."""
    adversary = WassersteinAdversary(p2_data, p, 0.0)
    dr = dr_tasil_loss(p2_policy, p2_data, adversary, aggregation, 3e-3)
    ref = tasil_loss(p2_policy, p2_data, p, aggregation, 3e-3)
    assert torch.equal(dr.total, ref.total) and torch.equal(dr.per_order, ref.per_order)
    dr.total.backward()
    g_dr = [prm.grad.clone() for prm in p2_policy.parameters()]
    p2_policy.zero_grad()
    ref.total.backward()
    for a, b in zip(g_dr, p2_policy.parameters()):
        assert torch.equal(a, b.grad)
    p2_policy.zero_grad()
    assert float(dr.ascent.transport) == 0.0 and torch.equal(dr.ascent.y, p2_data.s)


def _given_ascent(x, y):
    """An AscentResult at chosen worst-case states y (the loss is then a function of y alone)."""
    displacement = torch.linalg.vector_norm(y - x, dim=-1)
    zero = torch.zeros((), dtype=x.dtype)
    return AscentResult(y=y, displacement=displacement, transport=(displacement**2).mean().sqrt(),
                        inner_start=zero, inner_end=zero)


@pytest.mark.parametrize("p", [1, 2])
def test_robust_loss_at_given_worst_case_states_matches_an_independent_computation(p2_policy, p2_data, p):
    """rho_L > 0: the loss at worst-case states y is eq. (3)'s terms at y against the expert's Taylor
    surrogate around x, here recomputed with torch.func on single states (float64, so to rounding)."""
    from torch.func import hessian, jacrev

    x = p2_data.s
    g = torch.Generator().manual_seed(3)
    delta = 0.05 * torch.randn(x.shape, generator=g, dtype=x.dtype)
    delta[..., 12:] = 0.0  # the adversary moves the physical state only
    y = x + delta
    adversary = WassersteinAdversary(p2_data, p, 0.05)
    dr = dr_tasil_loss(p2_policy, p2_data, adversary, "max", ascent=_given_ascent(x, y))
    f = lambda v: p2_policy(v[None])[0]  # noqa: E731
    a, J, H = p2_data.a, p2_data.jacobian, p2_data.hessian
    n, L = x.shape[:2]
    e = torch.zeros(p + 1, n, L, dtype=x.dtype)
    with torch.no_grad():
        for i in range(n):
            for k in range(L):
                dk = delta[i, k]
                Hd = H[i, k] @ dk  # (4, 16): the Hessian applied once along the displacement
                value = a[i, k] + J[i, k] @ dk + (0.5 * Hd @ dk if p == 2 else 0.0)  # pi~*(y)
                jac = J[i, k] + (Hd if p == 2 else 0.0)  # d pi~*(y)
                e[0, i, k] = torch.linalg.vector_norm(f(y[i, k]) - value)
                e[1, i, k] = torch.linalg.matrix_norm(jacrev(f)(y[i, k]) - jac)
                if p == 2:
                    e[2, i, k] = torch.linalg.vector_norm(hessian(f)(y[i, k]) - H[i, k])
    torch.testing.assert_close(dr.errors.detach(), e, rtol=1e-10, atol=1e-12)
    per_order = e.amax(-1).mean(-1)  # eq. (3): max over time, mean over trajectories
    torch.testing.assert_close(dr.per_order.detach(), per_order, rtol=1e-10, atol=1e-12)
    assert float(dr.total.detach()) == pytest.approx(float(per_order.sum()), rel=1e-10)
    # the robust path at y = x is TaSIL's loss again (the surrogate equals the labels there)
    at_x = dr_tasil_loss(p2_policy, p2_data, adversary, "max", ascent=_given_ascent(x, x.clone()))
    torch.testing.assert_close(at_x.total, tasil_loss(p2_policy, p2_data, p, "max").total, rtol=1e-12, atol=0.0)


@pytest.mark.parametrize("p", [0, 1, 2])
@pytest.mark.parametrize("objective", ["loss", "value"])
def test_inner_maximization_increases_the_inner_objective(p2_policy, p2_data, p, objective):
    adversary = WassersteinAdversary(p2_data, p, 0.05, gamma=10.0, dual_rate=0.0, objective=objective)
    p2_policy.zero_grad(set_to_none=True)
    res = adversary.maximize(p2_policy, p2_data)
    # the ascent differentiates in the states only: no gradient reached the weights, which require grad again
    assert all(w.requires_grad and w.grad is None for w in p2_policy.parameters())
    order = p if objective == "loss" else 0
    x = p2_data.s
    start = adversary.relaxed_objective(adversary.errors(p2_policy, p2_data, x, order), x, x)
    end = adversary.relaxed_objective(adversary.errors(p2_policy, p2_data, res.y, order), res.y, x)
    assert float(res.inner_end) > float(res.inner_start) > 0.0
    torch.testing.assert_close(res.inner_start, start.mean().detach())
    assert bool((end >= start).all())  # per state, never below its value at x
    # and close to the optimum of the linearized problem, max_d g.d - gamma |d|^2 = |g|^2 / (4 gamma). The
    # objective curves over the step (measured gain / linearized optimum: 1.01 for the value term, 1.16 for
    # p = 1 and 0.90 for p = 2 with the whole loss), so 30 % is about twice the largest measured departure.
    y = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(adversary.errors(p2_policy, p2_data, y, order).sum(), y)
    linearized = ((g * adversary.mask) ** 2).sum(-1) / (4 * 10.0)
    assert float((end - start).mean().detach()) == pytest.approx(float(linearized.mean().detach()), rel=0.3)
    # at the worst case the imitation errors are larger than at the expert states
    at_worst = adversary.errors(p2_policy, p2_data, res.y, order).sum(0).mean()
    assert float(at_worst.detach()) > float(start.mean().detach())


def test_transport_grows_with_one_over_gamma(p2_policy, p2_data):
    transports = []
    for gamma in (1000.0, 300.0, 100.0, 30.0, 10.0):
        adversary = WassersteinAdversary(p2_data, 1, 0.05, gamma=gamma, dual_rate=0.0)
        transports.append(float(adversary.maximize(p2_policy, p2_data).transport))
    assert all(b > a for a, b in zip(transports, transports[1:])), transports
    # for large gamma the maximizer is x + grad l / (2 gamma): transport * gamma is nearly constant
    assert transports[1] * 300 == pytest.approx(transports[0] * 1000, rel=0.05)


def test_transport_is_the_root_mean_square_displacement(p2_policy, p2_data):
    """The empirical W2 between the expert states and the worst-case states, paired one to one: the square
    root of the mean squared displacement ||y - x|| (not its mean, which is smaller whenever the displacements
    differ, as they do at a fixed gamma)."""
    res = WassersteinAdversary(p2_data, 1, 0.05, gamma=30.0, dual_rate=0.0).maximize(p2_policy, p2_data)
    disp = torch.linalg.vector_norm(res.y - p2_data.s, dim=-1)
    assert torch.equal(res.displacement, disp)
    assert float(disp.std()) > 0.1 * float(disp.mean())  # spread out enough for the mean to differ from the RMS
    assert float(res.transport) == pytest.approx(float((disp**2).mean().sqrt()), rel=1e-12)


@pytest.mark.parametrize("gamma_mode", ["per-state", "shared"])
def test_dual_update_meets_rho_L(p2_policy, p2_data, gamma_mode):
    rho_L = 0.05
    adversary = WassersteinAdversary(p2_data, 1, rho_L, gamma=1.0, dual_rate=0.5, gamma_mode=gamma_mode)
    first = adversary.maximize(p2_policy, p2_data)
    assert abs(float(first.transport) - rho_L) > 0.1 * rho_L  # gamma = 1 starts far from the ball's radius
    for _ in range(20):
        res = adversary.maximize(p2_policy, p2_data)
        adversary.update_dual(res)
    res = adversary.maximize(p2_policy, p2_data)
    assert float(res.transport) == pytest.approx(rho_L, rel=0.10)
    if gamma_mode == "per-state":  # each state's own ball is met
        assert float((res.displacement - rho_L).abs().max()) < 0.10 * rho_L


@pytest.mark.parametrize("perturb, moved", [("state", 12), ("all", 16), ("position", 3)])
def test_the_adversary_moves_exactly_the_entries_it_perturbs(p2_policy, p2_data, perturb, moved):
    """By default the physical state x (entries 0-11 of s), with "all" all of s, with "position" p (0-2): each of
    those entries moves at some state (the random policy's gradient reaches every entry) and no other does."""
    kw = {} if perturb == "state" else {"perturb": perturb}
    y = WassersteinAdversary(p2_data, 1, 0.05, gamma=10.0, **kw).maximize(p2_policy, p2_data).y
    entries_moved = (y != p2_data.s).flatten(0, 1).any(0)
    assert entries_moved.tolist() == [True] * moved + [False] * (16 - moved)


def _zero_labels(s):
    """Expert data at the states s (n, L, 16) whose actions and Jacobians are zero: the surrogate pi~* is 0."""
    n, L = s.shape[:2]
    return ExpertData(s=s, a=torch.zeros(n, L, 4, dtype=s.dtype),
                      jacobian=torch.zeros(n, L, 4, 16, dtype=s.dtype))


def _sine_crest():
    """The ascent's overshoot problem: states on the zeros of sin(w x_0) (2 x 5 of them), zero expert labels and a
    policy whose error is e_0(y) = c (1 + sin(w y_0)); returns c, w, gamma = 0.8, the states, labels and policy."""
    n, L, c, w = 2, 5, 0.01, 20.0
    s = torch.zeros(n, L, 16, dtype=torch.float64)
    s[..., 0] = torch.arange(n * L, dtype=torch.float64).reshape(n, L) * (2 * math.pi / w)  # sin(w x_0) = 0
    unit = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)

    def policy(y):
        return c * (1.0 + torch.sin(w * y[..., 0:1])) * unit

    return c, w, 0.8, s, _zero_labels(s), policy


def test_a_step_that_overshoots_is_halved_until_it_gains():
    """The safeguard of the ascent. With e_0(y) = c (1 + sin(w y_0)) (the policy's error against an expert surrogate
    that is zero) and gamma = 0.8, the fixed-point step from x moves y_0 by c w / (2 gamma) = 0.125, past the sine's
    crest at pi / (2 w) = 0.079, and lowers the relaxed objective; halved once (0.0625) it gains. Without the halving
    every step would repeat the same overshoot, be undone, and the ascent would end at x."""
    c, w, gamma, s, zero, policy = _sine_crest()
    adversary = WassersteinAdversary(zero, 0, 0.05, gamma=gamma, dual_rate=0.0)
    start = adversary.relaxed_objective(adversary.errors(policy, zero, s), s, s)
    first = s.clone()
    first[..., 0] += c * w / (2 * gamma)  # the unhalved first step
    assert bool((adversary.relaxed_objective(adversary.errors(policy, zero, first), first, s) < start).all())
    res = adversary.maximize(policy, zero)
    end = adversary.relaxed_objective(adversary.errors(policy, zero, res.y), res.y, s)
    assert bool((end > start).all()) and bool((res.displacement > 0).all())
    assert bool((res.displacement < c * w / (2 * gamma)).all())  # a shorter step than the first one


def test_an_ascent_whose_last_step_is_rejected_returns_its_best_point_and_reports_that_point():
    """The problem of the test above with a single step: the fixed-point step overshoots (relaxed objective
    0.01 (1 + sin 2.5) - 0.8 x 0.125^2 = 0.0035 < 0.01 at x), there is no step left to halve it, so the ascent
    returns x itself: displacement, transport and gain 0, not those of the rejected last point. With more steps
    the reported displacement and inner_end are those of the returned y*."""
    c, w, gamma, s, zero, policy = _sine_crest()
    res = WassersteinAdversary(zero, 0, 0.05, steps=1, gamma=gamma, dual_rate=0.0).maximize(policy, zero)
    assert torch.equal(res.y, s)
    assert bool((res.displacement == 0).all()) and float(res.transport) == 0.0
    assert float(res.inner_start) == pytest.approx(c, rel=1e-12)
    assert float(res.inner_end) == float(res.inner_start)
    adversary = WassersteinAdversary(zero, 0, 0.05, steps=5, gamma=gamma, dual_rate=0.0)
    res = adversary.maximize(policy, zero)
    assert torch.equal(res.displacement, torch.linalg.vector_norm(res.y - s, dim=-1))
    end = adversary.relaxed_objective(adversary.errors(policy, zero, res.y), res.y, s)
    assert float(res.inner_end) == pytest.approx(float(end.mean()), rel=1e-12)


def test_a_dual_update_step_per_state():
    """log gamma += dual_rate log(displacement / rho_L) per state: a state that did not move keeps its gamma, the
    ratio is clipped to [1/2, 2] (a change of at most 2^dual_rate per update), and gamma stays within gamma_bounds."""
    n, L, rho_L, rate = 1, 6, 0.05, 0.5
    data = _zero_labels(torch.zeros(n, L, 16, dtype=torch.float64))
    displacement = torch.tensor([[0.0, rho_L, 1.5 * rho_L, 100 * rho_L, rho_L / 100, 4 * rho_L]],
                                dtype=torch.float64)
    zero = torch.zeros((), dtype=torch.float64)
    result = AscentResult(y=data.s, displacement=displacement, transport=zero, inner_start=zero, inner_end=zero)
    expected = 4.0 * torch.tensor([[1.0, 1.0, 1.5**rate, 2**rate, 2**-rate, 2**rate]], dtype=torch.float64)
    adversary = WassersteinAdversary(data, 1, rho_L, gamma=4.0, dual_rate=rate)
    adversary.update_dual(result)
    torch.testing.assert_close(adversary.gamma, expected, rtol=1e-12, atol=0)
    bounded = WassersteinAdversary(data, 1, rho_L, gamma=4.0, dual_rate=rate, gamma_bounds=(3.0, 5.0))
    bounded.update_dual(result)  # 4 x 2^0.5 = 5.66 is held at 5, 4 x 2^-0.5 = 2.83 at 3
    torch.testing.assert_close(bounded.gamma, expected.clamp(3.0, 5.0), rtol=1e-12, atol=0)


def test_a_shared_gamma_follows_the_transport():
    """gamma_mode = "shared": log gamma += dual_rate log(transport / rho_L) with the transport sqrt(E ||y - x||^2)
    (the W2 distance the ball bounds), not the mean displacement. Displacements (1.4, 0.2) rho_L have transport
    exactly rho_L (mean 0.8 rho_L): gamma stays; (2.1, 0.3) rho_L have transport 1.5 rho_L."""
    rho_L, rate = 0.05, 0.5
    data = _zero_labels(torch.zeros(1, 2, 16, dtype=torch.float64))
    zero = torch.zeros((), dtype=torch.float64)
    for scale, factor in ((1.0, 1.0), (1.5, 1.5**rate)):
        displacement = scale * rho_L * torch.tensor([[1.4, 0.2]], dtype=torch.float64)
        transport = (displacement**2).mean().sqrt()
        result = AscentResult(y=data.s, displacement=displacement, transport=transport, inner_start=zero,
                              inner_end=zero)
        adversary = WassersteinAdversary(data, 1, rho_L, gamma=4.0, dual_rate=rate, gamma_mode="shared")
        adversary.update_dual(result)
        assert adversary.gamma.shape == (1, 1)
        assert float(adversary.gamma) == pytest.approx(4.0 * factor, rel=1e-12)


@pytest.mark.parametrize("p", [1, 2])
def test_the_inner_objective_at_x_is_the_mean_per_state_tasil_loss(p2_policy, p2_data, p):
    """At y = x the relaxed objective is l(x) = sum_j e_j(x), the per-state TaSIL loss summed over the orders:
    the ascent's inner_start at rho_L > 0, and inner_start = inner_end at rho_L = 0 (no ascent) alike."""
    expected = tasil_loss(p2_policy, p2_data, p).errors.detach().sum(0).mean()
    center = WassersteinAdversary(p2_data, p, 0.0).maximize(p2_policy, p2_data)
    ascent = WassersteinAdversary(p2_data, p, 0.05, steps=1, gamma=10.0, dual_rate=0.0).maximize(p2_policy, p2_data)
    for value in (center.inner_start, center.inner_end, ascent.inner_start):
        torch.testing.assert_close(value, expected, rtol=1e-12, atol=0.0)


def test_the_ascent_differentiates_in_the_states_alone_and_restores_each_weight_flag(p2_policy, p2_data):
    """While the ascent runs no weight requires grad (no graph for the weights is built); afterwards each weight is
    as it was: those that required grad do again, and one frozen by the caller (here the first layer) stays
    frozen."""
    policy = copy.deepcopy(p2_policy)
    policy.net[0].weight.requires_grad_(False)
    before = [w.requires_grad for w in policy.parameters()]
    seen = []

    class Recording(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.policy = policy

        def forward(self, s):
            seen.append(any(w.requires_grad for w in self.parameters()))
            return self.policy(s)

    WassersteinAdversary(p2_data, 1, 0.05, steps=2, gamma=10.0).maximize(Recording(), p2_data)
    assert seen and not any(seen)
    assert [w.requires_grad for w in policy.parameters()] == before and before.count(False) == 1


def test_taylor_surrogate_of_the_expert(p2_demos, p2_data):
    expert = ExpertPlanner()
    x = p2_data.s
    zero = torch.zeros_like(x)
    for j, t in enumerate(taylor_targets(p2_data, zero, 2, 2)):
        assert torch.equal(t, p2_data.label(j))
    g = torch.Generator().manual_seed(0)
    direction = torch.randn(x.shape, generator=g, dtype=x.dtype)
    direction[..., 12:] = 0.0
    direction /= torch.linalg.vector_norm(direction, dim=-1, keepdim=True)
    errors = {1: [], 2: []}
    for h in (1e-2, 5e-3):
        with torch.no_grad():
            truth = expert(x + h * direction)
        for order in (1, 2):
            approx = taylor_targets(p2_data, h * direction, 0, order)[0]
            errors[order].append(float((truth - approx).abs().max()))
    # the first-order surrogate errs by O(h^2), the second-order one by O(h^3)
    assert errors[1][0] / errors[1][1] == pytest.approx(4.0, rel=0.1)
    assert errors[2][0] / errors[2][1] == pytest.approx(8.0, rel=0.15)
    assert errors[2][0] < 0.1 * errors[1][0]


def test_bad_adversary_settings(p2_data):
    with pytest.raises(ConfigError, match="rho_L must be >= 0"):
        WassersteinAdversary(p2_data, 1, -0.01)
    with pytest.raises(ConfigError, match="steps"):
        WassersteinAdversary(p2_data, 1, 0.05, steps=0)
    with pytest.raises(ConfigError, match="step_size"):
        WassersteinAdversary(p2_data, 1, 0.05, step_size=1.5)
    with pytest.raises(ConfigError, match="gamma"):
        WassersteinAdversary(p2_data, 1, 0.05, gamma=0.0)
    with pytest.raises(ConfigError, match="gamma_mode"):
        WassersteinAdversary(p2_data, 1, 0.05, gamma_mode="global")
    with pytest.raises(ConfigError, match="perturb"):
        WassersteinAdversary(p2_data, 1, 0.05, perturb="velocity")
    no_hessian = ExpertData(s=p2_data.s, a=p2_data.a, jacobian=p2_data.jacobian)
    with pytest.raises(ConfigError, match="Hessians"):
        WassersteinAdversary(no_hessian, 2, 0.05)
