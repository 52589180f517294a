"""TaSIL (eq. 3): p = 0 is BC, derivatives match finite differences, gradients reach the weights."""

import math

import numpy as np
import pytest
import torch

from drsil_mj.config import ConfigError
from drsil_mj.demos import DemoConfig, generate_demonstrations
from drsil_mj.learning.expert_data import ExpertData
from drsil_mj.learning.tasil import aggregate, policy_derivatives, tasil_loss


@pytest.mark.parametrize("aggregation", ["mean", "max", "smooth-max"])
def test_order_zero_is_plain_behaviour_cloning(p2_policy, p2_data, aggregation):
    with torch.no_grad():
        err = torch.linalg.vector_norm(p2_policy(p2_data.s) - p2_data.a, dim=-1)  # (n, L) plain BC errors
    expected = {"mean": err.mean(), "max": err.max(dim=1).values.mean(),
                "smooth-max": (1e-3 * torch.logsumexp(err / 1e-3, dim=1)).mean()}[aggregation]
    got = tasil_loss(p2_policy, p2_data, 0, aggregation, temperature=1e-3)
    assert got.per_order.shape == (1,)
    torch.testing.assert_close(got.total.detach(), expected, rtol=1e-14, atol=0)


def test_jacobian_term_matches_finite_differences(p2_policy, p2_data):
    s = p2_data.s.reshape(-1, 16)[::7]  # a few states
    value, jac = policy_derivatives(p2_policy, s, 1)
    h = 1e-5
    fd = torch.empty_like(jac)
    with torch.no_grad():
        for k in range(16):
            e = torch.zeros(16, dtype=s.dtype)
            e[k] = h
            fd[..., k] = (p2_policy(s + e) - p2_policy(s - e)) / (2 * h)
        torch.testing.assert_close(value, p2_policy(s), rtol=1e-14, atol=1e-15)
    # central differences: truncation O(h^2 f''') ~ 1e-10 plus rounding O(eps / h) ~ 1e-11
    torch.testing.assert_close(jac.detach(), fd, rtol=0, atol=1e-8)
    # and the loss's Jacobian term is || J_pi - J* ||_F of exactly this Jacobian
    full = tasil_loss(p2_policy, p2_data, 1, "mean")
    J = policy_derivatives(p2_policy, p2_data.s, 1)[1]
    expected = torch.linalg.matrix_norm(J - p2_data.jacobian).mean()
    torch.testing.assert_close(full.per_order[1].detach(), expected.detach(), rtol=1e-14, atol=0)


def test_hessian_term_matches_finite_differences_of_the_jacobian(p2_policy, p2_data):
    s = p2_data.s.reshape(-1, 16)[::11]
    _, _, hess = policy_derivatives(p2_policy, s, 2)
    h = 1e-5
    fd = torch.empty_like(hess)
    for k in range(16):
        e = torch.zeros(16, dtype=s.dtype)
        e[k] = h
        plus, minus = policy_derivatives(p2_policy, s + e, 1)[1], policy_derivatives(p2_policy, s - e, 1)[1]
        fd[..., k] = (plus - minus).detach() / (2 * h)
    torch.testing.assert_close(hess.detach(), fd, rtol=0, atol=1e-7)
    torch.testing.assert_close(hess.detach(), hess.detach().transpose(-1, -2), rtol=0, atol=1e-12)  # symmetric


@pytest.mark.parametrize("p", [1, 2])
def test_gradients_reach_every_weight_and_match_finite_differences(p2_policy, p2_data, p):
    # the derivative terms alone (order >= 1) must move every weight; only the output bias, on which no
    # derivative of pi depends, gets exactly zero
    p2_policy.zero_grad()
    tasil_loss(p2_policy, p2_data, p, "mean").per_order[1:].sum().backward()
    for name, prm in p2_policy.named_parameters():
        if name == "net.4.bias":
            assert torch.count_nonzero(prm.grad) == 0
        else:
            assert prm.grad is not None and torch.count_nonzero(prm.grad) == prm.numel(), name
    # directional derivative of the full loss along a random direction v in weight space
    params = list(p2_policy.parameters())
    p2_policy.zero_grad()
    tasil_loss(p2_policy, p2_data, p, "mean").total.backward()
    g = torch.Generator().manual_seed(0)
    v = [torch.randn(prm.shape, generator=g, dtype=prm.dtype) for prm in params]
    analytic = sum((prm.grad * vi).sum() for prm, vi in zip(params, v))
    eps = 1e-6

    saved = [prm.detach().clone() for prm in params]

    def loss_at(sign):
        with torch.no_grad():
            for prm, vi in zip(params, v):
                prm.add_(sign * eps * vi)
        value = tasil_loss(p2_policy, p2_data, p, "mean").total.detach()
        with torch.no_grad():  # restored exactly (x + e - e can differ from x in the last bit): the policy is shared
            for prm, w in zip(params, saved):
                prm.copy_(w)
        return value

    numeric = (loss_at(1) - loss_at(-1)) / (2 * eps)
    torch.testing.assert_close(analytic.detach(), numeric, rtol=1e-5, atol=1e-9)
    p2_policy.zero_grad()


def test_loss_sums_the_orders_and_the_hessian_term_is_its_frobenius_norm(p2_policy, p2_data):
    """Eq. (3) sums the aggregated orders j = 0..p: l_2 = l_1 + (Hessian term), with the lower orders unchanged, and
    the Hessian term is the max over time of || d^2 pi - d^2 pi* ||_F over the whole (4, 16, 16) tensor."""
    two = tasil_loss(p2_policy, p2_data, 2, "max")
    one = tasil_loss(p2_policy, p2_data, 1, "max")
    torch.testing.assert_close(two.per_order[:2].detach(), one.per_order.detach(), rtol=1e-14, atol=0)
    torch.testing.assert_close(two.total.detach(), (one.total + two.per_order[2]).detach(), rtol=1e-14, atol=0)
    H = policy_derivatives(p2_policy, p2_data.s, 2)[2].detach()
    frobenius = (H - p2_data.hessian).pow(2).sum(dim=(-3, -2, -1)).sqrt()  # (n, L)
    torch.testing.assert_close(two.per_order[2].detach(), frobenius.max(dim=1).values.mean(), rtol=1e-12, atol=0)


def test_smooth_max_upper_bounds_the_papers_max():
    g = torch.Generator().manual_seed(1)
    e = torch.rand(2, 4, 150, generator=g, dtype=torch.float64) * 1e-2
    hard = aggregate(e, "max")
    for tau in (1e-2, 1e-3, 1e-5):
        soft = aggregate(e, "smooth-max", tau)
        assert (soft >= hard).all() and (soft <= hard + tau * math.log(150) + 1e-15).all()
    torch.testing.assert_close(aggregate(e, "smooth-max", 1e-7), hard, rtol=0, atol=1e-6)
    torch.testing.assert_close(aggregate(e, "mean"), e.mean(dim=(-2, -1)))


def test_bad_order_aggregation_and_missing_hessians(p2_policy, p2_data, p2_demos):
    for p in (3, -1, 1.5, 1.0, True):
        with pytest.raises(ConfigError, match="order p must be one of 0, 1, 2"):
            tasil_loss(p2_policy, p2_data, p)
    with pytest.raises(ConfigError, match="aggregation"):
        tasil_loss(p2_policy, p2_data, 1, "median")
    with pytest.raises(ConfigError, match="temperature"):
        tasil_loss(p2_policy, p2_data, 1, "smooth-max", temperature=0.0)
    no_hessian = generate_demonstrations(DemoConfig(n_rollouts=1, steps=5))
    with pytest.raises(ConfigError, match="'hessian'"):
        ExpertData.from_demonstrations(no_hessian, 2)
    assert ExpertData.from_demonstrations(no_hessian, 1).hessian is None


def test_expert_data_keeps_rollouts_and_dtype(p2_demos):
    d = ExpertData.from_demonstrations(p2_demos, 1)
    assert d.s.shape == (3, 20, 16) and d.jacobian.shape == (3, 20, 4, 16) and d.s.dtype == torch.float32
    assert d.hessian is None  # order 1 keeps no Hessians (they are 16x the Jacobians' size), though the data has them
    with pytest.raises(ValueError, match="no expert label of order 2"):
        d.label(2)
    np.testing.assert_allclose(d.a.numpy(), p2_demos.a, rtol=1e-6, atol=1e-8)
    assert (d.n_rollouts, d.steps, d.n_samples) == (3, 20, 60)  # n != L, so an axis mix-up shows
    d2 = ExpertData.from_demonstrations(p2_demos, 2, dtype=torch.float32)
    assert all(t.dtype == torch.float32 for t in (d2.s, d2.a, d2.jacobian, d2.hessian))  # every tensor, not only s
    for order in (-1, 3):  # order -1 would have indexed the Hessians
        with pytest.raises(ValueError, match=f"no expert label of order {order}"):
            d2.label(order)


def test_expert_data_checks_the_demonstrations_again():
    """A dataset changed in place after construction (its arrays stay writable) is checked again before training."""
    demos = generate_demonstrations(DemoConfig(n_rollouts=1, steps=5))
    demos.jacobian[0, 2, 1, 3] = np.nan
    with pytest.raises(ValueError, match="'jacobian' holds non-finite values"):
        ExpertData.from_demonstrations(demos, 1)
