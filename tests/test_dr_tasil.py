"""Distributionally robust TaSIL (eq. 10): the Theorem at rho_L = 0, the inner ascent, the dual update."""

import pytest
import torch

from drsil_mj.config import ConfigError
from drsil_mj.demos import DemoConfig, generate_demonstrations
from drsil_mj.learning.dr_tasil import WassersteinAdversary, dr_tasil_loss, taylor_targets
from drsil_mj.learning.expert_data import ExpertData
from drsil_mj.learning.tasil import tasil_loss
from drsil_mj.planner.expert import ExpertPlanner
from drsil_mj.planner.policy import MLPPolicy, PolicyConfig
from drsil_mj.seeding import torch_generator


@pytest.fixture(scope="module")
def demos():
    return generate_demonstrations(DemoConfig(n_rollouts=3, steps=20, hessian=True))


@pytest.fixture(scope="module")
def data(demos):
    return ExpertData.from_demonstrations(demos, 2, dtype=torch.float64)


@pytest.fixture(scope="module")
def policy(demos):
    return MLPPolicy.from_demonstrations(PolicyConfig(dtype="float64", zero_output=False), demos.s, torch_generator(7))


@pytest.mark.parametrize("p", [0, 1, 2])
@pytest.mark.parametrize("aggregation", ["mean", "max", "smooth-max"])
def test_rho_zero_is_exactly_tasil(policy, data, p, aggregation):
    """The paper's Theorem: without uncertainty the DR loss coincides with TaSIL's."""
    adversary = WassersteinAdversary(data, p, 0.0)
    dr = dr_tasil_loss(policy, data, adversary, aggregation, 3e-3)
    ref = tasil_loss(policy, data, p, aggregation, 3e-3)
    assert torch.equal(dr.total, ref.total) and torch.equal(dr.per_order, ref.per_order)
    dr.total.backward()
    g_dr = [prm.grad.clone() for prm in policy.parameters()]
    policy.zero_grad()
    ref.total.backward()
    for a, b in zip(g_dr, policy.parameters()):
        assert torch.equal(a, b.grad)
    policy.zero_grad()
    assert float(dr.ascent.transport) == 0.0 and torch.equal(dr.ascent.y, data.s)


@pytest.mark.parametrize("p", [0, 1, 2])
@pytest.mark.parametrize("objective", ["loss", "value"])
def test_inner_maximization_increases_the_inner_objective(policy, data, p, objective):
    adversary = WassersteinAdversary(data, p, 0.05, gamma=10.0, dual_rate=0.0, objective=objective)
    res = adversary.maximize(policy, data)
    order = p if objective == "loss" else 0
    x = data.s
    start = adversary.relaxed_objective(adversary.errors(policy, data, x, order), x, x)
    end = adversary.relaxed_objective(adversary.errors(policy, data, res.y, order), res.y, x)
    assert float(res.inner_end) > float(res.inner_start) > 0.0
    torch.testing.assert_close(res.inner_start, start.mean().detach())
    assert bool((end >= start).all())  # per state, never below its value at x
    # and close to the optimum of the linearized problem, max_d g.d - gamma |d|^2 = |g|^2 / (4 gamma)
    y = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(adversary.errors(policy, data, y, order).sum(), y)
    linearized = ((g * adversary.mask) ** 2).sum(-1) / (4 * 10.0)
    assert float((end - start).mean()) == pytest.approx(float(linearized.mean()), rel=0.3)
    # at the worst case the imitation errors are larger than at the expert states
    assert float(adversary.errors(policy, data, res.y, order).sum(0).mean()) > float(start.mean())


def test_transport_grows_with_one_over_gamma(policy, data):
    transports = []
    for gamma in (1000.0, 300.0, 100.0, 30.0, 10.0):
        adversary = WassersteinAdversary(data, 1, 0.05, gamma=gamma, dual_rate=0.0)
        transports.append(float(adversary.maximize(policy, data).transport))
    assert all(b > a for a, b in zip(transports, transports[1:])), transports
    # for large gamma the maximizer is x + grad l / (2 gamma): transport * gamma is nearly constant
    assert transports[1] * 300 == pytest.approx(transports[0] * 1000, rel=0.05)


@pytest.mark.parametrize("gamma_mode", ["per-state", "shared"])
def test_dual_update_meets_rho_L(policy, data, gamma_mode):
    rho_L = 0.05
    adversary = WassersteinAdversary(data, 1, rho_L, gamma=1.0, dual_rate=0.5, gamma_mode=gamma_mode)
    first = adversary.maximize(policy, data)
    assert abs(float(first.transport) - rho_L) > 0.1 * rho_L  # gamma = 1 starts far from the ball's radius
    for _ in range(20):
        res = adversary.maximize(policy, data)
        adversary.update_dual(res)
    res = adversary.maximize(policy, data)
    assert float(res.transport) == pytest.approx(rho_L, rel=0.10)
    if gamma_mode == "per-state":  # each state's own ball is met
        assert float((res.displacement - rho_L).abs().max()) < 0.10 * rho_L


def test_only_the_physical_state_is_perturbed_by_default(policy, data):
    y = WassersteinAdversary(data, 1, 0.05, gamma=10.0).maximize(policy, data).y
    assert torch.equal(y[..., 12:], data.s[..., 12:]) and not torch.equal(y[..., :12], data.s[..., :12])
    y_all = WassersteinAdversary(data, 1, 0.05, gamma=10.0, perturb="all").maximize(policy, data).y
    assert not torch.equal(y_all[..., 12:], data.s[..., 12:])


def test_taylor_surrogate_of_the_expert(demos, data):
    expert = ExpertPlanner()
    x = data.s
    zero = torch.zeros_like(x)
    for j, t in enumerate(taylor_targets(data, zero, 2, 2)):
        assert torch.equal(t, data.label(j))
    g = torch.Generator().manual_seed(0)
    direction = torch.randn(x.shape, generator=g, dtype=x.dtype)
    direction[..., 12:] = 0.0
    direction /= torch.linalg.vector_norm(direction, dim=-1, keepdim=True)
    errors = {1: [], 2: []}
    for h in (1e-2, 5e-3):
        with torch.no_grad():
            truth = expert(x + h * direction)
        for order in (1, 2):
            approx = taylor_targets(data, h * direction, 0, order)[0]
            errors[order].append(float((truth - approx).abs().max()))
    # the first-order surrogate errs by O(h^2), the second-order one by O(h^3)
    assert errors[1][0] / errors[1][1] == pytest.approx(4.0, rel=0.1)
    assert errors[2][0] / errors[2][1] == pytest.approx(8.0, rel=0.15)
    assert errors[2][0] < 0.1 * errors[1][0]


def test_bad_adversary_settings(data):
    with pytest.raises(ConfigError, match="rho_L must be >= 0"):
        WassersteinAdversary(data, 1, -0.01)
    with pytest.raises(ConfigError, match="steps"):
        WassersteinAdversary(data, 1, 0.05, steps=0)
    with pytest.raises(ConfigError, match="step_size"):
        WassersteinAdversary(data, 1, 0.05, step_size=1.5)
    with pytest.raises(ConfigError, match="gamma"):
        WassersteinAdversary(data, 1, 0.05, gamma=0.0)
    with pytest.raises(ConfigError, match="gamma_mode"):
        WassersteinAdversary(data, 1, 0.05, gamma_mode="global")
    with pytest.raises(ConfigError, match="perturb"):
        WassersteinAdversary(data, 1, 0.05, perturb="position")
    no_hessian = ExpertData(s=data.s, a=data.a, jacobian=data.jacobian)
    with pytest.raises(ConfigError, match="Hessians"):
        WassersteinAdversary(no_hessian, 2, 0.05)
