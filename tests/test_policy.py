"""The MLP policy: architecture, input normalization saved with it, seeded initialization."""

import numpy as np
import pytest
import torch

from drsil_mj.config import ConfigError
from drsil_mj.demos import DemoConfig, generate_demonstrations
from drsil_mj.planner.base import TorchPlanner
from drsil_mj.planner.policy import MLPPolicy, PolicyConfig, input_statistics
from drsil_mj.seeding import torch_generator


@pytest.fixture(scope="module")
def demos():
    return generate_demonstrations(DemoConfig(n_rollouts=3, steps=40))


def test_default_architecture_is_the_papers(demos):
    pi = MLPPolicy.from_demonstrations(None, demos.s, torch_generator(0))
    layers = list(pi.net)
    assert [type(m).__name__ for m in layers] == ["Linear", "GELU", "Linear", "GELU", "Linear"]
    assert [(m.in_features, m.out_features) for m in layers[::2]] == [(16, 32), (32, 32), (32, 4)]
    assert pi(torch.zeros(7, 16)).shape == (7, 4)
    assert pi(torch.zeros(2, 5, 16)).shape == (2, 5, 4)
    assert all(p.dtype == torch.float32 for p in pi.parameters())


def test_the_network_sees_standardized_inputs(demos):
    """pi(s) = net((s - mean) / std): two policies drawn from the same generator, one from the demonstrations and
    one from an affine image of them (per component scale and shift), agree on corresponding states."""
    cfg = PolicyConfig(dtype="float64", zero_output=False)
    scale, shift = np.linspace(0.5, 20.0, 16), np.linspace(-3.0, 3.0, 16)
    pi = MLPPolicy.from_demonstrations(cfg, demos.s, torch_generator(0))
    pi_image = MLPPolicy.from_demonstrations(cfg, demos.s * scale + shift, torch_generator(0))
    s = torch.as_tensor(demos.s[:, :10].reshape(-1, 16))
    with torch.no_grad():
        out, out_image = pi(s), pi_image(s * torch.as_tensor(scale) + torch.as_tensor(shift))
    assert float(out.abs().max()) > 0.1  # a non-trivial output
    torch.testing.assert_close(out_image, out, rtol=1e-10, atol=1e-12)


def test_normalization_from_demonstrations_is_a_saved_buffer(demos):
    pi = MLPPolicy.from_demonstrations(None, demos.s, torch_generator(0))
    flat = demos.s.reshape(-1, 16)
    mean, std = flat.mean(0), flat.std(0)
    np.testing.assert_allclose(pi.input_mean.numpy(), mean, rtol=1e-6, atol=1e-7)
    varying = std > 1e-6
    # altitude, vertical velocity, yaw, yaw rate and their references do not vary: centred, not scaled
    assert set(np.flatnonzero(~varying)) >= {2, 5, 8, 11, 14, 15}
    np.testing.assert_allclose(pi.input_std.numpy()[varying], std[varying], rtol=1e-6)
    np.testing.assert_array_equal(pi.input_std.numpy()[~varying], 1.0)
    state = pi.state_dict()
    assert "input_mean" in state and "input_std" in state
    # a fresh policy loaded from the state_dict (default buffers 0 / 1) reproduces the outputs
    other = MLPPolicy(PolicyConfig())
    other.load_state_dict(state)
    s = torch.as_tensor(demos.s[:, :5], dtype=torch.float32)
    torch.testing.assert_close(other(s), pi(s), rtol=0, atol=0)


def test_without_normalization_buffers_are_identity(demos):
    pi = MLPPolicy.from_demonstrations(PolicyConfig(normalize=False), demos.s, torch_generator(0))
    np.testing.assert_array_equal(pi.input_mean.numpy(), 0.0)
    np.testing.assert_array_equal(pi.input_std.numpy(), 1.0)


def test_seeded_initialization_and_zero_output_layer(demos):
    cfg = PolicyConfig(zero_output=False)
    a = MLPPolicy.from_demonstrations(cfg, demos.s, torch_generator(3))
    b = MLPPolicy.from_demonstrations(cfg, demos.s, torch_generator(3))
    c = MLPPolicy.from_demonstrations(cfg, demos.s, torch_generator(4))
    for pa, pb, pc in zip(a.parameters(), b.parameters(), c.parameters()):
        assert torch.equal(pa, pb) and not torch.equal(pa, pc)
    bound = 1 / np.sqrt(16)
    assert a.net[0].weight.abs().max() <= bound
    z = MLPPolicy.from_demonstrations(PolicyConfig(), demos.s, torch_generator(3))
    assert torch.count_nonzero(z.net[-1].weight) == 0 and torch.count_nonzero(z.net[-1].bias) == 0
    torch.testing.assert_close(z.net[0].weight, a.net[0].weight)  # same draws for the hidden layers
    assert np.abs(TorchPlanner(z).act(demos.s[0])).max() == 0.0  # holds its reference


def test_float64_policy_through_the_numpy_boundary(demos):
    pi = MLPPolicy.from_demonstrations(PolicyConfig(dtype="float64", zero_output=False), demos.s, torch_generator(1))
    out = TorchPlanner(pi).act(demos.s[0])
    assert out.dtype == np.float64 and out.shape == (40, 4)
    np.testing.assert_array_equal(out, pi(torch.from_numpy(demos.s[0])).detach().numpy())


@pytest.mark.parametrize("kw, field", [
    (dict(hidden=()), "hidden"), (dict(hidden=(32, 0)), "hidden[1]"), (dict(activation="swish"), "activation"),
    (dict(dtype="float16"), "dtype"), (dict(std_floor=-1.0), "std_floor"), (dict(normalize=1), "normalize"),
])
def test_bad_policy_config(kw, field):
    with pytest.raises(ConfigError, match=f"PolicyConfig.{field.split('[')[0]}"):
        PolicyConfig(**kw)


def test_a_component_that_does_not_vary_is_centred_not_scaled():
    """std = 1 where the demonstrations' std is at most std_floor (dividing by it would blow up a 1e-9 spread
    to order one); a component just above the floor is scaled by its own std."""
    rng = np.random.default_rng(0)
    s = rng.normal(size=(200, 16))
    s[:, 2] = 1.0 + 1e-9 * rng.normal(size=200)
    s[:, 3] *= 2e-6
    mean, std = input_statistics(s, std_floor=1e-6)
    assert 0 < s[:, 2].std() <= 1e-6 and std[2] == 1.0
    assert std[3] > 1e-6 and std[3] == pytest.approx(s[:, 3].std(), rel=1e-9)
    np.testing.assert_allclose(mean, s.mean(0), rtol=1e-12, atol=1e-15)
    assert input_statistics(s, std_floor=0.0)[1][2] == pytest.approx(s[:, 2].std(), rel=1e-9)


def test_statistics_need_planner_states():
    with pytest.raises(ValueError, match=r"\(\.\.\., 16\)"):
        input_statistics(np.zeros((3, 12)))


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan])
def test_a_normalization_scale_must_be_positive_and_finite(bad):
    """A zero or negative input_std would divide by zero or flip an input's sign."""
    std = np.ones(16)
    std[5] = bad
    with pytest.raises(ValueError, match="input_std finite and > 0"):
        MLPPolicy(input_mean=np.zeros(16), input_std=std)


def test_torch_planner_declares_rowwise_only_when_the_module_does_and_takes_a_buffer_s_dtype():
    """A module without ``rowwise`` is seen whole (it may mix rows); one with only buffers gets its input in
    their dtype (a float32 buffer, not float64)."""

    class Mix(torch.nn.Module):  # couples rows: each action is the batch mean
        def __init__(self):
            super().__init__()
            self.register_buffer("scale", torch.ones(4, dtype=torch.float32))
            self.seen = None

        def forward(self, s):
            self.seen = s.dtype
            return s[:, :4].mean(0, keepdim=True).expand(len(s), 4) * self.scale

    planner = TorchPlanner(Mix())
    assert planner.rowwise is False
    planner.act(np.zeros((3, 16)))
    assert planner.module.seen == torch.float32
    rowwise = Mix()
    rowwise.rowwise = True
    assert TorchPlanner(rowwise).rowwise is True


def test_a_zero_std_floor_still_leaves_a_constant_component_unscaled():
    """std_floor >= 0, so 0 is allowed: every component that varies at all is scaled, but one that does not vary
    (std exactly 0, like the altitude) gets sigma = 1 ("std = 1 where std <= std_floor"), not a division by 0."""
    rng = np.random.default_rng(1)
    s = rng.normal(size=(50, 16))
    s[:, 2] = 1.0
    mean, std = input_statistics(s, std_floor=0.0)
    assert std[2] == 1.0 and mean[2] == 1.0
    pi = MLPPolicy.from_demonstrations(PolicyConfig(std_floor=0.0), s, torch_generator(0))
    assert pi.input_std[2].item() == 1.0
    assert torch.isfinite(pi(torch.as_tensor(s, dtype=torch.float32))).all()


def test_initial_weights_follow_the_fan_in_law():
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)) per layer (PyTorch's default law): every draw within the bound and the
    largest of each layer's 128 to 1024 weights within 5 % of it (for a correct law that fails with probability
    0.95^128 ~ 1e-3 per layer, and the seed is fixed); a bound from the fan-out (1/sqrt(32) for the first layer
    instead of 1/4, 1/2 for the output bias instead of 1/sqrt(32)) fails one of the two sides."""
    pi = MLPPolicy(PolicyConfig(zero_output=False), generator=torch_generator(0))
    for layer in (m for m in pi.net if isinstance(m, torch.nn.Linear)):
        bound = 1 / np.sqrt(layer.in_features)
        w = layer.weight.detach().abs().max().item()
        assert 0.95 * bound < w <= bound, (layer, w, bound)
        assert layer.bias.detach().abs().max().item() <= bound
        # symmetric about 0: the most negative weight is also near -bound (fails with probability 0.95^128 per layer)
        assert -bound <= layer.weight.detach().min().item() < -0.9 * bound, layer
    # the 68 biases in units of their bounds: both tails reached (each missed with probability 0.9^68 ~ 1e-3)
    biases = torch.cat([m.bias.detach() * np.sqrt(m.in_features) for m in pi.net if isinstance(m, torch.nn.Linear)])
    assert biases.numel() == 68 and biases.min() < -0.8 and biases.max() > 0.8


def test_torch_planner_gives_float64_actions_and_a_module_without_tensors_gets_float64_states(demos):
    """The closed loop is float64: a float32 policy's actions come back as float64 arrays (equal to its own float32
    output), and a module with neither parameters nor buffers is fed the states in float64, not rounded to
    float32."""
    pi = MLPPolicy.from_demonstrations(PolicyConfig(zero_output=False), demos.s, torch_generator(2))
    out = TorchPlanner(pi).act(demos.s[0])
    assert pi.net[0].weight.dtype == torch.float32 and out.dtype == np.float64
    with torch.no_grad():
        np.testing.assert_array_equal(out, pi(torch.as_tensor(demos.s[0], dtype=torch.float32)).double().numpy())

    class Slice(torch.nn.Module):  # no parameters, no buffers
        def forward(self, s):
            return s[:, 12:16]

    s = demos.s[0] + 1e-9  # not representable in float32 at these magnitudes
    np.testing.assert_array_equal(TorchPlanner(Slice()).act(s), s[:, 12:16])
