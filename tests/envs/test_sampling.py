"""envs.sampling: the packed draws the resets use are uniform and independent."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import sampling
from tests.envs.stats import assert_uniform


def test_pack_plan_groups_ranges_under_the_limit():
    assert sampling.pack_plan((16, 9, 4, 16, 16)) == ((16, 9, 4), (16, 16))
    assert sampling.pack_plan((4096, 2)) == ((4096,), (2,))
    assert sampling.pack_plan((10_000,)) == ((10_000,),)  # too big to share: its own word
    with pytest.raises(ValueError, match="positive"):
        sampling.pack_plan((3, 0))


def test_packed_ints_are_jointly_uniform():
    """The digits of one word: each uniform, and every pair of values equally often (a
    reuse of a digit, or a wrong radix, makes the joint counts fail)."""
    sizes = (16, 9, 4)
    n = 200_000
    words = jax.random.bits(jax.random.key(3), (n, 1), dtype=jnp.uint32)
    ints = jax.jit(jax.vmap(lambda w: jnp.stack(sampling.packed_ints(w, sizes))))(words)
    ints = np.asarray(ints)
    for i, size in enumerate(sizes):
        assert ints[:, i].min() == 0 and ints[:, i].max() == size - 1
    joint = np.zeros(sizes)
    np.add.at(joint, tuple(ints.T), 1)
    assert_uniform(joint)  # 576 cells


def test_packed_ints_need_the_planned_words():
    with pytest.raises(ValueError, match="2 words pack"):
        sampling.packed_ints(jnp.zeros((1,), jnp.uint32), (16, 9, 4, 16, 16))
