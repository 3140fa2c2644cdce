"""2x2 convolutions by Winograd's minimal filtering, F(m x m, 2 x 2), with a hand-written VJP.

A 2x2, stride-1, VALID convolution computes each m x m block of outputs from the (m+1) x
(m+1) block of inputs under it. Winograd's algorithm does that with (m+1)^2 products per
input/output channel pair instead of 4 m^2: the input tile and the kernel are carried
into a transformed domain by fixed matrices of small rationals (`_BT`, `_G`), multiplied
pointwise there (for many channels: one matrix product per transformed point over the
channels), and carried back (`_AT`). For m = 3 that is 16 products for 9 outputs instead
of 36, 2.25x fewer multiply-adds; the transforms are additions.

Why here: in the authors' 32-64-128 CNN the last convolution (7x7x64 -> 6x6x128) is
about 70% of the network's arithmetic, and PPO's update runs it forward and backward
128 times an update. The backward pass is written by hand (`jax.custom_vjp`) because
autodiff through the overlapping strided tiles produced scatter-like pads that ran
several times slower than the forward pass: here the kernel's gradient is a product in
the transformed domain (the saved input tiles against the output gradient carried in by
the output transform's adjoint) and the input's gradient is the input transform's
adjoint applied to the products' other gradient, the tiles' overlap folded back by
shifted pads.

The result equals the direct convolution up to float32 rounding (the transforms' entries
are 0, +-1 and +-1/2, exact in binary): relative differences of about 1e-6 measured
against `Conv2x2`'s im2col product. Points 0, +-1 and infinity (m = 3) or 0, -1 and
infinity (m = 2): larger m needs points such as +-2 and 1/2 whose powers grow the
rounding error.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

# y = AT @ ((G @ g) * (BT @ d)) computes y_i = d_i g_0 + d_{i+1} g_1, i < m, exactly.
_MATRICES = {
    2: (  # points 0, -1, infinity
        np.array([[1, 1, 0], [0, -1, 1]], np.float64),
        np.array([[1, 0], [-1, 1], [0, 1]], np.float64),
        np.array([[1, 1, 0], [0, 1, 0], [0, 1, 1]], np.float64),
    ),
    3: (  # points 0, 1, -1, infinity
        np.array([[1, 1, 1, 0], [0, 1, -1, 0], [0, 1, 1, 1]], np.float64),
        np.array([[-1, 0], [0.5, 0.5], [0.5, -0.5], [0, 1]], np.float64),
        np.array([[-1, 0, 1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, -1, 0, 1]], np.float64),
    ),
}
TILES = tuple(_MATRICES)
DEFAULT_TILE = 3


def _lincomb(coefs: np.ndarray, terms: list[jax.Array]) -> jax.Array:
    """sum_i coefs[i] * terms[i], skipping zeros and multiplying only where |c| != 1."""
    out = None
    for c, t in zip(coefs, terms, strict=True):
        if c == 0:
            continue
        t = t if c == 1 else (-t if c == -1 else t * np.float32(c))
        out = t if out is None else out + t
    if out is None:
        raise AssertionError("a transform row of zeros")
    return out


def _grid(h: int, w: int, m: int) -> tuple[int, int]:
    """Tiles along each side for an h x w input (output (h-1) x (w-1), padded up to m's)."""
    return -(-(h - 1) // m), -(-(w - 1) // m)


def _input_tiles(x: jax.Array, m: int) -> jax.Array:
    """(..., H, W, C) -> (n*n, B, C): BT d BT^T of every tile, n = m + 1, B = lead x tiles."""
    _, _, bt = _MATRICES[m]
    n = m + 1
    *lead, h, w, c = x.shape
    th, tw = _grid(h, w, m)
    pad = [(0, 0)] * len(lead) + [(0, th * m + 1 - h), (0, tw * m + 1 - w), (0, 0)]
    x = jnp.pad(x, pad)
    rows = [x[..., v : v + m * (th - 1) + 1 : m, :, :] for v in range(n)]
    rows = [_lincomb(bt[u], rows) for u in range(n)]
    tiles = []
    for r in rows:
        cols = [r[..., v : v + m * (tw - 1) + 1 : m, :] for v in range(n)]
        tiles += [_lincomb(bt[u], cols) for u in range(n)]
    return jnp.stack(tiles).reshape(n * n, -1, c)


def _kernel_points(kernel: jax.Array, m: int) -> jax.Array:
    """(2, 2, C, O) -> (n*n, C, O): G g G^T for every channel pair. As sums of the four
    (C, O) taps (`_lincomb`), not an einsum: XLA:CPU ran the einsum as a product with a
    (.., 2)-shaped side at a few GFLOP/s, and with PPO's minibatch taken in parts
    (`ppo.minibatch_gradient`) it runs once a part."""
    _, g, _ = _MATRICES[m]
    n = m + 1
    c, o = kernel.shape[-2:]
    rows = [[_lincomb(g[a], [kernel[0, ll], kernel[1, ll]]) for ll in range(2)]
            for a in range(n)]
    return jnp.stack([_lincomb(g[b], rows[a]) for a in range(n) for b in range(n)]).reshape(
        n * n, c, o)


def _kernel_points_adjoint(du: jax.Array, m: int) -> jax.Array:
    """(n, n, C, O) -> (2, 2, C, O): G^T du G, the adjoint of `_kernel_points`."""
    _, g, _ = _MATRICES[m]
    n = m + 1
    rows = [[_lincomb(g[:, k], [du[a, b] for a in range(n)]) for b in range(n)]
            for k in range(2)]
    return jnp.stack([jnp.stack([_lincomb(g[:, ll], rows[k]) for ll in range(2)])
                      for k in range(2)])


def _untile(y: jax.Array, lead: list[int], th: int, tw: int, h: int, w: int) -> jax.Array:
    """(ma, mb, *lead, th, tw, O) -> (*lead, h, w, O): blocks back in place, cropped."""
    ma, mb = y.shape[:2]
    k = len(lead)
    perm = [*range(2, 2 + k), 2 + k, 0, 3 + k, 1, 4 + k]
    out = y.transpose(perm).reshape(*lead, th * ma, tw * mb, y.shape[-1])
    return out[..., :h, :w, :]


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def conv2x2(x: jax.Array, kernel: jax.Array, m: int = DEFAULT_TILE) -> jax.Array:
    """VALID 2x2 stride-1 convolution of `x` (..., H, W, C) with `kernel` (2, 2, C, O)
    by F(m x m, 2 x 2); (..., H-1, W-1, O), no bias. Sides that m does not divide are
    zero-padded up to whole tiles (the padded outputs are computed and dropped)."""
    return _forward(x, kernel, m)[0]


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def conv2x2_blocks(x: jax.Array, kernel: jax.Array, m: int = DEFAULT_TILE) -> jax.Array:
    """`conv2x2` with the output left in the algorithm's block layout, (m, m, *lead, th,
    tw, O): `blocks[a, b, ..., t, u, :]` is output pixel (t m + a, u m + b), for inputs
    whose output m divides (`divides_output`). Putting the blocks back in place is a
    transpose of the layer's whole output (forward) and of its gradient (backward),
    which XLA:CPU ran at a fraction of memory speed; a consumer that reads the blocks as
    they are (`networks.BlockDense`: the flatten and first dense layer after the
    authors' CNN) skips both."""
    return _forward_whole_blocks(x, kernel, m)[0]


def _forward_whole_blocks(x, kernel, m):
    if not divides_output(x.shape, m):
        raise ValueError(f"conv2x2_blocks: an input shaped {x.shape} gives an output that "
                         f"{m} x {m} blocks do not tile; use conv2x2")
    return _forward_blocks(x, kernel, m)


def _forward(x, kernel, m):
    *lead, h, w, _ = x.shape
    th, tw = _grid(h, w, m)
    y, res = _forward_blocks(x, kernel, m)
    return _untile(y, lead, th, tw, h - 1, w - 1), res


def _forward_blocks(x, kernel, m):
    if m not in _MATRICES:
        raise ValueError(f"Winograd tile m={m}: known tiles are {TILES}")
    at, _, _ = _MATRICES[m]
    n = m + 1
    *lead, h, w, _ = x.shape
    th, tw = _grid(h, w, m)
    v = _input_tiles(x, m)
    u = _kernel_points(kernel, m)
    prod = jnp.einsum("pbc,pco->pbo", v, u).reshape(n, n, *lead, th, tw, kernel.shape[-1])
    half = [_lincomb(at[a], [prod[i] for i in range(n)]) for a in range(m)]
    y = jnp.stack([jnp.stack([_lincomb(at[b], [r[j] for j in range(n)]) for b in range(m)])
                   for r in half])
    return y, (v, u, x.shape)


def _backward(m, residuals, dy):
    _, _, x_shape = residuals
    *lead, h, w, _ = x_shape
    o = dy.shape[-1]
    th, tw = _grid(h, w, m)
    k = len(lead)
    # dy in blocks: (m, m, *lead, th, tw, O), padded outputs get zero gradient
    blocks = jnp.pad(dy, [(0, 0)] * k + [(0, th * m - (h - 1)), (0, tw * m - (w - 1)), (0, 0)])
    blocks = blocks.reshape(*lead, th, m, tw, m, o).transpose(
        [k + 1, k + 3, *range(k), k, k + 2, k + 4])
    return _backward_blocks(m, residuals, blocks)


def _backward_blocks(m, residuals, blocks):
    v, u, x_shape = residuals
    at, _, bt = _MATRICES[m]
    n = m + 1
    *lead, h, w, c = x_shape
    o = blocks.shape[-1]
    th, tw = _grid(h, w, m)
    k = len(lead)
    # the output transform's adjoint: AT^T dY AT in every tile
    rows = [_lincomb(at[:, i], [blocks[a] for a in range(m)]) for i in range(n)]
    dprod = jnp.stack([jnp.stack([_lincomb(at[:, j], [r[b] for b in range(m)]) for j in range(n)])
                       for r in rows]).reshape(n * n, -1, o)
    du = jnp.einsum("pbc,pbo->pco", v, dprod).reshape(n, n, c, o)
    dkernel = _kernel_points_adjoint(du, m)
    dv = jnp.einsum("pbo,pco->pbc", dprod, u).reshape(n, n, *lead, th, tw, c)
    # the input transform's adjoint: BT^T dV BT per tile, then the tiles' shared last
    # row/column folded onto the next tile's first (shifted pads on the tile grid)
    rows = [_lincomb(bt[:, i], [dv[a] for a in range(n)]) for i in range(n)]
    dtile = [[_lincomb(bt[:, j], [r[b] for b in range(n)]) for j in range(n)] for r in rows]

    def shifted(a, dt, ds):  # a[t - dt, s - ds] on a (th + 1, tw + 1) tile grid
        return jnp.pad(a, [(0, 0)] * k + [(dt, 1 - dt), (ds, 1 - ds), (0, 0)])

    folded = []
    for i in range(m):
        row = []
        for j in range(m):
            e = shifted(dtile[i][j], 0, 0)
            if i == 0:
                e = e + shifted(dtile[m][j], 1, 0)
            if j == 0:
                e = e + shifted(dtile[i][m], 0, 1)
            if i == 0 and j == 0:
                e = e + shifted(dtile[m][m], 1, 1)
            row.append(e)
        folded.append(jnp.stack(row))
    dx = _untile(jnp.stack(folded), lead, th + 1, tw + 1, h, w)
    return dx, dkernel


conv2x2.defvjp(_forward, _backward)
conv2x2_blocks.defvjp(_forward_whole_blocks, _backward_blocks)


def divides_output(shape: tuple[int, ...], m: int = DEFAULT_TILE) -> bool:
    """Whether an input of `shape` (..., H, W, C) gives an output tiled by m x m blocks
    exactly (no padded tiles)."""
    h, w = shape[-3], shape[-2]
    return (h - 1) % m == 0 and (w - 1) % m == 0
