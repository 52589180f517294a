"""The learned planner: an MLP policy pi(s) -> Delta d (paper, Section IV; DESIGN.md, "Learning").

    pi(s) = W_3 g(W_2 g(W_1 (s - mu) / sigma + b_1) + b_2) + b_3

with s = (x, d) in R^16, output a = Delta d in R^4, g the activation (GELU and
2 hidden layers of 32 by default, as in the paper). (mu, sigma) is the optional
input normalization from the demonstrations' statistics: the per-component mean
and standard deviation of the expert planner states, kept as buffers so they are
part of the policy's ``state_dict`` and travel with its checkpoint. A component
whose standard deviation is at most ``PolicyConfig.std_floor`` does not vary in
the data (the altitude, yaw and their references in the case study): its scale
is unknown from the data, so it is centred but left in physical units (sigma = 1).

The weights are initialized from an explicit ``torch.Generator`` (the run's seed,
:func:`drsil_mj.seeding.torch_generator`) with PyTorch's default law for linear
layers, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases; by default the
output layer is then set to zero (``zero_output``), so training starts from the
policy that holds its reference, with a zero Jacobian. With the paper's 1000
iterations at lr 1e-3 this lowered TaSIL's mean imitation gap from 9.4 to 1.2 cm
over three seeds (README, "Learning"; ``benchmarks/sweep_imitation.py``).

dtype: float32 by default. The network is tiny and training is dominated by the
per-sample Jacobians of TaSIL; on the 2-core development machine a TaSIL (p = 1)
iteration on the 1500 samples took 7.4 ms in float32 against 15.8 ms in float64
(one torch thread, ``benchmarks/bench_training.py --dtype ...``). float64 is
available for derivative checks.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np
import torch

from ..config import Config, ConfigError, check_bool, check_choice, check_int, check_nonnegative

__all__ = ["ACTIVATIONS", "DTYPES", "PolicyConfig", "MLPPolicy", "input_statistics"]

ACTIVATIONS = {"gelu": torch.nn.GELU, "tanh": torch.nn.Tanh, "silu": torch.nn.SiLU, "elu": torch.nn.ELU,
               "relu": torch.nn.ReLU}
"""Activation name -> module class (``relu`` has a zero second derivative: no use for p = 2)."""
DTYPES = {"float32": torch.float32, "float64": torch.float64}

STATE_DIM = 16
ACTION_DIM = 4


@dataclasses.dataclass(frozen=True)
class PolicyConfig(Config):
    """Architecture of the MLP policy."""

    hidden: tuple[int, ...] = (32, 32)
    """Widths of the hidden layers (each >= 1; at least one layer); paper: 2 x 32."""
    activation: str = "gelu"
    """Hidden activation, one of gelu, tanh, silu, elu, relu; paper: gelu."""
    normalize: bool = True
    """Normalize the input by the demonstrations' per-component mean and standard deviation."""
    std_floor: float = 1e-6
    """A component whose standard deviation is <= this (>= 0) is only centred, not scaled."""
    dtype: str = "float32"
    """Parameter dtype, float32 or float64."""
    zero_output: bool = True
    """Initialize the output layer's weights and bias at zero: the initial policy holds its reference."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        if not isinstance(self.hidden, tuple) or len(self.hidden) == 0:
            raise ConfigError(f"{o}.hidden must be a non-empty list of layer widths, got {self.hidden!r}")
        for i, w in enumerate(self.hidden):
            check_int(o, f"hidden[{i}]", w)
        check_choice(o, "activation", self.activation, ACTIVATIONS)
        check_bool(o, "normalize", self.normalize)
        check_nonnegative(o, "std_floor", self.std_floor)
        check_choice(o, "dtype", self.dtype, DTYPES)
        check_bool(o, "zero_output", self.zero_output)

    @property
    def torch_dtype(self) -> torch.dtype:
        return DTYPES[self.dtype]


def input_statistics(s: np.ndarray, std_floor: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) per component of planner states ``s`` (..., 16); std = 1 where std <= ``std_floor``."""
    s = np.asarray(s, dtype=np.float64)
    if s.shape[-1] != STATE_DIM or s.size == 0:
        raise ValueError(f"planner states must have shape (..., {STATE_DIM}) and be non-empty, got {s.shape}")
    flat = s.reshape(-1, STATE_DIM)
    mean = flat.mean(0)
    std = flat.std(0)
    std = np.where(std > std_floor, std, 1.0)
    return mean, std


class MLPPolicy(torch.nn.Module):
    """pi(s): (..., 16) -> (..., 4), with the input normalization as buffers."""

    rowwise = True
    """Each row's action depends on that row alone (the closed loop may run groups of rows concurrently)."""

    def __init__(self, config: PolicyConfig | None = None, *, input_mean: Optional[np.ndarray] = None,
                 input_std: Optional[np.ndarray] = None, generator: Optional[torch.Generator] = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else PolicyConfig()
        if not isinstance(cfg, PolicyConfig):
            raise TypeError(f"config must be a PolicyConfig, got {type(cfg).__name__}")
        dtype = cfg.torch_dtype
        mean = np.zeros(STATE_DIM) if input_mean is None or not cfg.normalize else np.asarray(input_mean, float)
        std = np.ones(STATE_DIM) if input_std is None or not cfg.normalize else np.asarray(input_std, float)
        if mean.shape != (STATE_DIM,) or std.shape != (STATE_DIM,):
            raise ValueError(f"input_mean and input_std must have shape ({STATE_DIM},), got {mean.shape}, {std.shape}")
        if not (np.isfinite(mean).all() and np.isfinite(std).all() and (std > 0).all()):
            raise ValueError("input_mean must be finite and input_std finite and > 0")
        self.register_buffer("input_mean", torch.tensor(mean, dtype=dtype))
        self.register_buffer("input_std", torch.tensor(std, dtype=dtype))
        widths = (STATE_DIM, *cfg.hidden, ACTION_DIM)
        layers: list[torch.nn.Module] = []
        for i, (fan_in, fan_out) in enumerate(zip(widths[:-1], widths[1:])):
            layers.append(torch.nn.Linear(fan_in, fan_out, dtype=dtype))
            if i < len(widths) - 2:
                layers.append(ACTIVATIONS[cfg.activation]())
        self.net = torch.nn.Sequential(*layers)
        self.reset_parameters(generator)

    def reset_parameters(self, generator: Optional[torch.Generator] = None) -> None:
        """U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for every weight and bias, drawn from ``generator``.

        With ``config.zero_output`` the output layer is then set to zero.
        """
        linear = [layer for layer in self.net if isinstance(layer, torch.nn.Linear)]
        with torch.no_grad():
            for layer in linear:
                bound = 1.0 / float(np.sqrt(layer.in_features))
                layer.weight.uniform_(-bound, bound, generator=generator)
                layer.bias.uniform_(-bound, bound, generator=generator)
            if self.config.zero_output:
                linear[-1].weight.zero_()
                linear[-1].bias.zero_()

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.net((s - self.input_mean) / self.input_std)

    @classmethod
    def from_demonstrations(cls, config: PolicyConfig | None, s: np.ndarray,
                            generator: Optional[torch.Generator] = None) -> "MLPPolicy":
        """A freshly initialized policy whose normalization comes from the planner states ``s``."""
        config = config if config is not None else PolicyConfig()
        mean, std = input_statistics(s, config.std_floor)
        return cls(config, input_mean=mean, input_std=std, generator=generator)
