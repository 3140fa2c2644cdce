"""Cheap random choices for env resets, from one bulk draw of random bits.

A reset runs inside every auto-resetting step, under `vmap`, so its cost is paid on each
step of each env. `jax.random.categorical`/`permutation` each hash several keys; one
`jax.random.bits` draw turned into indices by modular arithmetic is about 10x cheaper. The
modulo bias is below 1e-9 for the small ranges used.

A draw's cost grows with its words (threefry makes two per call), so several small choices
share a word as the digits of one mixed-radix number (`packed_ints`); the joint bias stays
below `MAX_PACKED / 2**32`, 1e-6.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def draw_bits(key: jax.Array, n: int) -> jax.Array:
    """n independent uniform uint32 words."""
    return jax.random.bits(key, (n,), dtype=jnp.uint32)


# Largest product of ranges packed into one word: relative bias below 4096 / 2**32 < 1e-6.
MAX_PACKED = 2**12


def pack_plan(sizes) -> tuple[tuple[int, ...], ...]:
    """`sizes` (static ints) grouped in order into words whose ranges multiply to at most
    `MAX_PACKED`; a range larger than that gets a word of its own."""
    groups, group, product = [], [], 1
    for n in sizes:
        n = int(n)
        if n < 1:
            raise ValueError(f"a range size must be positive, got {n}")
        if group and product * n > MAX_PACKED:
            groups.append(tuple(group))
            group, product = [], 1
        group.append(n)
        product *= n
    if group:
        groups.append(tuple(group))
    return tuple(groups)


def packed_ints(bits: jax.Array, sizes) -> list[jax.Array]:
    """Independent uniform integers in [0, n) (int32) for each static n of `sizes`, from
    `len(pack_plan(sizes))` uint32 words: each word's value modulo the product of its
    group's ranges, read as a mixed-radix number (the digits are jointly uniform up to that
    modulo bias)."""
    plan = pack_plan(sizes)
    if bits.shape[0] != len(plan):
        raise ValueError(f"{len(plan)} words pack {tuple(sizes)}, got {bits.shape[0]}")
    out = []
    for word, group in zip(bits, plan, strict=True):
        for n in group:
            out.append(below(word, n))
            word = word // jnp.uint32(n)
    return out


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
