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
           "rollout_uniforms", "batch_generator", "generator", "torch_generator"]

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
    seed, p, s = _rollout_key(seed, stream, purpose, start)
    return [np.random.Generator(np.random.SFC64(np.random.SeedSequence(seed, spawn_key=(p, i, s))))
            for i in range(int(start), int(start) + n)]


def _rollout_key(seed: int, stream: str, purpose: str, start: int) -> tuple[int, int, int]:
    if stream not in STREAMS:
        raise ValueError(f"stream must be one of {', '.join(STREAMS)}; got {stream!r}")
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or start < 0:
        raise ConfigError(f"start (the first rollout's index) must be a non-negative integer, got {start!r}")
    return check_seed(seed), check_purpose(purpose), STREAMS[stream]


def rollout_uniforms(seed: int, n: int, stream: str, purpose: str = "evaluate", size: int = 1, *,
                     start: int = 0) -> np.ndarray:
    """(n, size): the first ``size`` draws of ``random()`` from each of :func:`rollout_generators`' Generators.

    Bit for bit what ``[g.random(size) for g in rollout_generators(seed, n, stream, purpose, start=start)]``
    gives (tests/test_seeding.py checks it against numpy), computed for all rollouts at once: numpy's
    SeedSequence hash, SFC64's seeding and its doubles, vectorized over the rollout index. Building 1000
    Generators one by one took 40-55 ms here, 10-15 % of a whole 1000-rollout linear rollout; this takes ~2 ms.
    """
    seed, p, s = _rollout_key(seed, stream, purpose, start)
    n, size, start = int(n), int(size), int(start)
    if start + n > 2**32:  # rollout indices of more than one 32-bit word: the Generators themselves
        return np.array([g.random(size) for g in rollout_generators(seed, n, stream, purpose, start=start)])
    words = _uint32_words(seed)
    words += [0] * (_POOL - len(words)) + _uint32_words(p)  # SeedSequence pads the seed when a spawn key follows
    fixed = np.array(words, dtype=np.uint32)
    entropy = np.empty((n, len(fixed) + 2), dtype=np.uint32)
    entropy[:, :len(fixed)] = fixed
    entropy[:, len(fixed)] = np.arange(start, start + n, dtype=np.uint32)
    entropy[:, len(fixed) + 1] = s
    state = _seed_sequence_state(entropy)
    return _sfc64_doubles(state, size)


# numpy's SeedSequence (numpy.random.bit_generator, after M. E. O'Neill's seed_seq_fe) and SFC64, vectorized
# over rows: the constants are numpy's; the arithmetic wraps, as there, modulo 2**32 and 2**64.
_POOL = 4
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R, _XSHIFT = np.uint32(0xCA01F9DD), np.uint32(0x4973F715), np.uint32(16)
_MASK32 = 0xFFFFFFFF


def _uint32_words(v: int) -> list[int]:
    """An integer as SeedSequence reads it: 32-bit words, the least significant first (0 is one word)."""
    words = [v & _MASK32]
    while v > _MASK32:
        v >>= 32
        words.append(v & _MASK32)
    return words


def _seed_sequence_state(entropy: np.ndarray) -> np.ndarray:
    """(n, L) uint32 assembled entropy -> (n, 3) uint64: ``SeedSequence(...).generate_state(3, np.uint64)`` per row."""
    const = _INIT_A

    def hashmix(v: np.ndarray) -> np.ndarray:
        nonlocal const
        v = v ^ np.uint32(const)
        const = (const * _MULT_A) & _MASK32
        v = v * np.uint32(const)
        return v ^ (v >> _XSHIFT)

    def mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r = _MIX_L * x - _MIX_R * y
        return r ^ (r >> _XSHIFT)

    n, L = entropy.shape
    zero = np.zeros(n, dtype=np.uint32)
    pool = [hashmix(entropy[:, i] if i < L else zero) for i in range(_POOL)]
    for src in range(_POOL):
        for dst in range(_POOL):
            if src != dst:
                pool[dst] = mix(pool[dst], hashmix(pool[src]))
    for src in range(_POOL, L):
        for dst in range(_POOL):
            pool[dst] = mix(pool[dst], hashmix(entropy[:, src]))
    const, words = _INIT_B, []
    for i in range(6):  # generate_state(3, uint64): six 32-bit words, the pool read cyclically
        v = pool[i % _POOL] ^ np.uint32(const)
        const = (const * _MULT_B) & _MASK32
        v = v * np.uint32(const)
        words.append((v ^ (v >> _XSHIFT)).astype(np.uint64))
    return np.stack([words[2 * j] | (words[2 * j + 1] << np.uint64(32)) for j in range(3)], axis=1)


def _sfc64_doubles(seed_state: np.ndarray, size: int) -> np.ndarray:
    """(n, size) doubles in [0, 1) of SFC64 generators seeded with (n, 3) words, as ``Generator.random`` draws them."""
    a, b, c = (seed_state[:, j].copy() for j in range(3))
    w = np.uint64(1)
    one, s11, s3, s24, s40 = (np.uint64(k) for k in (1, 11, 3, 24, 40))
    out = np.empty((seed_state.shape[0], size))
    for k in range(12 + size):  # SFC64 discards its first 12 outputs after seeding
        tmp = a + b + w
        w += one
        a = b ^ (b >> s11)
        b = c + (c << s3)
        c = ((c << s24) | (c >> s40)) + tmp
        if k >= 12:
            out[:, k - 12] = (tmp >> s11) * (1.0 / 9007199254740992.0)
    return out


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
