"""Winograd F(m x m, 2 x 2) convolutions: values and hand-written gradients against the
direct (im2col) convolution, on tiled and padded sides, several leading axes, under vmap;
the transforms' exact identity and the tile chosen per shape."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from artjax.nn import winograd


def direct(x, kernel):
    patches = jnp.concatenate(
        [x[..., :-1, :-1, :], x[..., :-1, 1:, :], x[..., 1:, :-1, :], x[..., 1:, 1:, :]], -1)
    c, o = kernel.shape[-2:]
    return (patches.reshape(-1, 4 * c) @ kernel.reshape(4 * c, o)).reshape(
        *patches.shape[:-1], o)


@pytest.mark.parametrize("m", winograd.TILES)
def test_transforms_are_an_exact_minimal_filtering(m):
    """Toom-Cook's identity in float64: sum_p AT[i, p] G[p, k] BT[p, j] = [j == i + k], so
    output i of a tile is sum_k g[k] d[i + k] exactly, before float32 rounding."""
    at, g, bt = winograd._MATRICES[m]
    assert at.shape == (m, m + 1) and g.shape == (m + 1, 2) and bt.shape == (m + 1, m + 1)
    identity = np.einsum("ip,pk,pj->ikj", at, g, bt)
    want = np.array([[[float(j == i + k) for j in range(m + 1)] for k in range(2)]
                     for i in range(m)])
    np.testing.assert_allclose(identity, want, atol=1e-12)


def test_toom_cook_gives_the_tables_the_layers_were_checked_with():
    """`toom_cook` from the points gives, entry for entry, the hand-written matrices of
    F(2x2), F(3x3) and F(6x6) (the tables the layers were checked with), and F(7x7)'s
    with the points +-2 added: every input and output transform entry dyadic."""
    tables = {
        2: ([[1, 1, 0], [0, -1, 1]], [[1, 0], [-1, 1], [0, 1]],
            [[1, 1, 0], [0, 1, 0], [0, 1, 1]]),
        3: ([[1, 1, 1, 0], [0, 1, -1, 0], [0, 1, 1, 1]],
            [[-1, 0], [0.5, 0.5], [0.5, -0.5], [0, 1]],
            [[-1, 0, 1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, -1, 0, 1]]),
        6: ([[1, 1, 1, 1, 1, 1, 0], [0, 1, -1, 1 / 2, -1 / 2, 2, 0],
             [0, 1, 1, 1 / 4, 1 / 4, 4, 0], [0, 1, -1, 1 / 8, -1 / 8, 8, 0],
             [0, 1, 1, 1 / 16, 1 / 16, 16, 0], [0, 1, -1, 1 / 32, -1 / 32, 32, 1]],
            [[-2, 0], [-2 / 3, -2 / 3], [-2 / 9, 2 / 9], [16 / 9, 8 / 9],
             [16 / 15, -8 / 15], [2 / 45, 4 / 45], [0, 1]],
            [[-1 / 2, 1 / 4, 5 / 2, -5 / 4, -2, 1, 0], [0, 1 / 2, 1 / 4, -9 / 4, -1, 1, 0],
             [0, -1 / 2, 3 / 4, 7 / 4, -3, 1, 0], [0, 1, 3 / 2, -2, -3 / 2, 1, 0],
             [0, -1, 5 / 2, 0, -5 / 2, 1, 0], [0, 1 / 4, 0, -5 / 4, 0, 1, 0],
             [0, -1 / 2, 1 / 4, 5 / 2, -5 / 4, -2, 1]]),
    }
    for m, table in tables.items():
        for ours, theirs in zip(winograd._MATRICES[m], table, strict=True):
            np.testing.assert_array_equal(ours, np.array(theirs, np.float64))
    at, _, bt = winograd._MATRICES[7]
    for entries in (at, bt):  # dyadic: exact after scaling by a power of two
        np.testing.assert_array_equal(entries * 64, np.round(entries * 64))
    assert winograd.error_growth(7) == pytest.approx(391.16, abs=0.01)


def rounding_bound(m, scale):
    """A first-order bound on the float32 rounding of F(m x m, 2 x 2): eps x the
    transforms' growth (`winograd.error_growth`, 9 for m = 2 and 3, 215 for m = 6,
    391 for m = 7) x the largest |x| * |k| sum a result is made of (the direct
    convolution of the magnitudes)."""
    return np.finfo(np.float32).eps * winograd.error_growth(m) * float(jnp.max(scale))


def _grads(conv, x, kernel, cot):
    """d/dx and d/dkernel of sum(conv(x, kernel) * cot)."""
    return jax.grad(lambda x, k: jnp.sum(conv(x, k) * cot), argnums=(0, 1))(x, kernel)


@pytest.mark.parametrize("m", winograd.TILES)
@pytest.mark.parametrize("shape", [(2, 7, 7, 5), (3, 8, 6, 4), (2, 2, 10, 9, 3), (4, 2, 2, 6),
                                   (3, 7, 7, 64)])
def test_values_and_gradients_equal_the_direct_convolution(m, shape):
    """Within the rounding bound of every tile, on whole, padded and partly padded tiles."""
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(sum(shape) + m), 3)
    x = jax.random.normal(k1, shape)
    kernel = jax.random.normal(k2, (2, 2, shape[-1], 6))
    cot = jax.random.normal(k3, (*shape[:-3], shape[-3] - 1, shape[-2] - 1, 6))

    @jax.jit  # one program per case: op by op, the references take 3x as long to dispatch
    def compare(x, kernel, cot):
        ours = lambda x, k: winograd.conv2x2(x, k, m)  # noqa: E731
        ax, ak = jnp.abs(x), jnp.abs(kernel)
        return (ours(x, kernel), direct(x, kernel), direct(ax, ak), _grads(ours, x, kernel, cot),
                _grads(direct, x, kernel, cot), _grads(direct, ax, ak, jnp.abs(cot)))

    y, ref, value_scale, g_ours, g_theirs, g_scales = compare(x, kernel, cot)
    assert y.shape == (*shape[:-3], shape[-3] - 1, shape[-2] - 1, 6)
    np.testing.assert_allclose(y, ref, rtol=0, atol=rounding_bound(m, value_scale))
    for a, b, scale in zip(g_ours, g_theirs, g_scales, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=rounding_bound(m, scale))


def test_tile_for_picks_the_fewest_products():
    """(m + 1)^2 products per tile, padded tiles counted, ties to the smaller m: the
    authors' 7x7 input is one F(6x6) tile (49, not 4 x 16 = 64 for m = 3, 9 x 9 = 81 for
    m = 2 or one padded F(7x7) tile of 64); their 8x8 input one F(7x7) tile (64, not 144
    for m = 2 or 3 or 4 x 49 = 196 for m = 6); 5x5 is 4 tiles of m = 2 (36; m = 3 needs
    4 x 16 = 64, m = 6 one padded 49); 10x10 is 9 tiles of m = 3 (144; m = 6 and 7: 4 x 49
    = 196 and 4 x 64 = 256); 13x13 is 4 tiles of m = 6 (196) against 4 of m = 7 (256)."""
    assert winograd.tile_for((256, 7, 7, 64)) == 6
    assert winograd.tile_for((256, 8, 8, 32)) == 7
    assert winograd.tile_for((5, 5, 3)) == 2
    assert winograd.tile_for((2, 10, 10, 3)) == 3
    assert winograd.tile_for((13, 13, 3)) == 6
    assert winograd.tile_for((4, 4, 3)) == 3  # one tile of 16 (m = 2: 4 x 9 = 36)


def test_under_vmap_each_member_is_as_alone():
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(7), 3)
    x = jax.random.normal(k1, (3, 5, 7, 7, 4))
    kernels = jax.random.normal(k2, (3, 2, 2, 4, 8))
    cot = jax.random.normal(k3, (3, 5, 6, 6, 8))

    def member(x, k, c):
        return _grads(winograd.conv2x2, x, k, c)

    def magnitudes(x, k, c):  # the rounding bound's scale of each gradient
        return _grads(direct, jnp.abs(x), jnp.abs(k), jnp.abs(c))

    m = winograd.tile_for(x.shape[1:])
    assert m == 6
    batched = jax.jit(jax.vmap(member))(x, kernels, cot)
    member, magnitudes = jax.jit(member), jax.jit(magnitudes)  # alone: a program of its own
    for i in range(3):
        alone = member(x[i], kernels[i], cot[i])
        scales = magnitudes(x[i], kernels[i], cot[i])
        for a, b, scale in zip(batched, alone, scales, strict=True):
            # each within the bound of the exact gradient, so within twice it of the other
            np.testing.assert_allclose(a[i], b, rtol=0, atol=2 * rounding_bound(m, scale))


def test_blocks_are_the_output_in_block_layout():
    """`conv2x2_blocks` gives `conv2x2`'s output as (m, m, ..., th, tw, O) blocks, pixel
    (t m + a, u m + b) at [a, b, ..., t, u], and takes its gradient in that layout; under
    vmap too. Sides m does not divide are refused (the blocks would need cropping)."""
    m = 3
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(11), 3)
    x = jax.random.normal(k1, (2, 3, 7, 10, 4))  # output 6 x 9: 2 x 3 blocks of 3 x 3
    kernel = jax.random.normal(k2, (2, 2, 4, 5))
    y = jax.jit(winograd.conv2x2, static_argnums=2)(x, kernel, m)

    def to_blocks(y):  # (..., th m, tw m, O) -> (m, m, ..., th, tw, O)
        *lead, h, w, o = y.shape
        y = y.reshape(*lead, h // m, m, w // m, m, o)
        k = len(lead)
        return y.transpose(k + 1, k + 3, *range(k), k, k + 2, k + 4)

    blocks = jax.jit(winograd.conv2x2_blocks, static_argnums=2)(x, kernel, m)
    assert blocks.shape == (m, m, 2, 3, 2, 3, 5)
    np.testing.assert_allclose(blocks, to_blocks(y), rtol=1e-6, atol=1e-6)
    cot = jax.random.normal(k3, y.shape)

    def member(x, k, c):
        return jax.grad(lambda x, k: jnp.sum(winograd.conv2x2_blocks(x, k, m) * to_blocks(c)),
                        argnums=(0, 1))(x, k)

    batched = jax.jit(jax.vmap(member, in_axes=(0, None, 0)))(x, kernel, cot)
    member = jax.jit(member)
    ours = member(x, kernel, cot)
    theirs = jax.jit(_grads, static_argnums=0)(direct, x, kernel, cot)
    for a, b in zip(ours, theirs, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    for i in range(2):
        alone = member(x[i], kernel, cot[i])
        np.testing.assert_allclose(batched[0][i], alone[0], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="do not tile"):
        winograd.conv2x2_blocks(jnp.zeros((1, 8, 7, 4)), kernel, m)


def test_one_tile_blocks_and_their_gradient():
    """The authors' layer: a 7x7 input is one F(6x6) tile, whose backward pass has no
    overlap to fold; blocks (6, 6, ..., 1, 1, O), gradients as the direct convolution's."""
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(12), 3)
    x = jax.random.normal(k1, (4, 7, 7, 8))
    kernel = jax.random.normal(k2, (2, 2, 8, 5))
    cot = jax.random.normal(k3, (6, 6, 4, 1, 1, 5))
    ref_cot = cot[:, :, :, 0, 0].transpose(2, 0, 1, 3)

    @jax.jit
    def compare(x, kernel):
        ax, ak = jnp.abs(x), jnp.abs(kernel)
        return (winograd.conv2x2_blocks(x, kernel), direct(x, kernel), direct(ax, ak),
                _grads(winograd.conv2x2_blocks, x, kernel, cot),
                _grads(direct, x, kernel, ref_cot), _grads(direct, ax, ak, jnp.abs(ref_cot)))

    blocks, ref, value_scale, ours, theirs, scales = compare(x, kernel)
    assert blocks.shape == (6, 6, 4, 1, 1, 5)
    np.testing.assert_allclose(blocks[:, :, :, 0, 0].transpose(2, 0, 1, 3), ref,
                               rtol=0, atol=rounding_bound(6, value_scale))
    for a, b, scale in zip(ours, theirs, scales, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=rounding_bound(6, scale))


def test_unknown_tile_is_refused():
    with pytest.raises(ValueError, match="known tiles"):
        winograd.conv2x2(jnp.zeros((1, 4, 4, 1)), jnp.zeros((2, 2, 1, 1)), 5)


def test_divides_output():
    assert winograd.divides_output((9, 7, 7, 64))  # m = 6 by default
    assert winograd.divides_output((9, 7, 7, 64), m=3)
    assert winograd.divides_output((9, 8, 8, 64))  # m = 7 by default
    assert not winograd.divides_output((9, 8, 8, 64), m=6)
    assert not winograd.divides_output((9, 12, 12, 64))  # m = 6: 11 = 6 + 5
    assert winograd.divides_output((5, 5, 64), m=2)
    assert not winograd.divides_output((9, 9, 9, 64), m=6)
