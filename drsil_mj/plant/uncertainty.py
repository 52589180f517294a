"""Epistemic and aleatoric uncertainty of the true system (paper, eq. 1 and Section IV).

True system (eq. 1):  dX = [A_mu X + B_c (U + H_mu(X, t))] dt + [A_sigma + B_c H_sigma(X)] dW.

* Epistemic H_mu: enters through the reference channels, i.e. as the force/moment
  L H_mu through the input channels. The case study's H_mu is a sum of sinusoids
  in time per channel (x_d, y_d, z_d, psi_d): frequencies U[3, 4] rad/s, amplitudes
  U[0.02, 0.025] (x, y) and U[0.04, 0.05] (z, psi), phases U[0, 2 pi); the number
  of sinusoids per channel is a parameter (default 2). Any callable
  ``H_mu(x (N, 12), t) -> (N, 4)`` can be plugged in instead.
* Aleatoric: A_sigma dW with sigma_v, sigma_eta on the velocity and body-rate rows
  (A_sigma belongs to the nominal model, :class:`~drsil_mj.model.UAVModel`);
  H_sigma, a callable ``H_sigma(x (N, 12)) -> (N, 4, 6)``, is zero in the case study.

One realization per rollout, drawn from that rollout's own stream, so the linear
and the MuJoCo plant see exactly the same disturbance for the same seed.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import numpy as np

from ..config import Config, ConfigError, check_bool, check_int, check_nonnegative, check_sequence
from ..seeding import rollout_uniforms

__all__ = ["UncertaintyConfig", "Uncertainty", "SumOfSinusoids", "SinusoidGrid", "EpistemicFn", "DiffusionFn",
           "check_realization"]

EpistemicFn = Callable[[np.ndarray, float], np.ndarray]
DiffusionFn = Callable[[np.ndarray], np.ndarray]


def _check_interval(owner: str, field: str, value: tuple, *, positive: bool = True) -> tuple[float, float]:
    if len(check_sequence(owner, field, value, "(low, high)")) != 2:
        raise ConfigError(f"{owner}.{field} must be (low, high), got {value!r}")
    lo = check_nonnegative(owner, f"{field}[0]", value[0])
    hi = check_nonnegative(owner, f"{field}[1]", value[1])
    if lo > hi:
        raise ConfigError(f"{owner}.{field} must have low <= high, got {value!r}")
    return lo, hi


@dataclasses.dataclass(frozen=True)
class UncertaintyConfig(Config):
    """Which uncertainties act on the true system, and the law of the epistemic one."""

    epistemic: bool = True
    """Apply the sum-of-sinusoids H_mu (paper, Section IV)."""
    aleatoric: bool = True
    """Apply the Brownian motion A_sigma dW (with the model's sigma_v, sigma_eta)."""
    n_sinusoids: int = 2
    """Sinusoids per reference channel (>= 1)."""
    frequency_range: tuple[float, float] = (3.0, 4.0)
    """Uniform law of each sinusoid's angular frequency in rad/s (0 <= low <= high)."""
    amplitude_ranges: tuple[tuple[float, float], ...] = ((0.02, 0.025), (0.02, 0.025), (0.04, 0.05), (0.04, 0.05))
    """Uniform law of the amplitudes per channel (x_d, y_d, z_d, psi_d): four (low, high) pairs."""
    amplitude_scale: float = 1.0
    """Factor on every amplitude (>= 0), for the uncertainty sweep."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        for name in ("epistemic", "aleatoric"):
            check_bool(o, name, getattr(self, name))
        check_int(o, "n_sinusoids", self.n_sinusoids)
        object.__setattr__(self, "frequency_range", _check_interval(o, "frequency_range", self.frequency_range))
        if len(check_sequence(o, "amplitude_ranges", self.amplitude_ranges, "of 4 (low, high) pairs")) != 4:
            raise ConfigError(f"{o}.amplitude_ranges must hold 4 (low, high) pairs, got {len(self.amplitude_ranges)}")
        object.__setattr__(
            self,
            "amplitude_ranges",
            tuple(_check_interval(o, f"amplitude_ranges[{j}]", r) for j, r in enumerate(self.amplitude_ranges)),
        )
        check_nonnegative(o, "amplitude_scale", self.amplitude_scale)

    @classmethod
    def none(cls) -> "UncertaintyConfig":
        """No epistemic and no aleatoric uncertainty: the nominal deterministic system (eq. 2)."""
        return cls(epistemic=False, aleatoric=False)

    @classmethod
    def aleatoric_only(cls) -> "UncertaintyConfig":
        """Noise only: the nominal stochastic system (eq. 9)."""
        return cls(epistemic=False, aleatoric=True)

    def sample(self, seed: int, n: int, purpose: str = "evaluate", *, start: int = 0) -> "Uncertainty":
        """Draw rollouts start..start+n-1's realization (each from its own stream)."""
        h_mu = SumOfSinusoids.sample(self, seed, n, purpose, start=start) if self.epistemic else None
        return Uncertainty(H_mu=h_mu, H_sigma=None, aleatoric=self.aleatoric)


@dataclasses.dataclass(frozen=True)
class SumOfSinusoids:
    """H_mu(x, t)_c = sum_i a_ci sin(w_ci t + phi_ci), one set of (a, w, phi) per rollout.

    Depends on time only; ``x`` is accepted to fit the H_mu(x, t) signature.
    """

    amplitude: np.ndarray
    """(N, 4, S) amplitudes."""
    frequency: np.ndarray
    """(N, 4, S) angular frequencies in rad/s."""
    phase: np.ndarray
    """(N, 4, S) phases in rad."""

    @classmethod
    def sample(cls, cfg: UncertaintyConfig, seed: int, n: int, purpose: str = "evaluate", *,
               start: int = 0) -> "SumOfSinusoids":
        S = cfg.n_sinusoids
        # each rollout's first 12 S uniforms of its own stream: (frequency, amplitude, phase), each (4, S)
        u = rollout_uniforms(seed, n, "epistemic", purpose, 3 * 4 * S, start=start).reshape(n, 3, 4, S)
        f_lo, f_hi = cfg.frequency_range
        lo = np.array([r[0] for r in cfg.amplitude_ranges])[:, None]
        hi = np.array([r[1] for r in cfg.amplitude_ranges])[:, None]
        freq = f_lo + (f_hi - f_lo) * u[:, 0]
        amp = (lo + (hi - lo) * u[:, 1]) * cfg.amplitude_scale
        phase = 2.0 * np.pi * u[:, 2]
        return cls(amp, freq, phase)

    @property
    def n(self) -> int:
        return self.amplitude.shape[0]

    def __call__(self, x: Optional[np.ndarray], t: float) -> np.ndarray:
        return np.einsum("ncs,ncs->nc", self.amplitude, np.sin(self.frequency * t + self.phase))

    def on_grid(self, h: float, block: int = 100) -> "SinusoidGrid":
        """Fast blockwise evaluation on the time grid t_k = k h (for a plant stepping at h)."""
        return SinusoidGrid(self, h, block)

    def take(self, idx: np.ndarray) -> "SumOfSinusoids":
        """The realization of a subset of rollouts."""
        return SumOfSinusoids(self.amplitude[idx], self.frequency[idx], self.phase[idx])


class SinusoidGrid:
    """A SumOfSinusoids on the time grid t_k = k h, evaluated a block of steps at a time.

    A block starting at k0 is evaluated ``_ROWS`` steps at a time (a pass). With w the frequency,
    phi the phase and a the amplitude of a sinusoid, the pass starting at step k0 + j0 uses

        sin(w (k0 + j0 + m) h + phi) = sin(A) cos(w m h) + cos(A) sin(w m h),   m < _ROWS,
        A = w (k0 + j0) h + phi:  sin(A), cos(A) from the block's closed-form anchor by angle addition,

    with two small tables computed once: a cos(w m h), a sin(w m h) for m < _ROWS, and
    cos(w j0 h), sin(w j0 h) for the block's pass starts j0. It agrees with
    :meth:`SumOfSinusoids.__call__` to rounding (~1e-16) at a fraction of the cost of a sine per
    value, and the tables are small: building them is a few sines per rollout and channel (a table of
    every step of a block, built from the same two, took 20-29 ms for 1000 rollouts, the time the
    linear plant's loop waited for its first block).
    """

    _ROWS = 10
    """Steps evaluated per pass (a 1000-rollout block of 100 steps as one pass took 1.5x as long)."""

    def __init__(self, fn: SumOfSinusoids, h: float, block: int = 100) -> None:
        self.fn, self.h, self.block = fn, float(h), int(block)
        # Sinusoid axis first so that summing over it adds contiguous arrays.
        freq = np.moveaxis(fn.frequency, -1, 0)  # (S, N, C)
        amp = np.moveaxis(fn.amplitude, -1, 0)[:, None]  # (S, 1, N, C)
        rows = self._ROWS
        within = freq[:, None] * (np.arange(rows) * self.h)[None, :, None, None]  # (S, rows, N, C): w m h
        self._cos, self._sin = np.cos(within), np.sin(within)
        self._cos *= amp
        self._sin *= amp
        starts = freq[:, None] * (np.arange(0, self.block, rows) * self.h)[None, :, None, None]  # (S, passes, N, C)
        self._cos_start, self._sin_start = np.cos(starts), np.sin(starts)
        self._freq = freq
        self._phase = np.moveaxis(fn.phase, -1, 0)
        self._anchor = np.empty((3,) + starts.shape)  # sin(A), cos(A) of every pass, and a work buffer
        self._tmp = np.empty((freq.shape[0], rows) + freq.shape[1:])
        self._tmp2 = np.empty_like(self._tmp)

    def values(self, k0: int, out: np.ndarray | None = None) -> np.ndarray:
        """H_mu at t = (k0 + j) h for j < block, time-major (block, N, 4)."""
        arg = self._freq * (k0 * self.h) + self._phase  # (S, N, C)
        sin0, cos0 = np.sin(arg)[:, None], np.cos(arg)[:, None]  # (S, 1, N, C)
        out = np.empty((self.block,) + self._freq.shape[1:]) if out is None else out
        # each pass's anchor: sin(A) = sin0 cos(w j0 h) + cos0 sin(w j0 h), cos(A) = cos0 cos(w j0 h) - sin0 sin(w j0 h)
        sin_a, cos_a, w = self._anchor
        np.multiply(sin0, self._cos_start, out=sin_a)
        sin_a += np.multiply(cos0, self._sin_start, out=w)
        np.multiply(cos0, self._cos_start, out=cos_a)
        cos_a -= np.multiply(sin0, self._sin_start, out=w)
        for p, j0 in enumerate(range(0, self.block, self._ROWS)):
            j1 = min(self.block, j0 + self._ROWS)
            sa, ca = sin_a[:, p: p + 1], cos_a[:, p: p + 1]
            s = np.multiply(sa, self._cos[:, : j1 - j0], out=self._tmp[:, : j1 - j0])
            s += np.multiply(ca, self._sin[:, : j1 - j0], out=self._tmp2[:, : j1 - j0])
            # Sum over sinusoids as whole-array adds (a reduction over a short axis is slow).
            o = out[j0:j1]
            np.copyto(o, s[0])
            for i in range(1, s.shape[0]):
                o += s[i]
        return out


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """One realization of the true system's uncertainty for a batch of rollouts."""

    H_mu: Optional[EpistemicFn] = None
    """Epistemic drift through the reference channels, (x (N,12), t) -> (N, 4); None for zero."""
    H_sigma: Optional[DiffusionFn] = None
    """Epistemic diffusion, x (N,12) -> (N, 4, 6) so that B_c H_sigma(x) dW enters; None for zero."""
    aleatoric: bool = True
    """Whether the Brownian term A_sigma dW acts."""
    drift: Optional[EpistemicFn] = None
    """An extra state-space drift (x (N,12), t) -> (N, 12), e.g. an unmatched disturbance; zero in the case study.
    The linear plant only: the MuJoCo plant refuses it (the rigid body has no 12-state input)."""

    @property
    def time_only(self) -> bool:
        """Whether H_mu depends on time only (a SumOfSinusoids, or none) and H_sigma is zero.

        Then the uncertainty can be computed ahead in blocks (the linear plant's fast path, the
        MuJoCo plant's disturbance stream) and split by rows (MuJoCo lanes); a callable H_mu or
        an H_sigma is evaluated on the whole batch at each step.
        """
        return self.H_sigma is None and (self.H_mu is None or isinstance(self.H_mu, SumOfSinusoids))


def check_realization(uncertainty: Uncertainty | None, n: int, owner: str) -> Uncertainty:
    """A plant's uncertainty: a realization (None: none) whose sum of sinusoids, if any, holds its n rollouts."""
    if uncertainty is None:
        return Uncertainty(aleatoric=False)
    if isinstance(uncertainty, UncertaintyConfig):
        raise TypeError(f"{owner} takes a realization of the uncertainty, not its law: pass "
                        f"uncertainty.sample(seed, {n}) (or give the UncertaintyConfig to rollout / evaluate "
                        "with the plant's name)")
    if not isinstance(uncertainty, Uncertainty):
        raise TypeError(f"{owner}'s uncertainty must be an Uncertainty or None, got {type(uncertainty).__name__}")
    if isinstance(uncertainty.H_mu, SumOfSinusoids) and uncertainty.H_mu.n != n:
        raise ValueError(f"the epistemic realization holds {uncertainty.H_mu.n} rollouts; the {owner} holds {n}")
    return uncertainty
