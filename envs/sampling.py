"""Cheap random choices for env resets, from one bulk draw of random bits.

A reset runs inside every auto-resetting step, under `vmap`, so its cost is paid on each
step of each env. `jax.random.categorical`/`permutation` each hash several keys; one
`jax.random.bits` draw turned into indices by modular arithmetic was about 10x cheaper here
(see benchmarks/RESULTS.md). The modulo bias is below 1e-9 for the small ranges used.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def draw_bits(key: jax.Array, n: int) -> jax.Array:
    """n independent uniform uint32 words."""
    return jax.random.bits(key, (n,), dtype=jnp.uint32)


def below(bits: jax.Array, n) -> jax.Array:
    """A uniform integer in [0, n) (int32) from one uint32 word."""
    return (bits % jnp.asarray(n, jnp.uint32)).astype(jnp.int32)


def choose_valid(bits: jax.Array, valid: jax.Array) -> jax.Array:
    """Index of a uniformly chosen True entry of `valid` (last axis); batched over the rest.

    `valid` must hold at least one True per row (every block has free cells).
    """
    count = jnp.sum(valid, axis=-1).astype(jnp.uint32)
    j = (bits % jnp.maximum(count, 1)).astype(jnp.int32)
    rank = jnp.cumsum(valid, axis=-1) - 1  # rank of each True entry
    hit = valid & (rank == j[..., None])
    return jnp.argmax(hit, axis=-1).astype(jnp.int32)


def distinct_subset(bits: jax.Array, k: int) -> jax.Array:
    """k distinct indices of range(len(bits)), uniformly: the k smallest of random words."""
    if k == 1:
        return below(bits[:1], bits.shape[0])
    return jnp.argsort(bits)[:k].astype(jnp.int32)
