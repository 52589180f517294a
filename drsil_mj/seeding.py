"""Seeds: every random draw comes from a Generator derived from the run's seed.

A run's seed is expanded with :class:`numpy.random.SeedSequence` into
independent streams: one per (purpose, rollout, stream) for the per-rollout
draws (initial conditions, epistemic realizations), which therefore depend only
on (seed, purpose, i), and one per (purpose, stream) for the Brownian increments
of a batch (see :mod:`drsil_mj.plant.noise`). The linear and MuJoCo plants see the
same initial condition, epistemic realization and Brownian path for a seed.
"""

from __future__ import annotations

import numpy as np
import torch

from .config import ConfigError

__all__ = ["PURPOSES", "STREAMS", "BATCH_STREAMS", "KEYS", "check_seed", "check_purpose", "rollout_generators",
           "batch_generator", "generator", "torch_generator"]

#: What a seed is used for; different purposes never share draws.
PURPOSES = {"demos": 1, "evaluate": 2, "calibrate": 3, "train": 4, "test": 5, "bench": 6,
            "calibrate_nominal": 7, "calibrate_floor": 8, "calibrate_fixed": 9}
#: Independent streams within one rollout.
STREAMS = {"initial": 0, "epistemic": 1}
#: Independent streams of a whole batch (the Brownian increments, drawn in large blocks).
BATCH_STREAMS = {"aleatoric": 2, "aleatoric_fine": 3}
#: The keys of the single generators (``generator(seed, purpose, key)``), each use in a range of its own so that
#: no two share draws under one purpose: the batch streams at ``"batch" + BATCH_STREAMS[stream]``, the metrics'
#: and rho's bootstraps, and an environment's episode e at ``"episode_noise" + e`` (above all the others). The
#: per-rollout streams' keys (i, stream) have two entries and cannot meet these.
KEYS = {"batch": 1_000_000, "metrics_bootstrap": 2_000_000, "rho_bootstrap": 3_000_000,
        "episode_noise": 4_000_000}


def check_seed(seed: object) -> int:
    """A run's seed as an int: a non-negative integer (ConfigError, a ValueError, otherwise)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def check_purpose(purpose: str) -> int:
    """The key of ``purpose``, one of PURPOSES (ConfigError otherwise)."""
    if purpose not in PURPOSES:
        raise ConfigError(f"purpose must be one of {', '.join(PURPOSES)}; got {purpose!r}")
    return PURPOSES[purpose]


def rollout_generators(seed: int, n: int, stream: str, purpose: str = "evaluate", *,
                       start: int = 0) -> list[np.random.Generator]:
    """One Generator per rollout start..start+n-1 for ``stream``; rollout i's depends on i only (not on n)."""
    if stream not in STREAMS:
        raise ValueError(f"stream must be one of {', '.join(STREAMS)}; got {stream!r}")
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or start < 0:
        raise ConfigError(f"start (the first rollout's index) must be a non-negative integer, got {start!r}")
    seed, p, s = check_seed(seed), check_purpose(purpose), STREAMS[stream]
    return [np.random.Generator(np.random.SFC64(np.random.SeedSequence(seed, spawn_key=(p, i, s))))
            for i in range(int(start), int(start) + n)]


def batch_generator(seed: int, stream: str, purpose: str = "evaluate") -> np.random.Generator:
    """The Generator of a batch-wide stream (its draws depend on the batch size N)."""
    if stream not in BATCH_STREAMS:
        raise ValueError(f"stream must be one of {', '.join(BATCH_STREAMS)}; got {stream!r}")
    return generator(seed, purpose, KEYS["batch"] + BATCH_STREAMS[stream])


def generator(seed: int, purpose: str, *key: int) -> np.random.Generator:
    """A single Generator for draws that are not per rollout."""
    seq = np.random.SeedSequence(check_seed(seed), spawn_key=(check_purpose(purpose), *key))
    return np.random.Generator(np.random.SFC64(seq))


def torch_generator(seed: int, purpose: str = "train", *key: int, device: str = "cpu") -> torch.Generator:
    """A torch.Generator seeded from the run's seed (e.g. for network initialization)."""
    g = torch.Generator(device=device)
    g.manual_seed(int(generator(seed, purpose, *key).integers(0, 2**63 - 1)))
    return g
