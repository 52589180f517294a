"""The linear plants: eq. (2), (9), (8) by Euler-Maruyama, and the uncertainty models."""

import numpy as np
import pytest

from drsil_mj.model import UAVModel
from drsil_mj.plant.linear import LinearPlant
from drsil_mj.plant.noise import BrownianIncrements
from drsil_mj.plant.uav import UAVConfig
from drsil_mj.plant.uncertainty import SumOfSinusoids, Uncertainty, UncertaintyConfig


def _run(plant, x0, U, steps):
    plant.reset(x0)
    out = [plant.step(U)[-1].copy() for _ in range(steps)]
    plant.close()
    return np.stack(out, 1)


def test_true_plant_without_uncertainty_equals_nominal_deterministic(rng):
    model = UAVModel(UAVConfig(sigma_v=0.0, sigma_eta=0.0))
    n = 16
    x0 = rng.normal(size=(n, 12))
    U = rng.normal(size=(n, 4))
    nominal = _run(LinearPlant.nominal_deterministic(model, n), x0, U, 200)
    # The true system of eq. (8) with H_mu = 0 (zero amplitudes) and sigma = 0 is eq. (2), bit for bit.
    unc = UncertaintyConfig(amplitude_scale=0.0).sample(seed=3, n=n)
    true = _run(LinearPlant(model, n, unc, seed=3), x0, U, 200)
    np.testing.assert_array_equal(true, nominal)
    # And by direct recursion x+ = A x + B u.
    x = x0.copy()
    for k in range(200):
        x = model.A @ x.T
        x = x.T + U @ model.B.T
    np.testing.assert_allclose(nominal[:, -1], x, rtol=1e-12, atol=1e-12)


def test_euler_maruyama_one_step_covariance(model):
    n = 200_000
    plant = LinearPlant.nominal_stochastic(model, n, seed=11)
    plant.reset(np.zeros((n, 12)))
    x1 = plant.step(np.zeros((n, 4)))[-1]
    plant.close()
    cov = np.cov(x1.T)
    target = model.A_sigma @ model.A_sigma.T * model.dt
    var = np.diag(target)
    rows = var > 0
    # Sample variance: relative standard error sqrt(2 / n) = 0.32 %; allow 5 standard errors.
    np.testing.assert_allclose(np.diag(cov)[rows], var[rows], rtol=5 * np.sqrt(2 / n))
    # Off-diagonals: standard error sigma_i sigma_j / sqrt(n).
    sd = np.sqrt(var)
    off = np.abs(cov - np.diag(np.diag(cov)))
    assert (off <= 5 * np.outer(sd, sd) / np.sqrt(n) + 1e-15).all()
    np.testing.assert_allclose(x1[:, ~rows], 0.0)
    np.testing.assert_allclose(x1.mean(0), 0.0, atol=5 * sd.max() / np.sqrt(n))


def _ks_uniform(u: np.ndarray) -> float:
    """Kolmogorov-Smirnov distance between the samples u and the uniform law on [0, 1]."""
    u = np.sort(u.ravel())
    k = np.arange(1, u.size + 1) / u.size
    return float(max(np.abs(k - u).max(), np.abs(k - 1 / u.size - u).max()))


# The paper's amplitude ranges, and four distinct ones (the paper's pairs x = y and z = psi hide swapped channels)
@pytest.mark.parametrize("ranges", [UncertaintyConfig().amplitude_ranges,
                                    ((0.02, 0.025), (0.03, 0.035), (0.04, 0.05), (0.06, 0.07))])
def test_sum_of_sinusoids_law_and_per_rollout_streams(ranges):
    cfg = UncertaintyConfig(n_sinusoids=3, amplitude_ranges=ranges)
    h = SumOfSinusoids.sample(cfg, seed=5, n=40)
    assert h.amplitude.shape == (40, 4, 3)
    assert ((h.frequency >= 3.0) & (h.frequency <= 4.0)).all()
    for c, (lo, hi) in enumerate(cfg.amplitude_ranges):
        assert ((h.amplitude[:, c] >= lo) & (h.amplitude[:, c] <= hi)).all()
    assert ((h.phase >= 0) & (h.phase < 2 * np.pi)).all()
    # ... and uniform over them: Kolmogorov-Smirnov distance to U[0, 1] of 400 rollouts' draws (4800 per
    # law, 1200 per channel's amplitudes). 0.05 and 0.08 are ~3.5 and ~2.8 / sqrt(samples), i.e. p < 1e-5 for a
    # correct law; a constant frequency or phases squeezed into a corner give distances near 1.
    many = SumOfSinusoids.sample(cfg, seed=5, n=400)
    f_lo, f_hi = cfg.frequency_range
    assert _ks_uniform((many.frequency - f_lo) / (f_hi - f_lo)) < 0.05
    assert _ks_uniform(many.phase / (2 * np.pi)) < 0.05
    for c, (lo, hi) in enumerate(cfg.amplitude_ranges):
        assert _ks_uniform((many.amplitude[:, c] - lo) / (hi - lo)) < 0.08, c
    # ... and independent of each other: frequency, amplitude and phase of the same sinusoid are uncorrelated
    # (|r| < 0.15 is ~5 standard errors at 1200 pairs per channel; one shared uniform would give r = 1)
    for c, (lo, hi) in enumerate(cfg.amplitude_ranges):
        u = [(many.frequency[:, c] - f_lo) / (f_hi - f_lo), (many.amplitude[:, c] - lo) / (hi - lo),
             many.phase[:, c] / (2 * np.pi)]
        r = np.corrcoef([v.ravel() for v in u])
        assert np.abs(r[np.triu_indices(3, 1)]).max() < 0.15, (c, r)
    # Rollout i's realization does not depend on how many rollouts are drawn.
    h5 = SumOfSinusoids.sample(cfg, seed=5, n=5)
    np.testing.assert_array_equal(h5.amplitude, h.amplitude[:5])
    np.testing.assert_array_equal(h5.frequency, h.frequency[:5])
    assert not np.array_equal(SumOfSinusoids.sample(cfg, seed=6, n=5).phase, h5.phase)
    # Closed form.
    t = 1.234
    ref = (h.amplitude * np.sin(h.frequency * t + h.phase)).sum(-1)
    # A sum of terms of either sign: its rounding is relative to the terms' size, not to the sum's (which can
    # nearly cancel), so the tolerance is a few ulps of the sum of the amplitudes.
    np.testing.assert_allclose(h(None, t), ref, rtol=0, atol=1e-14 * np.abs(h.amplitude).sum(-1).max())


def test_the_case_study_defaults_are_the_papers():
    """Paper, Section IV: frequencies U[3, 4] rad/s, amplitudes U[0.02, 0.025] (x_d, y_d) and U[0.04, 0.05]
    (z_d, psi_d); DESIGN.md: 2 sinusoids per channel, both uncertainties on, amplitudes unscaled."""
    cfg = UncertaintyConfig()
    assert (cfg.epistemic, cfg.aleatoric, cfg.n_sinusoids, cfg.amplitude_scale) == (True, True, 2, 1.0)
    assert cfg.frequency_range == (3.0, 4.0)
    assert cfg.amplitude_ranges == ((0.02, 0.025), (0.02, 0.025), (0.04, 0.05), (0.04, 0.05))


def test_a_realization_is_the_documented_map_of_its_rollouts_uniforms():
    """Rollout i's (frequency, amplitude, phase) are, in that order, the (3, 4, S) uniforms of its own epistemic
    stream mapped onto their ranges (a swap keeps every law above but redraws every realization, so that the
    committed results would no longer be reproduced); amplitude_scale multiplies the amplitudes alone; and
    take(idx) is that subset of rollouts."""
    from drsil_mj.seeding import rollout_generators

    ranges = ((0.02, 0.025), (0.03, 0.035), (0.04, 0.05), (0.06, 0.07))
    cfg = UncertaintyConfig(n_sinusoids=3, frequency_range=(2.0, 5.0), amplitude_ranges=ranges)
    h = SumOfSinusoids.sample(cfg, seed=4, n=3, purpose="test", start=2)
    lo, hi = np.array(ranges).T[:, :, None]
    for i, g in enumerate(rollout_generators(4, 3, "epistemic", "test", start=2)):
        u = g.random((3, 4, 3))
        np.testing.assert_allclose(h.frequency[i], 2.0 + 3.0 * u[0], rtol=1e-15)
        np.testing.assert_allclose(h.amplitude[i], lo + (hi - lo) * u[1], rtol=1e-15)
        np.testing.assert_allclose(h.phase[i], 2 * np.pi * u[2], rtol=1e-15)
    scaled = SumOfSinusoids.sample(UncertaintyConfig(n_sinusoids=3, frequency_range=(2.0, 5.0), amplitude_ranges=ranges,
                                                     amplitude_scale=2.5), seed=4, n=3, purpose="test", start=2)
    np.testing.assert_allclose(scaled.amplitude, 2.5 * h.amplitude, rtol=1e-15)
    np.testing.assert_array_equal(scaled.frequency, h.frequency)
    np.testing.assert_array_equal(scaled.phase, h.phase)
    idx = np.array([2, 0, 2])
    for t in (0.0, 0.7, 3.1):
        np.testing.assert_array_equal(h.take(idx)(None, t), h(None, t)[idx])


def test_sinusoid_grid_matches_closed_form():
    h = SumOfSinusoids.sample(UncertaintyConfig(), seed=1, n=8)
    grid = h.on_grid(0.01, block=37)
    for k0 in (0, 37, 37 * 40):
        vals = grid.values(k0)
        for j in (0, 5, 36):
            np.testing.assert_allclose(vals[j], h(None, (k0 + j) * 0.01), rtol=0, atol=1e-15)


def test_fast_and_general_paths_agree(model, rng):
    """The blockwise fast path equals evaluating H_mu(x, t) and dW step by step."""
    n = 6
    real = UncertaintyConfig().sample(seed=2, n=n)
    x0 = rng.normal(scale=0.1, size=(n, 12))
    U = rng.normal(scale=0.1, size=(n, 4))
    fast = _run(LinearPlant(model, n, real, seed=4, block=30), x0, U, 95)
    general_unc = Uncertainty(H_mu=lambda x, t: real.H_mu(x, t), aleatoric=True)  # any callable
    general = _run(LinearPlant(model, n, general_unc, seed=4, block=30), x0, U, 95)
    np.testing.assert_allclose(fast, general, rtol=1e-10, atol=1e-13)
    serial = _run(LinearPlant(model, n, real, seed=4, block=30, background=False), x0, U, 95)
    np.testing.assert_array_equal(fast, serial)


def test_state_dependent_epistemic_and_diffusion_are_pluggable(model, rng):
    n = 4
    bias = np.array([0.1, -0.2, 0.05, 0.0])
    unc = Uncertainty(H_mu=lambda x, t: np.broadcast_to(bias, (x.shape[0], 4)) + 0.0 * x[:, :4], aleatoric=False)
    x0 = np.zeros((n, 12))
    U = np.zeros((n, 4))
    xs = _run(LinearPlant(model, n, unc), x0, U, 3000)
    # A constant H_mu is a constant reference offset: the state settles at x = S bias.
    np.testing.assert_allclose(xs[:, -1], np.tile(model.S @ bias, (n, 1)), atol=1e-6)
    # H_sigma enters as B_c H_sigma(x) dW.
    hs = np.zeros((n, 4, 6))
    hs[:, 0, 0] = 1.0
    unc2 = Uncertainty(H_mu=None, H_sigma=lambda x: hs, aleatoric=False)
    plant = LinearPlant(model, n, unc2, seed=9)
    plant.reset(x0)
    x1 = plant.step(U)[-1]
    dw = BrownianIncrements(9, n, 6, model.dt).next()
    np.testing.assert_allclose(x1, (model.B_c[:, 0:1] * dw[:, 0]).T, rtol=1e-12, atol=1e-16)


def test_state_and_time_dependent_uncertainty_follows_eq_8(model, rng):
    """H_mu(x, t) and H_sigma(x) that really depend on the state: the plant is eq. (8) step by step,
    x+ = A x + B (u + H_mu(x, t)) + (A_sigma + B_c H_sigma(x)) dW, written out here as a direct recursion."""
    n, steps = 5, 60
    G = rng.normal(scale=0.3, size=(4, 4))
    D = rng.normal(scale=1e-3, size=(4, 6))  # small: B_c amplifies the reference channels (~1e3)

    def H_mu(x, t):
        return x[:, [0, 1, 2, 8]] @ G.T + 0.05 * np.sin(3.0 * t)

    def H_sigma(x):
        return D[None] * (1.0 + 10.0 * x[:, 3:4, None])  # scales with the x-velocity

    x0 = rng.normal(scale=0.1, size=(n, 12))
    U = rng.normal(scale=0.1, size=(n, 4))

    def run(h_mu, h_sigma):
        return _run(LinearPlant(model, n, Uncertainty(H_mu=h_mu, H_sigma=h_sigma, aleatoric=True), seed=5),
                    x0, U, steps)

    xs = run(H_mu, H_sigma)
    noise = BrownianIncrements(5, n, 6, model.dt)
    x, ref = x0.copy(), []
    for k in range(steps):
        dW = noise.next()
        x = (x @ model.A.T + (U + H_mu(x, k * model.dt)) @ model.B.T + dW @ model.A_sigma.T
             + np.einsum("nmw,nw->nm", H_sigma(x), dW) @ model.B_c.T)
        ref.append(x)
    np.testing.assert_allclose(xs, np.stack(ref, 1), rtol=1e-10, atol=1e-14)
    # and each state dependence matters: evaluated at x = 0 instead, the path differs (measured: position
    # by 0.10 m without H_mu's, body rates by 7.0 rad/s without H_sigma's)
    assert np.abs(xs - run(lambda x, t: H_mu(0 * x, t), H_sigma))[..., :3].max() > 0.01
    assert np.abs(xs - run(H_mu, lambda x: H_sigma(0 * x))).max() > 0.5


def test_an_extra_drift_enters_as_dt_times_f(model, rng):
    """Uncertainty.drift f(x, t) (e.g. an unmatched disturbance) is integrated like the rest of eq. (8), by Euler:
    x+ = A x + B u + dt f(x, t), written out here as a direct recursion, with an f that depends on state and time."""
    n, steps = 3, 40
    K = rng.normal(scale=0.5, size=(12, 12))

    def f(x, t):
        return x @ K.T * np.cos(2.0 * t) + 0.2

    x0 = rng.normal(scale=0.1, size=(n, 12))
    U = rng.normal(scale=0.1, size=(n, 4))
    xs = _run(LinearPlant(model, n, Uncertainty(drift=f, aleatoric=False)), x0, U, steps)
    x, ref = x0.copy(), []
    for k in range(steps):
        x = x @ model.A.T + U @ model.B.T + model.dt * f(x, k * model.dt)
        ref.append(x)
    np.testing.assert_allclose(xs, np.stack(ref, 1), rtol=1e-10, atol=1e-14)


def test_brownian_increments_blocks_equal_steps():
    a = BrownianIncrements(seed=3, n=5, n_w=6, dt=0.01, chunk=10)
    b = BrownianIncrements(seed=3, n=5, n_w=6, dt=0.01, chunk=10)
    blocks = np.concatenate([a.block(), a.block()])
    steps = np.stack([b.next() for _ in range(20)])
    np.testing.assert_array_equal(blocks, steps)
    # sqrt(dt) = 0.1; the sample std of 600 draws has a relative standard error 1/sqrt(1200) = 2.9 %: 5 of them
    assert np.std(blocks) == pytest.approx(0.1, rel=0.15)


def test_advance_equals_stepping_bit_for_bit(model, rng):
    """A planner period in one advance() call is the same numbers as that many step() calls, on every path."""
    n, U = 5, rng.normal(scale=0.1, size=(5, 4))
    x0 = rng.normal(scale=0.1, size=(n, 12))
    real = UncertaintyConfig().sample(seed=7, n=n)
    for unc in (None, real, Uncertainty(H_mu=lambda x, t: real.H_mu(x, t), aleatoric=True)):
        a, b = LinearPlant(model, n, unc, seed=1, block=7), LinearPlant(model, n, unc, seed=1, block=7)
        a.reset(x0)
        b.reset(x0)
        whole = np.concatenate([a.advance(U, 10), a.advance(U, 13)])  # crossing blocks of 7 steps
        steps = np.concatenate([b.step(U) for _ in range(23)])
        a.close()
        b.close()
        np.testing.assert_array_equal(whole, steps)
        assert a.t == b.t == pytest.approx(23 * model.dt)


def test_bad_input_is_refused_as_on_the_rigid_body():
    """The linear plant checks what the MuJoCo plant checks (n=0 was accepted, 2.7 truncated, a NaN x0 taken,
    a step before reset ran from zeros, and a U of shape (4,) was broadcast to every rollout)."""
    from drsil_mj.config import ConfigError

    model = UAVModel()
    for n in (0, 2.7, -1, True):
        with pytest.raises(ConfigError, match="LinearPlant.n must be an integer >= 1"):
            LinearPlant(model, n)
    plant = LinearPlant(model, 2)
    with pytest.raises(RuntimeError, match="reset"):
        plant.step(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="x0 must be finite"):
        plant.reset(np.full((2, 12), np.nan))
    plant.reset(np.zeros((2, 12)))
    for U in (np.zeros(4), np.zeros((1, 4)), np.zeros((2, 3))):
        with pytest.raises(ValueError, match=r"U must have shape \(2, 4\)"):
            plant.step(U)
    assert plant.step(np.zeros((2, 4))).shape == (1, 2, 12)


def test_the_clock_is_k_dt_without_accumulated_rounding(model):
    """t_k = k dt exactly (not dt added k times, which is off by 1.3e-15 after 200 steps of 0.01): the plant's t,
    and the t at which the general path evaluates H_mu(x, t), on both paths."""
    seen = []
    unc = Uncertainty(H_mu=lambda x, t: seen.append(t) or np.zeros((x.shape[0], 4)), aleatoric=False)
    for plant in (LinearPlant(model, 2), LinearPlant(model, 2, unc)):
        plant.reset(np.zeros((2, 12)))
        for k in range(1, 201):
            plant.step(np.zeros((2, 4)))
            assert plant.t == k * model.dt, k
        plant.close()
    assert seen == [k * model.dt for k in range(200)]


def test_quarantine_restarts_the_masked_rollouts_and_leaves_returned_states_alone(model, rng):
    """quarantine(mask, x0) puts the masked rows at x0 and the next step starts from there (eq. 2: A x + B u); the
    states a step returned before, and the state quarantine returned, are not rewritten later, on both paths."""
    n, mask = 3, np.array([True, False, True])
    x0, park = rng.normal(scale=0.1, size=(2, n, 12))
    U = rng.normal(scale=0.1, size=(n, 4))
    general = Uncertainty(H_mu=lambda x, t: 0.0 * x[:, :4], aleatoric=False)  # a callable: the general path
    for unc in (None, general):
        plant = LinearPlant(model, n, unc)
        plant.reset(x0)
        x1 = plant.step(U)[-1]
        x1_kept = x1.copy()
        q = plant.quarantine(mask, park)
        np.testing.assert_array_equal(q, np.where(mask[:, None], park, x1_kept))
        q_kept = q.copy()
        x2 = plant.step(U)[-1]
        plant.close()
        np.testing.assert_array_equal(x1, x1_kept)
        np.testing.assert_array_equal(q, q_kept)
        np.testing.assert_allclose(x2, q_kept @ model.A.T + U @ model.B.T, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("background", [True, False])
def test_a_plant_reset_again_replays_its_first_run_bit_for_bit(model, rng, background):
    """reset() starts the H_mu and dW streams over, whatever block the previous run stopped in (here block 0 of
    7-step blocks, after 5 steps): the run after it is a fresh plant's, across block switches."""
    n = 4
    real = UncertaintyConfig().sample(seed=2, n=n)
    x0 = rng.normal(scale=0.1, size=(n, 12))
    U = rng.normal(scale=0.1, size=(n, 4))
    fresh = LinearPlant(model, n, real, seed=4, block=7, background=background)
    fresh.reset(x0)
    ref = fresh.advance(U, 20)
    fresh.close()
    plant = LinearPlant(model, n, real, seed=4, block=7, background=background)
    for steps in (5, 20, 20):
        plant.reset(x0)
        np.testing.assert_array_equal(plant.advance(U, steps), ref[:steps])
    plant.close()


def test_a_closed_plant_steps_again_only_after_a_reset(model):
    """close() stops the background thread, whose prefetched block (or not) would decide the next block's noise
    (it ran one chunk further on when the prefetch had finished): a step after close() is refused until reset()."""
    real = UncertaintyConfig().sample(seed=2, n=4)
    plant = LinearPlant(model, 4, real, seed=4, block=7)
    plant.reset(np.zeros((4, 12)))
    plant.advance(np.zeros((4, 4)), 5)
    plant.close()
    for call in (lambda: plant.step(np.zeros((4, 4))), lambda: plant.advance(np.zeros((4, 4)), 3)):
        with pytest.raises(RuntimeError, match=r"call reset\(x0\) before step\(\)"):
            call()
    plant.reset(np.zeros((4, 12)))
    assert plant.advance(np.zeros((4, 4)), 3).shape == (3, 4, 12)
    plant.close()


def test_an_interrupted_reset_leaves_no_thread_and_no_plant_to_step(model, monkeypatch):
    """Block 0's increments are drawn on the caller's thread while the background thread computes its H_mu: a
    Ctrl-C during that draw stops the thread, and the plant refuses to step on the half-drawn block (it stepped on
    zeros, or on the previous run's numbers) until a reset succeeds."""
    import threading

    real = UncertaintyConfig().sample(seed=2, n=4)
    plant = LinearPlant(model, 4, real, seed=4, block=7)
    draw = BrownianIncrements.block

    def interrupted(self, out=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(BrownianIncrements, "block", interrupted)
    with pytest.raises(KeyboardInterrupt):
        plant.reset(np.zeros((4, 12)))
    assert not [t for t in threading.enumerate() if t.name.startswith("linear-plant")]
    with pytest.raises(RuntimeError, match=r"call reset\(x0\) before step\(\)"):
        plant.advance(np.zeros((4, 4)), 3)
    monkeypatch.setattr(BrownianIncrements, "block", draw)
    plant.reset(np.zeros((4, 12)))
    fresh = LinearPlant(model, 4, real, seed=4, block=7)
    fresh.reset(np.zeros((4, 12)))
    np.testing.assert_array_equal(plant.advance(np.zeros((4, 4)), 9), fresh.advance(np.zeros((4, 4)), 9))
    plant.close()
    fresh.close()
