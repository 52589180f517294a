"""The safety term (eqs. 14-15): the closed-form tightening, the predictions, the penalty and lambda = 0."""

import math

import numpy as np
import pytest
import torch

from drsil_mj.config import ConfigError
from drsil_mj.demos import DemoConfig, generate_demonstrations
from drsil_mj.learning.dr_tasil import WassersteinAdversary, dr_tasil_loss
from drsil_mj.learning.expert_data import ExpertData
from drsil_mj.learning.safety import (SafetyConstraints, SafetyTerms, penalty_function, safe_loss, safety_penalty,
                                      tightening)
from drsil_mj.planner.expert import ExpertPlanner
from drsil_mj.planner.policy import MLPPolicy, PolicyConfig
from drsil_mj.seeding import torch_generator
from drsil_mj.task import TaskConfig


@pytest.fixture(scope="module")
def demos():
    return generate_demonstrations(DemoConfig(n_rollouts=4, steps=60))


@pytest.fixture(scope="module")
def data(demos):
    return ExpertData.from_demonstrations(demos, 1, dtype=torch.float64)


def test_tightening_closed_form(model):
    task = TaskConfig(safe_halfplanes=((1.0, 0.0, 0.8), (0.0, 2.0, 1.6), (3.0, -4.0, 2.0)))
    C, _ = task.constraint_matrix(16)
    rho_L, delta_s = 0.04, 0.1
    expected = np.array([1.0, 2.0, 5.0]) * rho_L / math.sqrt(delta_s / 3)
    np.testing.assert_allclose(tightening(C, rho_L, delta_s), expected, rtol=1e-15)
    cons = SafetyConstraints.build(model, task, rho_L, delta_s, dtype=torch.float64)
    np.testing.assert_allclose(cons.margin.numpy(), expected, rtol=1e-15)
    # Z = c^T z - d + margin, on the position entries of the planner state
    z = torch.zeros(2, 16, dtype=torch.float64)
    z[0, :2] = torch.tensor([0.5, 0.1])
    Z = cons.values(z)
    torch.testing.assert_close(Z[0], torch.tensor([0.5 - 0.8, 0.2 - 1.6, 1.5 - 0.4 - 2.0], dtype=torch.float64)
                               + cons.margin)
    # the default task: n_c = 2, tightening = rho_L / sqrt(0.05) = 4.47 rho_L for both half-planes
    default = SafetyConstraints.build(model, TaskConfig(), rho_L, delta_s, dtype=torch.float64)
    np.testing.assert_allclose(default.margin.numpy(), rho_L / math.sqrt(0.05), rtol=1e-15)


def test_one_step_prediction_under_the_expert_is_the_next_expert_state(model, demos, data):
    """z_k = A_p s_k + B_p pi*(s_k) is exactly where the nominal model takes the expert next."""
    cons = SafetyConstraints.build(model, TaskConfig(), 0.0, 0.1, dtype=torch.float64)
    expert = ExpertPlanner()
    with torch.no_grad():
        z = cons.predict(expert, data.s, horizon=3)
    s = data.s
    torch.testing.assert_close(z[0, :, :-1], s[:, 1:], rtol=0, atol=1e-12)
    torch.testing.assert_close(z[1, :, :-2], s[:, 2:], rtol=0, atol=1e-12)
    torch.testing.assert_close(z[2, :, :-3], s[:, 3:], rtol=0, atol=1e-12)


def test_penalty_is_zero_deeper_inside_than_the_margin_and_positive_outside(model, data):
    rho_L = 0.02
    cons = SafetyConstraints.build(model, TaskConfig(), rho_L, 0.1, dtype=torch.float64)
    expert = ExpertPlanner()
    with torch.no_grad():
        z = cons.predict(expert, data.s)[0]
        raw = z @ cons.C.T - cons.d  # c^T z - d without the tightening
    deep = (raw < -cons.margin).all(-1)  # deeper inside than the margin, on every constraint
    assert 0 < int(deep.sum()) < deep.numel()  # the circle touches the boundary: both kinds occur
    inside = ExpertData(s=data.s[deep][None], a=data.a[deep][None], jacobian=data.jacobian[deep][None])
    terms = safety_penalty(expert, inside.s, cons)
    assert float(terms.penalty.detach()) == 0.0 and terms.worst_margin < 0.0 and terms.violation_fraction == 0.0
    # a learned policy (here one whose output layer starts at zero, Delta d = 0, so z = A_p s): on the
    # states whose prediction is deeper inside than the margin, penalty and gradient vanish exactly (ReLU)
    policy = MLPPolicy.from_demonstrations(PolicyConfig(dtype="float64"), data.s.numpy(), torch_generator(0))
    with torch.no_grad():
        own = ((data.s @ cons.A_p.T) @ cons.C.T - cons.d < -cons.margin).all(-1)
    assert int(own.sum()) > 0
    t = safety_penalty(policy, data.s[own][None], cons)
    t.penalty.backward()
    assert float(t.penalty.detach()) == 0.0
    assert all(p.grad is None or float(p.grad.abs().max()) == 0.0 for p in policy.parameters())
    policy.zero_grad()
    t = safety_penalty(policy, data.s[~own][None], cons)
    t.penalty.backward()
    assert float(t.penalty.detach()) > 0.0 and float(policy.net[-1].bias.grad.abs().max()) > 0.0
    # outside: the penalty is the sum of ReLU(Z) over time and constraints, averaged over trajectories
    full = safety_penalty(expert, data.s, cons)
    expected = torch.relu(cons.values(z)).sum(dim=(1, 2)).mean()
    torch.testing.assert_close(full.penalty, expected, rtol=1e-14, atol=0)
    assert float(full.penalty.detach()) > 0 and full.violation_fraction == pytest.approx(float((~deep).double().mean()))


def test_a_prediction_on_the_tightened_boundary_is_inside():
    """Z <= 0 meets eq. (14): a prediction with Z^j = 0 exactly is inside the tightened set (its ReLU penalty is 0), so
    it does not count as a violation; one a hair above 0 does. worst_margin is the largest Z."""
    Z = torch.tensor([[0.0, -1.0], [1e-12, -1.0], [-1.0, -1.0], [-0.5, 0.2]], dtype=torch.float64)
    terms = SafetyTerms(penalty=penalty_function(Z).sum(), Z=Z.reshape(1, 2, 2, 2))  # (H, n, L, n_c)
    assert terms.violation_fraction == 0.5
    assert terms.worst_margin == 0.2


def test_lambda_zero_gives_the_robust_loss(model, data):
    policy = MLPPolicy.from_demonstrations(PolicyConfig(dtype="float64", zero_output=False), data.s.numpy(),
                                           torch_generator(1))
    adversary = WassersteinAdversary(data, 1, 0.03, gamma=10.0)
    dr = dr_tasil_loss(policy, data, adversary, "smooth-max", 3e-3)
    cons = SafetyConstraints.build(model, TaskConfig(), 0.03, 0.1, dtype=torch.float64)
    safety = safety_penalty(policy, data.s, cons)
    assert float(safety.penalty.detach()) > 0
    assert safe_loss(dr.total, safety, 0.0) is dr.total
    torch.testing.assert_close(safe_loss(dr.total, safety, 2.5), dr.total + 2.5 * safety.penalty, rtol=0, atol=0)


def test_multi_step_horizon_and_smooth_penalties(model, data):
    cons = SafetyConstraints.build(model, TaskConfig(), 0.02, 0.1, dtype=torch.float64)
    expert = ExpertPlanner()
    one = safety_penalty(expert, data.s, cons, horizon=1)
    three = safety_penalty(expert, data.s, cons, horizon=3)
    assert three.Z.shape == (3, *data.s.shape[:2], 2)
    torch.testing.assert_close(three.Z[0], one.Z[0])
    torch.testing.assert_close(three.penalty, torch.relu(three.Z).sum(dim=(0, 2, 3)).mean())
    Z = torch.linspace(-0.1, 0.1, 11, dtype=torch.float64)
    torch.testing.assert_close(penalty_function(Z, "elu", 50.0), torch.nn.functional.elu(50 * Z) / 50)
    torch.testing.assert_close(penalty_function(Z, "softplus", 50.0), torch.log1p(torch.exp(50 * Z)) / 50)
    far = torch.tensor(0.3, dtype=torch.float64)
    assert float(penalty_function(far, "softplus", 1e3)) == pytest.approx(0.3, abs=1e-12)
    # the default sharpness is 100 / m, TrainConfig's and the CLI's default
    torch.testing.assert_close(penalty_function(Z, "softplus"), torch.log1p(torch.exp(100 * Z)) / 100)
    with pytest.raises(ConfigError, match="penalty"):
        penalty_function(Z, "gelu")


def test_multi_step_penalty_gradient_follows_the_policy_through_its_own_predictions(model, data):
    """With H > 1 the policy acts on its own predictions, z^(h+1) = A_p z^(h) + B_p pi(z^(h)), so the penalty's
    gradient in the weights includes the path through pi's input z^(h): it matches central differences (a smooth
    penalty; float64) only if that path is kept."""
    cons = SafetyConstraints.build(model, TaskConfig(), 0.02, 0.1, dtype=torch.float64)
    policy = MLPPolicy.from_demonstrations(PolicyConfig(dtype="float64", zero_output=False), data.s.numpy(),
                                           torch_generator(2))
    params = list(policy.parameters())

    def loss() -> torch.Tensor:
        return safety_penalty(policy, data.s, cons, penalty="softplus", sharpness=20.0, horizon=3).penalty

    policy.zero_grad()
    loss().backward()
    g = torch.Generator().manual_seed(0)
    v = [torch.randn(prm.shape, generator=g, dtype=prm.dtype) for prm in params]
    analytic = sum((prm.grad * vi).sum() for prm, vi in zip(params, v))
    saved = [prm.detach().clone() for prm in params]
    eps = 1e-6

    def loss_at(sign: float) -> torch.Tensor:
        with torch.no_grad():
            for prm, vi in zip(params, v):
                prm.add_(sign * eps * vi)
            value = loss()
            for prm, w in zip(params, saved):
                prm.copy_(w)
        return value

    numeric = (loss_at(1.0) - loss_at(-1.0)) / (2 * eps)
    assert abs(float(analytic)) > 1e-3  # a non-trivial directional derivative
    torch.testing.assert_close(analytic.detach(), numeric, rtol=1e-5, atol=1e-9)


def test_expert_inside_fraction_counts_predictions_inside_every_tightened_constraint():
    """The fraction of one-step predictions z = A_p s + B_p a with Z^j <= 0 for every j: on a model with A_p = I and
    B_p moving x by a_0, and the half-planes x, y <= 0.75 tightened by 0.25 (exact binary values), a prediction on
    the tightened boundary (Z = 0) is inside, one outside on a single constraint is not, and it is the prediction
    (not the state) that counts."""
    B_p = torch.zeros(16, 4, dtype=torch.float64)
    B_p[0, 0] = 1.0
    cons = SafetyConstraints(A_p=torch.eye(16, dtype=torch.float64), B_p=B_p,
                             C=torch.eye(2, 16, dtype=torch.float64), d=torch.full((2,), 0.75, dtype=torch.float64),
                             margin=torch.full((2,), 0.25, dtype=torch.float64))
    s = torch.zeros(5, 16, dtype=torch.float64)
    a = torch.zeros(5, 4, dtype=torch.float64)
    s[0, :2] = torch.tensor([0.5, 0.0])  # Z = (0, -0.5): on the boundary, inside
    s[1, :2], a[1, 0] = torch.tensor([0.25, 0.0]), 0.5  # the state is inside, its prediction x = 0.75 is not
    s[2, :2] = torch.tensor([0.0, 0.75])  # outside on y only
    s[3, :2] = torch.tensor([0.25, 0.25])  # inside
    assert cons.expert_inside_fraction(s, a) == 0.6  # rows 0, 3, 4
    assert cons.expert_inside_fraction(s[None, [0, 3, 4]], a[None, [0, 3, 4]]) == 1.0
    assert cons.expert_inside_fraction(s[1:3], a[1:3]) == 0.0


@pytest.mark.parametrize("delta_s", [0.0, 1.0, 1.5, -0.1])
def test_bad_risk_level_and_radius(delta_s):
    C = np.eye(2, 16)
    with pytest.raises(ConfigError, match=r"delta_s must lie in \(0.0, 1.0\)"):
        tightening(C, 0.02, delta_s)
    with pytest.raises(ConfigError, match="rho_L must be >= 0"):
        tightening(C, -0.02, 0.1)
