"""Brownian increments dW ~ N(0, dt I) for a batch of rollouts.

Drawn a block of steps at a time, (block, N, n_w), from one Generator per
(seed, purpose): draws from a Generator are sequential, so the block size never
changes the numbers, and one large draw releases the GIL for its whole length
(so the linear plant can draw the next block on a background thread). The path
of rollout i therefore depends on (seed, purpose, N, i); initial conditions and
epistemic realizations, which are cheap, are drawn per rollout and depend on
(seed, purpose, i) only. Both plants use the same increments at the control step
dt for the same seed and N (the MuJoCo plant refines them to its physics step by
a Brownian bridge), so linear and rigid-body runs are paired path by path.
"""

from __future__ import annotations

import math

import numpy as np

from ..seeding import batch_generator

__all__ = ["BrownianIncrements"]


class BrownianIncrements:
    """Increments of an n_w-dimensional Brownian motion at step dt for N rollouts."""

    def __init__(self, seed: int, n: int, n_w: int, dt: float, purpose: str = "evaluate",
                 stream: str = "aleatoric", chunk: int = 100) -> None:
        self._gen = batch_generator(seed, stream, purpose)
        self.n, self.n_w, self.dt = int(n), int(n_w), float(dt)
        self._scale = math.sqrt(dt)
        self._chunk = int(chunk)
        self._buf = np.empty((self._chunk, self.n, self.n_w))
        self._pos = self._chunk

    @property
    def chunk(self) -> int:
        return self._chunk

    def block(self, out: np.ndarray | None = None) -> np.ndarray:
        """The next ``chunk`` steps' increments, time-major (chunk, N, n_w), into ``out`` if given."""
        out = np.empty((self._chunk, self.n, self.n_w)) if out is None else out
        self._gen.standard_normal(out=out)
        out *= self._scale
        return out

    def next(self) -> np.ndarray:
        """The next step's (N, n_w) increments; same stream as consecutive block() calls."""
        if self._pos == self._chunk:
            self.block(out=self._buf)
            self._pos = 0
        dw = self._buf[self._pos].copy()  # the buffer is refilled in place
        self._pos += 1
        return dw
