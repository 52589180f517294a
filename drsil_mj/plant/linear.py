"""The paper's linear plants, batched over rollouts (Euler-Maruyama, Delta T = dt).

* nominal deterministic, eq. (2):  x+ = A x + B u
* nominal stochastic,   eq. (9):  x+ = A x + B u + A_sigma dw
* true system,          eq. (8):  x+ = A x + B (u + H_mu(x, t)) + (A_sigma + B_c H_sigma(x)) dw
                                   (+ dt f(x, t) for an optional extra drift f, e.g. unmatched)

with dw ~ N(0, dt I) (:class:`~drsil_mj.plant.noise.BrownianIncrements`, the same
path the MuJoCo plant refines). The three are one class: the nominal systems are
the true one with parts of the :class:`Uncertainty` switched off.

Fast path. When H_mu depends on time only (the case study's sum of sinusoids)
and H_sigma is zero, a step is one matrix product on a persistent row buffer,

    x+ = [x, u + H_mu(t_k), dw_k] @ [A^T; B^T; A_sigma^T],

written straight into the caller's record; H_mu(t_k) and dw_k for the next
``block`` steps are computed on a background thread (always in the same order, so
deterministically) while the loop runs the current block. :meth:`advance` runs the
steps of a planner period in one call.

Any other H_mu / H_sigma / drift takes the general, step-by-step path.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from typing import Optional

import numpy as np

from ..config import check_int
from ..model import UAVModel
from .base import check_initial_state, check_input
from .noise import BrownianIncrements
from .uncertainty import SinusoidGrid, Uncertainty, check_realization

__all__ = ["LinearPlant"]


class LinearPlant:
    """Euler-Maruyama simulation of eq. (8) for N rollouts (row-vector convention)."""

    name = "linear"
    substeps = 1

    def __init__(self, model: UAVModel, n: int, uncertainty: Uncertainty | None = None, *, seed: int = 0,
                 purpose: str = "evaluate", block: int = 100, background: bool = True) -> None:
        self.model = model
        self.n = check_int("LinearPlant", "n", n)
        self.dt = model.dt
        self.uncertainty = unc = check_realization(uncertainty, self.n, "LinearPlant")
        self.seed, self.purpose = seed, purpose
        self._block = check_int("LinearPlant", "block", block)
        self._background = background
        self._AT = np.ascontiguousarray(model.A.T)
        self._BT = np.ascontiguousarray(model.B.T)
        self._GT = np.ascontiguousarray(model.A_sigma.T)
        self._BcT = np.ascontiguousarray(model.B_c.T)
        self._fast = unc.time_only and unc.drift is None
        self._noisy = unc.aleatoric or unc.H_sigma is not None
        self._has_H = self._fast and unc.H_mu is not None
        # [x, u] @ [A^T; B^T]: the nominal one-step model (and the whole step without uncertainty).
        self._M16 = np.ascontiguousarray(np.vstack([model.A.T, model.B.T]))
        self._nominal_buf = np.zeros((self.n, 16))
        self._nominal_out = np.empty((self.n, 12))
        # H_mu's tables (SinusoidGrid), built by the first block's work: on the background thread, beside the loop
        self._grid: Optional[SinusoidGrid] = None
        if self._fast:  # the row [x | u + H_mu | dw] and the step's matrix: x+ = row @ M
            self._M = np.ascontiguousarray(np.vstack([self._M16, self._GT])) if self._noisy else self._M16
            self._row = np.zeros((self.n, self._M.shape[0]))
        self._blocks: Optional[list[tuple[np.ndarray, np.ndarray]]] = None  # (H, dW) work buffers, two of each
        self._b = -1
        self.t = 0.0
        self._k = 0
        self._x = np.zeros((self.n, 12))
        self._ready = False  # reset() sets the initial state
        self._noise: Optional[BrownianIncrements] = None
        self._pool: Optional[ThreadPoolExecutor] = None
        self._next: Optional[Future] = None

    @classmethod
    def nominal_deterministic(cls, model: UAVModel, n: int, **kw) -> "LinearPlant":
        """Eq. (2)."""
        return cls(model, n, Uncertainty(aleatoric=False), **kw)

    @classmethod
    def nominal_stochastic(cls, model: UAVModel, n: int, **kw) -> "LinearPlant":
        """Eq. (9)."""
        return cls(model, n, Uncertainty(aleatoric=True), **kw)

    @property
    def _streams(self) -> bool:
        """Whether the fast path reads precomputed blocks (H_mu and/or dW)."""
        return self._fast and (self._has_H or self._noisy)

    @property
    def x(self) -> np.ndarray:
        """The current state (N, 12)."""
        return self._row[:, :12] if self._fast else self._x

    def reset(self, x0: np.ndarray) -> np.ndarray:
        x0 = check_initial_state(x0, self.n)
        self.close()
        self._ready = True
        self.t = 0.0
        self._k = 0
        self._noise = BrownianIncrements(self.seed, self.n, self.model.n_w, self.dt, self.purpose,
                                         chunk=self._block) if self._noisy else None
        if not self._fast:
            self._x = x0.copy()
            return self._x
        self._b = -1  # the block of H_mu and dw in use (-1: none yet)
        self._row[...] = 0.0
        self._row[:, :12] = x0
        if self._streams:
            if self._blocks is None:  # allocated once per plant, reused by every reset
                B, n = self._block, self.n
                self._blocks = [(np.zeros((B, n, 4)), np.zeros((B, n, self.model.n_w))) for _ in range(2)]
            if self._background:
                self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="linear-plant")
                # Block 0's H_mu (its tables first) on the background thread and its dw here, at once: the
                # first step waits for the longer of the two, not for their sum. Block 1, submitted when
                # block 0 comes into use, draws from the noise stream after block 0 as always.
                self._next = self._pool.submit(self._fill, 0, False)
                if self._noise is not None:
                    try:
                        self._noise.block(out=self._blocks[0][1])
                    except BaseException:  # e.g. Ctrl-C: no thread left, and no half-drawn block to step on
                        self.close()
                        raise
        return self.x.copy()

    def _fill(self, b: int, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """H_mu(t_k) and dw_k (unless not ``noise``) for the steps of block b, into work buffers b % 2."""
        H, W = self._blocks[b % 2]
        if self._has_H:
            if self._grid is None:
                self._grid = self.uncertainty.H_mu.on_grid(self.dt, self._block)
            self._grid.values(b * self._block, out=H)
        if noise and self._noise is not None:
            self._noise.block(out=W)
        return H, W

    def _inputs(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        """H_mu and dw of block b (b = 0, 1, 2, ... in order)."""
        if b != self._b:
            if self._next is not None:
                self._cur = self._next.result()
                self._next = self._pool.submit(self._fill, b + 1)
            else:
                self._cur = self._fill(b)
            self._b = b
        return self._cur

    def advance(self, U: np.ndarray, steps: int, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Advance ``steps`` control steps with the input U (N, 4) held; return the (steps, N, 12) states.

        Written into ``out`` (steps, N, 12) when given: the closed loop passes its record, so
        each step's product lands there directly.
        """
        if not self._ready:
            raise RuntimeError("call reset(x0) before step()")
        check_input(U, self.n)
        out = np.empty((steps, self.n, 12)) if out is None else out
        if not self._fast:
            for i in range(steps):
                self._step_general(U, out[i])
            return out
        row, M, Bk, streams = self._row, self._M, self._block, self._streams
        if not self._has_H:  # u alone in its columns: set once for the whole call
            row[:, 12:16] = U
        for i in range(steps):
            if streams:
                H, W = self._inputs(self._k // Bk)
                j = self._k % Bk
                if self._has_H:
                    np.add(U, H[j], out=row[:, 12:16])
                if self._noisy:
                    row[:, 16:] = W[j]
            row[:, :12] = np.matmul(row, M, out=out[i])
            self._k += 1
        self.t = self._k * self.dt  # no accumulated rounding in the clock
        return out

    def step(self, U: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Advance by dt; return (1, N, 12) (written into ``out`` if given)."""
        return self.advance(U, 1, out)

    def _step_general(self, U: np.ndarray, out: np.ndarray) -> None:
        """One step of eq. (8) with any H_mu, H_sigma and drift, evaluated at (x, t)."""
        x, unc = self._x, self.uncertainty
        if unc.H_mu is not None:
            U = U + unc.H_mu(x, self.t)
        x_next = np.matmul(x, self._AT, out=out)
        x_next += U @ self._BT
        if unc.drift is not None:
            x_next += self.dt * unc.drift(x, self.t)
        if self._noise is not None:
            dW = self._noise.next()
            if unc.aleatoric:
                x_next += dW @ self._GT
            if unc.H_sigma is not None:
                x_next += np.einsum("nmw,nw->nm", unc.H_sigma(x), dW) @ self._BcT
        self._x = x_next
        self._k += 1
        self.t = self._k * self.dt

    def nominal_step(self, x: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The plant's nominal one-step model F(x, U) = A x + B U (eq. 2), computed exactly as step() does.

        With no uncertainty, step() returns bit for bit F(x, U), so an L1-DRAC predictor built on it
        sees exactly zero residual (and stays exactly zero).
        """
        if x.shape[0] != self.n:
            return x @ self._AT + U @ self._BT
        if self._fast:
            buf = self._nominal_buf  # the same product step() computes when there is no uncertainty
            buf[:, :12] = x
            buf[:, 12:] = U
            return np.matmul(buf, self._M16, out=self._nominal_out)
        out = np.matmul(x, self._AT, out=self._nominal_out)
        out += U @ self._BT
        return out

    def quarantine(self, mask: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """Put the masked rollouts back to x0."""
        if not self._fast:
            self._x = self._x.copy()
            self._x[mask] = x0[mask]
            return self._x
        self._row[mask, :12] = x0[mask]
        return self.x.copy()

    def close(self) -> None:
        """Stop the background thread (also done by the next reset). Stepping again needs a reset: a block that
        the stopped thread had prefetched or not would otherwise decide the noise that follows."""
        self._ready = False
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            self._next = None
