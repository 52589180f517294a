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
