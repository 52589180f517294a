"""The planner interface, and the one numpy/torch boundary of the package.

Simulation is numpy, learning is torch. A planner, to the closed loop, is any
object with ``act(s) -> a`` on numpy arrays: s = (x, d) in R^16 per rollout,
a = Delta d in R^4. :class:`TorchPlanner` wraps a torch module (a learned policy)
as such a planner; it is the only place where simulation data crosses into torch
and back. A module with its own numpy ``act`` (the expert, whose one formula runs on
tensors for its derivatives and on arrays in the loop) is used as it is.

A planner may declare ``rowwise = True``: each row of its action depends on that row of s
alone, and it keeps no state between calls. The closed loop may then run groups of rows
concurrently (the MuJoCo plant's lanes, ``MujocoConfig.lanes``); any other planner sees the
whole batch at once. A planner that keeps state between calls (an integrator, a recurrent
policy) defines ``reset(n)``: the closed loop calls it with the number of rollouts before the
first tick of every rollout, so that one planner object gives the same numbers in every run.
The s a planner gets is its own copy: changing it in place does not change the record.
A torch module runs in eval mode for the whole rollout (:meth:`TorchPlanner.evaluating`: dropout
off, batch norm on its running statistics, so that a seed gives the same numbers in every run),
with every submodule's train/eval flag restored afterwards.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from typing import Protocol, runtime_checkable

import numpy as np
import torch

__all__ = ["Planner", "TorchPlanner", "as_planner"]

_EVAL_LOCK = threading.Lock()
_EVALUATING: dict[int, list] = {}  # id(module) -> [rollouts in progress, the flags to restore] (TorchPlanner)


@runtime_checkable
class Planner(Protocol):
    def act(self, s: np.ndarray) -> np.ndarray:
        """(N, 16) planner states -> (N, 4) reference increments."""
        ...


class TorchPlanner:
    """A torch module s -> Delta d, evaluated without gradients on numpy batches."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.module = module
        self.rowwise = bool(getattr(module, "rowwise", False))
        try:
            p = next(iter(module.parameters()))
            self.dtype, self.device = p.dtype, p.device
        except StopIteration:
            buffers = list(module.buffers())
            self.dtype = buffers[0].dtype if buffers else torch.float64
            self.device = buffers[0].device if buffers else torch.device("cpu")

    def reset(self, n: int) -> None:
        """The module's own ``reset(n)``, if it has one (a stateful policy)."""
        reset = getattr(self.module, "reset", None)
        if callable(reset):
            reset(n)

    @contextlib.contextmanager
    def evaluating(self) -> Iterator[None]:
        """The module in eval mode meanwhile (a fresh ``torch.nn.Module`` is in training mode, where dropout
        draws from torch's global generator); every submodule's own flag is restored on exit.

        Rollouts of one module that overlap (threads, nested calls) share one switch: the first to enter saves
        the flags and sets eval mode, the last to leave restores them, so none runs a tick in training mode."""
        key = id(self.module)
        with _EVAL_LOCK:
            entry = _EVALUATING.get(key)
            if entry is None:
                entry = _EVALUATING[key] = [0, [(m, m.training) for m in self.module.modules()]]
                self.module.eval()
            entry[0] += 1
        try:
            yield
        finally:
            with _EVAL_LOCK:
                entry[0] -= 1
                if entry[0] == 0:
                    del _EVALUATING[key]
                    for m, training in entry[1]:
                        m.training = training

    def act(self, s: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            a = self.module(torch.as_tensor(s, dtype=self.dtype, device=self.device))
        if not isinstance(a, torch.Tensor):
            raise TypeError(f"the planner module {type(self.module).__name__} returned a {type(a).__name__}; its "
                            "forward must return one tensor of shape (N, 4), the reference increments Delta d")
        return a.to(device="cpu", dtype=torch.float64).numpy()


def as_planner(planner: "Planner | torch.nn.Module") -> Planner:
    """Accept either a numpy planner or a torch module (a module with its own numpy ``act`` is used as is)."""
    if isinstance(planner, Planner):
        return planner
    if isinstance(planner, torch.nn.Module):
        return TorchPlanner(planner)
    raise TypeError(f"a planner needs act(s) -> a or must be a torch.nn.Module, got {type(planner).__name__}")
