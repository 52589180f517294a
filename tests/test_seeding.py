"""The run's seed and its streams (drsil_mj.seeding)."""

import numpy as np
import pytest

from drsil_mj import seeding
from drsil_mj.config import ConfigError


@pytest.mark.parametrize("bad", [True, False, -1, 1.5, "3", None])
def test_a_seed_is_a_non_negative_integer(bad):
    """A bool is an int to Python; as a seed, True would silently be 1."""
    with pytest.raises(ConfigError, match="seed must be a non-negative integer"):
        seeding.check_seed(bad)
    with pytest.raises(ConfigError, match="seed must be a non-negative integer"):
        seeding.generator(bad, "evaluate")


def test_the_batch_streams_are_not_any_keyed_generator_of_the_same_purpose():
    """The Brownian increments of a batch must not repeat the draws of a keyed generator of the same purpose
    and seed (a key of 0..99 stands for any small key a module may use)."""
    for stream in seeding.BATCH_STREAMS:
        batch = seeding.batch_generator(0, stream, "evaluate").random(8)
        for k in range(100):
            assert not np.array_equal(batch, seeding.generator(0, "evaluate", k).random(8)), (stream, k)


def test_the_torch_generator_depends_on_seed_purpose_and_key():
    """Network initializations of different purposes or keys draw differently; the same triple, identically."""
    import torch

    def draw(*args):
        return torch.rand(6, generator=seeding.torch_generator(*args), dtype=torch.float64)

    base = draw(0, "train")
    assert torch.equal(base, draw(0, "train"))
    for other in ((1, "train"), (0, "test"), (0, "train", 1), (0, "train", 2)):
        assert not torch.equal(base, draw(*other)), other
    assert not torch.equal(draw(0, "train", 1), draw(0, "train", 2))


def test_every_purpose_has_its_own_key_and_draws():
    """Different purposes never share draws: two purposes mapped onto one key would replay each other's streams."""
    assert len(set(seeding.PURPOSES.values())) == len(seeding.PURPOSES)
    draws = [seeding.generator(0, purpose).random(8) for purpose in seeding.PURPOSES]
    assert all(not np.array_equal(a, b) for i, a in enumerate(draws) for b in draws[i + 1:])
    with pytest.raises(ConfigError, match="purpose must be one of demos, evaluate"):
        seeding.generator(0, "evaluation")


def test_no_two_rollout_streams_share_draws():
    """Every (rollout, stream) pair of a seed and purpose is its own stream: e.g. rollout i's epistemic stream is
    not rollout i + 1's initial one."""
    draws = [g.random(8) for stream in seeding.STREAMS for g in seeding.rollout_generators(0, 10, stream, "demos")]
    assert all(not np.array_equal(a, b) for i, a in enumerate(draws) for b in draws[i + 1:])


def test_a_rollout_s_generator_depends_on_its_index_only():
    """Rollout i draws the same whether it is drawn among n = 8 from 0 or alone from start = i (a chunked or resumed
    evaluation); the first rollout's index is a non-negative integer."""
    full = [g.random(5) for g in seeding.rollout_generators(3, 8, "initial", "evaluate")]
    chunk = [g.random(5) for g in seeding.rollout_generators(3, 3, "initial", "evaluate", start=5)]
    for i in range(3):
        np.testing.assert_array_equal(chunk[i], full[5 + i])
    assert not np.array_equal(chunk[0], full[0])
    for bad in (-1, True, 1.0):
        with pytest.raises(ConfigError, match="start .* must be a non-negative integer"):
            seeding.rollout_generators(3, 1, "initial", "evaluate", start=bad)


def test_the_single_generators_keys_lie_in_ranges_of_their_own():
    """generator(seed, purpose, key) is one stream per key: the batch streams, the two bootstraps and every
    episode of an environment (episode_noise + e, e >= 0) never share a key, so never share draws."""
    from drsil_mj.seeding import BATCH_STREAMS, KEYS

    batch = {KEYS["batch"] + s for s in BATCH_STREAMS.values()}
    singles = batch | {KEYS["metrics_bootstrap"], KEYS["rho_bootstrap"]}
    assert len(singles) == len(batch) + 2
    assert KEYS["episode_noise"] > max(singles)  # episode e's key is above every other, for any e >= 0
    assert np.array_equal(seeding.batch_generator(3, "aleatoric").integers(0, 2**62, 4),
                          seeding.generator(3, "evaluate", KEYS["batch"] + 2).integers(0, 2**62, 4))


@pytest.mark.parametrize("seed", [0, 1, 2**31 + 5, 2**32, 2**40 + 3, 2**130 + 9])
def test_rollout_uniforms_are_the_rollout_generators_draws_bit_for_bit(seed):
    """The vectorized SeedSequence + SFC64 path gives exactly each rollout Generator's first draws of random(),
    for one-word and multi-word seeds (SeedSequence pads a short seed to its pool), every stream and purpose kind,
    a chunk starting anywhere, and rollout indices past 2**32 (where it hands over to the Generators)."""
    for purpose in ("evaluate", "demos", "calibrate_fixed"):
        for stream in seeding.STREAMS:
            for start, n, size in ((0, 6, 24), (997, 3, 2), (2**32 - 2, 4, 5)):
                want = np.array([g.random(size) for g in seeding.rollout_generators(seed, n, stream, purpose,
                                                                                     start=start)])
                got = seeding.rollout_uniforms(seed, n, stream, purpose, size, start=start)
                assert got.shape == (n, size) and got.dtype == np.float64
                np.testing.assert_array_equal(got, want, err_msg=f"{purpose} {stream} start={start}")


def test_rollout_uniforms_check_their_arguments_as_the_generators_do():
    with pytest.raises(ValueError, match="stream must be one of"):
        seeding.rollout_uniforms(0, 3, "nope")
    with pytest.raises(ConfigError, match="start .* must be a non-negative integer"):
        seeding.rollout_uniforms(0, 3, "initial", start=-1)
    with pytest.raises(ConfigError, match="purpose must be one of"):
        seeding.rollout_uniforms(0, 3, "initial", "nope")
