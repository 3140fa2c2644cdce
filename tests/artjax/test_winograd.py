"""Winograd F(m x m, 2 x 2) convolutions: values and hand-written gradients against the
direct (im2col) convolution, on tiled and padded sides, several leading axes, under vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from artjax import winograd


def direct(x, kernel):
    patches = jnp.concatenate(
        [x[..., :-1, :-1, :], x[..., :-1, 1:, :], x[..., 1:, :-1, :], x[..., 1:, 1:, :]], -1)
    c, o = kernel.shape[-2:]
    return (patches.reshape(-1, 4 * c) @ kernel.reshape(4 * c, o)).reshape(
        *patches.shape[:-1], o)


@pytest.mark.parametrize("m", winograd.TILES)
@pytest.mark.parametrize("shape", [(2, 7, 7, 5), (3, 8, 6, 4), (2, 2, 10, 9, 3), (4, 2, 2, 6)])
def test_values_and_gradients_equal_the_direct_convolution(m, shape):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(sum(shape) + m), 3)
    x = jax.random.normal(k1, shape)
    kernel = jax.random.normal(k2, (2, 2, shape[-1], 6))
    y = winograd.conv2x2(x, kernel, m)
    ref = direct(x, kernel)
    assert y.shape == (*shape[:-3], shape[-3] - 1, shape[-2] - 1, 6)
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)
    cot = jax.random.normal(k3, ref.shape)
    ours = jax.jit(jax.grad(lambda x, k: jnp.sum(winograd.conv2x2(x, k, m) * cot),
                            argnums=(0, 1)))(x, kernel)
    theirs = jax.grad(lambda x, k: jnp.sum(direct(x, k) * cot), argnums=(0, 1))(x, kernel)
    for a, b in zip(ours, theirs, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_under_vmap_each_member_is_as_alone():
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(7), 3)
    x = jax.random.normal(k1, (3, 5, 7, 7, 4))
    kernels = jax.random.normal(k2, (3, 2, 2, 4, 8))
    cot = jax.random.normal(k3, (3, 5, 6, 6, 8))

    def member(x, k, c):
        return jax.grad(lambda x, k: jnp.sum(winograd.conv2x2(x, k) * c), argnums=(0, 1))(x, k)

    batched = jax.jit(jax.vmap(member))(x, kernels, cot)
    for i in range(3):
        alone = member(x[i], kernels[i], cot[i])
        for a, b in zip(batched, alone, strict=True):
            np.testing.assert_allclose(a[i], b, rtol=1e-5, atol=1e-5)


def test_blocks_are_the_output_in_block_layout():
    """`conv2x2_blocks` gives `conv2x2`'s output as (m, m, ..., th, tw, O) blocks, pixel
    (t m + a, u m + b) at [a, b, ..., t, u], and takes its gradient in that layout; under
    vmap too. Sides m does not divide are refused (the blocks would need cropping)."""
    m = winograd.DEFAULT_TILE
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(11), 3)
    x = jax.random.normal(k1, (2, 3, 7, 10, 4))  # output 6 x 9: 2 x 3 blocks of 3 x 3
    kernel = jax.random.normal(k2, (2, 2, 4, 5))
    y = winograd.conv2x2(x, kernel)

    def to_blocks(y):  # (..., th m, tw m, O) -> (m, m, ..., th, tw, O)
        *lead, h, w, o = y.shape
        y = y.reshape(*lead, h // m, m, w // m, m, o)
        k = len(lead)
        return y.transpose(k + 1, k + 3, *range(k), k, k + 2, k + 4)

    blocks = jax.jit(winograd.conv2x2_blocks)(x, kernel)
    assert blocks.shape == (m, m, 2, 3, 2, 3, 5)
    np.testing.assert_allclose(blocks, to_blocks(y), rtol=1e-6, atol=1e-6)
    cot = jax.random.normal(k3, y.shape)

    def member(x, k, c):
        return jax.grad(lambda x, k: jnp.sum(winograd.conv2x2_blocks(x, k) * to_blocks(c)),
                        argnums=(0, 1))(x, k)

    ours = jax.jit(member)(x, kernel, cot)
    theirs = jax.grad(lambda x, k: jnp.sum(direct(x, k) * cot), argnums=(0, 1))(x, kernel)
    for a, b in zip(ours, theirs, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    batched = jax.jit(jax.vmap(member, in_axes=(0, None, 0)))(x, kernel, cot)
    for i in range(2):
        alone = member(x[i], kernel, cot[i])
        np.testing.assert_allclose(batched[0][i], alone[0], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="do not tile"):
        winograd.conv2x2_blocks(jnp.zeros((1, 8, 7, 4)), kernel)


def test_unknown_tile_is_refused():
    with pytest.raises(ValueError, match="known tiles"):
        winograd.conv2x2(jnp.zeros((1, 4, 4, 1)), jnp.zeros((2, 2, 1, 1)), 5)


def test_divides_output():
    assert winograd.divides_output((9, 7, 7, 64))
    assert not winograd.divides_output((9, 8, 8, 64))
    assert winograd.divides_output((5, 5, 64), m=2)
