"""L1-DRAC (paper, Section III-A): cancellation, projection, discretization, bad input."""

import math

import numpy as np
import pytest
import scipy.linalg

from drsil_mj.config import ConfigError
from drsil_mj.control.l1_drac import L1Config, L1DRAC, matched_projection, steady_state_gain
from drsil_mj.model import UAVModel
from drsil_mj.plant.uncertainty import Uncertainty, UncertaintyConfig
from drsil_mj.rollout import rollout
from drsil_mj.timing import TimingConfig


def _hover(model, n=2):
    x0 = np.zeros((n, 12))
    x0[:, 0], x0[:, 2] = -0.8, 1.0
    return x0


class Hold:
    """Planner that keeps the reference where it is (Delta d = 0)."""

    def act(self, s):
        return np.zeros((s.shape[0], 4))


H = np.array([0.04, -0.03, 0.02, 0.05])


def _constant(h):
    return Uncertainty(H_mu=lambda x, t: np.broadcast_to(h, (x.shape[0], 4)).copy(), aleatoric=False)


@pytest.mark.parametrize("law", ["paper", "exact"])
def test_constant_matched_disturbance_is_estimated_and_cancelled(model, law):
    cfg = L1Config(adaptation=law)
    tr = rollout(model, Hold(), _hover(model), uncertainty=_constant(H), l1=cfg)
    k = round(5 / cfg.omega / model.dt)  # 5 / omega seconds
    ratio = tr.u_l1[:, k:] / -H
    ss = steady_state_gain(cfg, model.dt)
    # Closed-form steady state of the sampled-data law: e^{-lambda T} (exact), 1/(2 - e^{-lambda T}) (paper).
    expected = math.exp(-cfg.lambda_s * cfg.T_s) if law == "exact" else 1 / (2 - math.exp(-cfg.lambda_s * cfg.T_s))
    assert ss == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(ratio, ss, rtol=0.02)  # within 2 % after 5 / omega
    np.testing.assert_allclose(tr.u_l1[:, -1] / -H, ss, rtol=1e-9)  # and converges to it
    # The state returns to the nominal trajectory, up to the residual (1 - ss) of the disturbance.
    plain = rollout(model, Hold(), _hover(model), uncertainty=_constant(H))
    nominal = rollout(model, Hold(), _hover(model))
    dev_l1 = np.abs(tr.x[:, -1] - nominal.x[:, -1]).max()
    dev_plain = np.abs(plain.x[:, -1] - nominal.x[:, -1]).max()
    assert dev_l1 < 1.1 * (1 - ss) * dev_plain


def test_fine_adaptation_period_cancels_to_two_percent():
    """As lambda_s T_s -> 0 the sampled-data bias vanishes: U_L1 -> -H within 2 % after 5 / omega."""
    model = UAVModel(timing=TimingConfig(dt=0.001, planner_period=0.1, horizon=2.0))
    cfg = L1Config(T_s=0.001)
    tr = rollout(model, Hold(), _hover(model), uncertainty=_constant(H), l1=cfg)
    k = round(5 / cfg.omega / model.dt)
    np.testing.assert_allclose(tr.u_l1[:, k:] / -H, 1.0, rtol=0.02)


def test_unmatched_disturbance_is_not_cancelled(model):
    P = matched_projection(model.B_c)
    B_u = scipy.linalg.null_space(model.B_c.T)
    f = 0.3 * B_u[:, 0]  # a drift orthogonal to range(B_c)
    assert np.abs(P @ f).max() < 1e-12
    unc = Uncertainty(drift=lambda x, t: np.broadcast_to(f, x.shape).copy(), aleatoric=False)
    with_l1 = rollout(model, Hold(), _hover(model), uncertainty=unc, l1=L1Config())
    plain = rollout(model, Hold(), _hover(model), uncertainty=unc)
    assert np.abs(with_l1.predictor_error).max() > 1e-4  # the predictor sees it...
    assert np.abs(with_l1.u_l1).max() < 1e-12  # ...but U_L1 does not act on it
    np.testing.assert_allclose(with_l1.x, plain.x, atol=1e-10)
    assert np.abs(plain.x[:, -1] - rollout(model, Hold(), _hover(model)).x[:, -1]).max() > 1e-3


def test_no_uncertainty_keeps_l1_identically_zero(model, expert):
    tr = rollout(model, expert, _hover(model, 4), l1=L1Config())
    assert np.count_nonzero(tr.u_l1) == 0 and np.count_nonzero(tr.predictor_error) == 0


@pytest.mark.parametrize("law", ["paper", "exact"])
def test_noise_only_u_l1_matches_its_stationary_law(model, expert, law):
    """Noise only: U_L1 is a stationary Gaussian whose covariance has a closed form (Lyapunov).

    On the linear plant the predictor's residual is exactly A_sigma dW, so (X_tilde, U_L1) is a linear
    system driven by white noise of covariance A_sigma A_sigma^T / dt; its stationary covariance is the
    solution of a discrete Lyapunov equation. The bound: |U_L1| stays within 4.5 of its stationary standard
    deviations in all but 1e-4 of the samples (a Gaussian leaves it with probability 7e-6; measured 7e-6,
    the largest of the 2.4 M correlated samples at 5.2 sd).
    """
    cfg = L1Config(adaptation=law)
    n = 400
    tr = rollout(model, expert, np.repeat(_hover(model, 1), n, 0), uncertainty=UncertaintyConfig.aleatoric_only(),
                 l1=cfg, seed=5)
    h, lam = model.dt, cfg.lambda_s
    phi, c = (1 - math.exp(-lam * h)) / lam, math.exp(-lam * h) + (1 - math.exp(-lam * h)) / lam * cfg.gain()
    a, b, g = math.exp(-cfg.omega * h), 1 - math.exp(-cfg.omega * h), cfg.gain()
    P = matched_projection(model.B_c)
    F = np.block([[c * np.eye(12), np.zeros((12, 4))], [-b * g * P, a * np.eye(4)]])
    E = np.vstack([-phi * np.eye(12), np.zeros((4, 12))])
    cov_d = model.A_sigma @ model.A_sigma.T / h
    sigma = scipy.linalg.solve_discrete_lyapunov(F, E @ cov_d @ E.T)
    sd = np.sqrt(np.diag(sigma)[12:])
    u = tr.u_l1[:, 200:]  # after 2 s of burn-in
    # 400 x 1300 samples, correlated over ~1/omega = 0.2 s: ~13 000 independent ones, so the sample std has
    # a relative standard error ~ 1/sqrt(2 x 13 000) = 0.6 %; measured within 0.8 %, 3 % is 5 standard errors
    np.testing.assert_allclose(u.std(axis=(0, 1)), sd, rtol=0.03)
    assert (np.abs(tr.u_l1) < 4.5 * sd).mean() > 0.9999
    # Small: at the defaults sd = (0.15 mm, 0.15 mm, 15 mm, 0.3 mrad) of reference (x_d, y_d, z_d, psi_d);
    # z_d is the largest because the vertical-velocity noise is fully matched (it enters with the thrust).
    assert sd[:2].max() < 1e-3 and sd[2] < 0.02 and sd[3] < 1e-3


def test_l1_keeps_the_expert_closer_to_nominal_under_sinusoids(model, expert, task):
    from drsil_mj.initial_conditions import EVAL_LAW, sample_initial_conditions

    x0, d0 = sample_initial_conditions(EVAL_LAW, task, 60, seed=2, purpose="test")
    nominal = rollout(model, expert, x0, d0)
    unc = UncertaintyConfig()
    plain = rollout(model, expert, x0, d0, uncertainty=unc, seed=2)
    aug = rollout(model, expert, x0, d0, uncertainty=unc, l1=L1Config(), seed=2)
    err = lambda tr: np.linalg.norm(tr.positions - nominal.positions, axis=-1)  # noqa: E731
    e_plain, e_aug = err(plain), err(aug)
    print(f"position error vs nominal expert: mean {e_plain.mean():.4f} -> {e_aug.mean():.4f}, "
          f"max {e_plain.max():.4f} -> {e_aug.max():.4f}")
    assert e_aug.mean() < 0.75 * e_plain.mean()
    assert e_aug.max() < e_plain.max()


def _fine_reference(model, cfg, x0, sigma, U_star, steps, fine=200):
    """Integrate the continuous true system, predictor and filter with RK4 at dt / fine.

    Sampled-data assumptions shared with the implementation: the applied input U* + U_L1(t_k) and
    the uncertainty sigma_k are held over each control step; Lambda_hat is updated every T_s from
    the predictor error. The filter state itself evolves continuously.
    """
    h = model.dt
    P = matched_projection(model.B_c)
    n = x0.shape[0]
    x, xh, u = x0.copy(), x0.copy(), np.zeros((n, 4))
    lam_hat = np.zeros((n, 12))
    m = round(cfg.T_s / h)
    out_err, out_u = [], []
    for k in range(steps):
        U = U_star + u
        lam_m = lam_hat @ P.T

        def f(state):
            x_, xh_, u_ = state
            dx = x_ @ model.A_mu.T + U @ model.B_c.T + sigma[k]
            dxh = -cfg.lambda_s * (xh_ - x_) + x_ @ model.A_mu.T + U @ model.B_c.T + lam_hat
            du = -cfg.omega * u_ - cfg.omega * lam_m
            return dx, dxh, du

        state = (x, xh, u)
        dt = h / fine
        for _ in range(fine):
            k1 = f(state)
            k2 = f(tuple(s + 0.5 * dt * d for s, d in zip(state, k1)))
            k3 = f(tuple(s + 0.5 * dt * d for s, d in zip(state, k2)))
            k4 = f(tuple(s + dt * d for s, d in zip(state, k3)))
            state = tuple(s + dt / 6 * (a + 2 * b + 2 * c + d) for s, a, b, c, d in zip(state, k1, k2, k3, k4))
        x, xh, u = state
        if (k + 1) % m == 0:
            lam_hat = cfg.gain() * (xh - x)
        out_err.append(xh - x)
        out_u.append(u.copy())
    return np.array(out_err), np.array(out_u), x


# omega != lambda_s as well: the defaults (both 5) hide an exponential taken from the other one
@pytest.mark.parametrize("T_s", [0.01, 0.03])
@pytest.mark.parametrize("omega, lambda_s", [(5.0, 5.0), (8.0, 3.0)])
def test_discretized_predictor_and_filter_match_fine_integration(model, rng, T_s, omega, lambda_s):
    cfg = L1Config(T_s=T_s, omega=omega, lambda_s=lambda_s)
    n, steps = 3, 60
    x0 = rng.normal(scale=0.1, size=(n, 12))
    U_star = rng.normal(scale=0.1, size=(n, 4))
    sigma = rng.normal(scale=0.5, size=(steps, n, 12))  # an arbitrary held uncertainty per step
    ref_err, ref_u, _ = _fine_reference(model, cfg, x0, sigma, U_star, steps)
    # The implementation, on a plant with no nominal_step of its own: exact zero-order-hold nominal model.
    l1 = L1DRAC(model, cfg, n, plant=None)
    l1.reset(x0)
    x = x0.copy()
    Phi = scipy.linalg.expm(model.A_mu * model.dt)
    G = np.linalg.solve(model.A_mu, Phi - np.eye(12))  # int_0^h e^{A s} ds
    for k in range(steps):
        U = U_star + l1.input()
        x = x @ Phi.T + U @ (G @ model.B_c).T + sigma[k] @ G.T  # the true system, exactly
        err = l1.update(x, U_star)
        np.testing.assert_allclose(err, ref_err[k], rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(l1.input(), ref_u[k], rtol=1e-7, atol=1e-10)


def test_defaults_are_the_papers():
    """{omega, T_s, lambda_s} = {5, 0.01, 5} (paper, Section IV) with the paper's adaptation gain
    lambda_s e^{lambda_s T_s} / (1 - e^{lambda_s T_s}) (DESIGN.md: default to the paper's, offer the exact one)."""
    cfg = L1Config()
    assert (cfg.omega, cfg.T_s, cfg.lambda_s, cfg.adaptation) == (5.0, 0.01, 5.0, "paper")
    e = math.exp(5.0 * 0.01)
    assert cfg.gain() == pytest.approx(5.0 * e / (1.0 - e), rel=1e-14)  # -107.6; the exact law's is -102.5
    assert L1Config(adaptation="exact").gain() == pytest.approx(5.0 / (1.0 - e), rel=1e-14)


def _zoh_system(model):
    """The true system over one control step, exactly, with the uncertainty sigma held over it."""
    Phi = scipy.linalg.expm(model.A_mu * model.dt)
    G = np.linalg.solve(model.A_mu, Phi - np.eye(12))  # int_0^h e^{A s} ds
    return lambda x, U, sigma: x @ Phi.T + U @ (G @ model.B_c).T + sigma @ G.T


# T_s = 3 dt as well: at T_s = dt an exponential or phi taken over dt instead of T_s is the same number
@pytest.mark.parametrize("T_s", [0.01, 0.03])
@pytest.mark.parametrize("law", ["paper", "exact"])
def test_steady_state_under_a_held_uncertainty_is_the_closed_form(model, rng, law, T_s):
    """Under a constant (not only matched) uncertainty sigma, U_L1 settles at -ss P sigma with ss the module's
    closed form: e^{-lambda T_s} (exact) or 1 / (2 - e^{-lambda T_s}) (paper), whatever T_s / dt. The predictor
    error does not depend on the plant's state, so this holds for any U*; 6 s is 30 filter time constants."""
    cfg = L1Config(T_s=T_s, adaptation=law)
    lam = cfg.lambda_s
    ss = steady_state_gain(cfg, model.dt)
    expected = math.exp(-lam * T_s) if law == "exact" else 1 / (2 - math.exp(-lam * T_s))
    assert ss == pytest.approx(expected, rel=1e-12)
    n = 2
    sigma = rng.normal(scale=0.3, size=(n, 12))
    U_star = rng.normal(scale=0.05, size=(n, 4))
    step = _zoh_system(model)
    l1 = L1DRAC(model, cfg, n, plant=None)
    x = rng.normal(scale=0.1, size=(n, 12))
    l1.reset(x)
    for _ in range(600):
        x = step(x, U_star + l1.input(), sigma)
        l1.update(x, U_star)
    np.testing.assert_allclose(l1.input(), -ss * sigma @ matched_projection(model.B_c).T, rtol=1e-9, atol=1e-12)


def test_a_masked_reset_restarts_those_rows_and_leaves_the_others(model, rng):
    """reset(x0, mask), the closed loop's restart of a parked rollout, puts that row in the state of a fresh
    L1-DRAC started at x0 (X_hat = x0, Lambda_hat = 0, U_L1 = 0; here at an adaptation instant, T_s = 3 dt,
    so that the fresh one's adaptation instants are the same), held adaptation and filter input included, and
    leaves the other rows as if nothing had happened."""
    cfg = L1Config(T_s=0.03)
    n, before, after = 3, 6, 8
    step = _zoh_system(model)
    sigma = rng.normal(scale=0.5, size=(before + after, n, 12))
    U_star = rng.normal(scale=0.1, size=(n, 4))
    x = rng.normal(scale=0.1, size=(n, 12))
    l1, untouched = L1DRAC(model, cfg, n, plant=None), L1DRAC(model, cfg, n, plant=None)
    l1.reset(x)
    untouched.reset(x)
    for k in range(before):
        x = step(x, U_star + l1.input(), sigma[k])
        l1.update(x, U_star)
        untouched.update(x, U_star)
    assert np.abs(l1.input()[0]).max() > 1e-3  # something to forget
    mask = np.array([True, False, False])
    x_restart = x.copy()
    x_restart[0] = rng.normal(scale=0.1, size=12)  # where the plant puts the parked rollout
    l1.reset(x_restart, mask)
    fresh = L1DRAC(model, cfg, 1, plant=None)
    fresh.reset(x_restart[:1])
    x, x_other = x_restart, x.copy()
    for k in range(before, before + after):
        np.testing.assert_allclose(l1.input()[:1], fresh.input(), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(l1.input()[1:], untouched.input()[1:], rtol=1e-12, atol=1e-15)
        x = step(x, U_star + l1.input(), sigma[k])
        x_other = step(x_other, U_star + untouched.input(), sigma[k])
        np.testing.assert_allclose(l1.update(x, U_star)[:1], fresh.update(x[:1], U_star[:1]), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(untouched.update(x_other, U_star)[1:], l1.x_tilde[1:], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(
    "kwargs, fragment",
    [({"omega": 0.0}, "omega"), ({"omega": math.inf}, "omega"), ({"omega": -5.0}, "omega"),
     ({"T_s": -0.01}, "T_s"), ({"T_s": 0.0}, "T_s"), ({"T_s": math.inf}, "T_s"), ({"T_s": math.nan}, "T_s"),
     ({"lambda_s": math.nan}, "lambda_s"), ({"lambda_s": 0.0}, "lambda_s"), ({"lambda_s": -5.0}, "lambda_s"),
     ({"lambda_s": math.inf}, "lambda_s"), ({"adaptation": "fast"}, "adaptation")],
)
def test_bad_parameters_rejected(kwargs, fragment):
    with pytest.raises(ConfigError, match=fragment) as e:
        L1Config(**kwargs)
    assert "L1Config" in str(e.value)  # the message names the config and the field


def test_T_s_must_be_a_multiple_of_dt(model):
    with pytest.raises(ConfigError, match="T_s.*multiple of the control step dt"):
        L1DRAC(model, L1Config(T_s=0.015), 2)


def test_B_c_without_full_column_rank_is_rejected():
    B = np.zeros((12, 4))
    B[5, 0] = B[9, 1] = B[10, 2] = 1.0  # rank 3
    with pytest.raises(ConfigError, match="full column rank"):
        matched_projection(B)


def test_projection_recovers_matched_components(model, rng):
    P = matched_projection(model.B_c)
    v = rng.normal(size=(5, 4))
    np.testing.assert_allclose((v @ model.B_c.T) @ P.T, v, atol=1e-10)
