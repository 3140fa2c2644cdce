"""2x2 convolutions by Winograd's minimal filtering, F(m x m, 2 x 2), with a hand-written VJP.

A 2x2, stride-1, VALID convolution computes each m x m block of outputs from the (m+1) x
(m+1) block of inputs under it. Winograd's algorithm does that with (m+1)^2 products per
input/output channel pair instead of 4 m^2: the input tile and the kernel are carried
into a transformed domain by fixed matrices of small rationals (`_BT`, `_G`), multiplied
pointwise there (for many channels: one matrix product per transformed point over the
channels), and carried back (`_AT`). For m = 3 that is 16 products for 9 outputs instead
of 36, 2.25x fewer multiply-adds; for m = 6, 49 for 36 instead of 144, 2.94x fewer; for
m = 7, 64 for 49 instead of 196, 3.06x fewer. The matrices come from each tile's
Toom-Cook points (`POINTS`, `toom_cook`); the transforms are sums of scaled slices.

Why here: in the authors' 32-64-128 CNN the last convolution (7x7x64 -> 6x6x128) is
about 70% of the network's arithmetic and the second (8x8x32 -> 7x7x64) most of the rest,
and PPO's update runs them forward and backward 128 times an update. The backward pass
is written by hand (`jax.custom_vjp`) because autodiff through the overlapping strided
tiles produces scatter-like pads that run several times slower than the forward pass:
here the kernel's gradient is a product in the transformed domain (the saved input tiles
against the output gradient carried in by the output transform's adjoint) and the
input's gradient is the input transform's adjoint applied to the products' other
gradient, the tiles' overlap folded back by shifted pads.

The result equals the direct convolution up to float32 rounding: relative differences of
about 1e-6 for m = 2 and 3 (points 0, -1 and infinity; 0, +-1 and infinity: every
transform entry is 0, +-1 or +-1/2, exact in binary) and about 1e-5 for m = 6 (points 0,
+-1, +-1/2, 2 and infinity: the input and output transforms are still exact dyadic
rationals, AT's up to 32, and the kernel transform's entries such as 2/45 round once, on
the kernel) and m = 7 (-2 added: AT's entries up to 64); `error_growth` is the bound's
factor per tile (9, 9, 215 and 391).
`tile_for` picks the tile with the fewest products for a shape: m = 6 for the authors'
7x7 input, one tile and 49 products per channel pair instead of four tiles of 16 (1.31x
fewer), and no overlapping tiles to fold back in the backward pass; m = 7 for their 8x8
input, one tile of 64 instead of nine of 16 (benchmarks/RESULTS.md, "PPO").
"""

from __future__ import annotations

from fractions import Fraction
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np


def toom_cook(points: tuple[Fraction, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F(m, 2)'s matrices (AT (m, n), G (n, 2), BT (n, n), n = m + 1) from its m finite
    Toom-Cook points and infinity, such that y = AT @ ((G @ g) * (BT @ d)) computes
    y_i = d_i g_0 + d_{i+1} g_1, i < m, exactly: AT's columns are the points' powers, G's
    rows the kernel polynomial's value at each point over prod_{q != p} (a_p - a_q), BT's
    rows the coefficients of prod_{q != p} (x - a_q); infinity's column, row and row pick
    the leading coefficients. Computed in exact fractions and stored as float64 (every
    entry is a dyadic or small rational; the tests check the identity)."""
    m = len(points)
    n = m + 1

    def poly(roots):  # coefficients, lowest first, of prod (x - r)
        out = [Fraction(1)]
        for r in roots:  # times (x - r): c_k <- c_{k-1} - r c_k
            out = [low - r * c
                   for c, low in zip([*out, Fraction(0)], [Fraction(0), *out], strict=True)]
        return out

    at = np.zeros((m, n))
    g = np.zeros((n, 2))
    bt = np.zeros((n, n))
    for p, a in enumerate(points):
        others = [b for q, b in enumerate(points) if q != p]
        den = Fraction(1)
        for b in others:
            den *= a - b
        at[:, p] = [float(a**i) for i in range(m)]
        g[p] = [float(1 / den), float(a / den)]
        bt[p, :m] = [float(c) for c in poly(others)]
    at[m - 1, m] = 1.0
    g[m] = [0.0, 1.0]
    bt[m] = [float(c) for c in poly(points)]
    return at, g, bt


_HALF = Fraction(1, 2)
# each tile's finite points (and infinity): 0 and +-1 first, then +-1/2 and +-2, which keep
# every input and output transform entry a dyadic rational (exact in binary)
POINTS = {
    2: (Fraction(0), Fraction(-1)),
    3: (Fraction(0), Fraction(1), Fraction(-1)),
    6: (Fraction(0), Fraction(1), Fraction(-1), _HALF, -_HALF, Fraction(2)),
    7: (Fraction(0), Fraction(1), Fraction(-1), _HALF, -_HALF, Fraction(2), Fraction(-2)),
}
_MATRICES = {m: toom_cook(points) for m, points in POINTS.items()}
TILES = tuple(_MATRICES)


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


def _pass(coefs: np.ndarray, x: jax.Array, axis: int) -> jax.Array:
    """One separable pass of a 2-D transform: along `axis` of `x`, output r is
    `_lincomb(coefs[r], x's slices along axis)`, stacked back at `axis`. A 2-D transform is
    two passes, each written as one array: built as n x n separately stacked entries
    instead, XLA:CPU fuses every entry's whole chain of sums into one concatenation and
    recomputes the first pass per entry (the m = 6 output transform over 30x slower)."""
    terms = [jax.lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])]
    return jnp.stack([_lincomb(row, terms) for row in coefs], axis=axis)


def error_growth(m: int) -> float:
    """How much F(m x m, 2 x 2) can grow float32 rounding against a direct convolution:
    the square (one factor per side) of max_i sum_p |AT[i, p]| (|G[p, 0]| + |G[p, 1]|)
    sum_j |BT[p, j]|, the largest magnitude an output's products and transforms are made
    of per unit of the input's and kernel's magnitudes. 9 for m = 2 and 3, 215 for m = 6,
    391 for m = 7; the tests bound the measured error by eps x this x the magnitudes'
    direct convolution."""
    at, g, bt = _MATRICES[_tile(m, ())]
    side = (np.abs(at) @ (np.abs(g).sum(1)[:, None] * np.abs(bt))).max()
    return float(side**2)


def products(shape: tuple[int, ...], m: int) -> int:
    """The products per input/output channel pair F(m x m, 2 x 2) runs on an input shaped
    (..., H, W, C): (m + 1)^2 per tile, padded tiles included (direct: 4 per output)."""
    th, tw = _grid(shape[-3], shape[-2], m)
    return th * tw * (m + 1) ** 2


def tile_for(shape: tuple[int, ...]) -> int:
    """The tile m (of `TILES`) with the fewest `products` for an input shaped (..., H, W,
    C); ties go to the smaller m (less rounding)."""
    return min(TILES, key=lambda m: (products(shape, m), m))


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
    # the tiles' rows, then their columns: (n, n, *lead, th, tw, C), strided windows
    rows = jnp.stack([x[..., v : v + m * (th - 1) + 1 : m, :, :] for v in range(n)])
    rows = _pass(bt, rows, 0)
    tiles = jnp.stack([rows[..., v : v + m * (tw - 1) + 1 : m, :] for v in range(n)], axis=1)
    return _pass(bt, tiles, 1).reshape(n * n, -1, c)


def _kernel_points(kernel: jax.Array, m: int) -> jax.Array:
    """(2, 2, C, O) -> (n*n, C, O): G g G^T for every channel pair, as two `_pass`es (sums
    of the (C, O) taps), not an einsum: XLA:CPU runs the einsum as a product with a (.., 2)-
    shaped side, far below its matrix-product speed, and with PPO's minibatch taken in
    parts (`ppo.minibatch_gradient`) it runs once a part (twice: the backward pass builds
    the swapped-channel points too). Passes are also cheaper than n*n separately stacked
    double sums."""
    _, g, _ = _MATRICES[m]
    n = m + 1
    c, o = kernel.shape[-2:]
    return _pass(g, _pass(g, kernel, 0), 1).reshape(n * n, c, o)


def _kernel_points_adjoint(du: jax.Array, m: int) -> jax.Array:
    """(n, n, C, O) -> (2, 2, C, O): G^T du G, the adjoint of `_kernel_points`, as two
    `_pass`es. Written as nested `_lincomb`s (each of the four outputs a sum over the n x n
    points), XLA:CPU fuses the whole chain into one loop about 5x slower than the two
    passes."""
    _, g, _ = _MATRICES[m]
    return _pass(g.T, _pass(g.T, du, 0), 1)


def _untile(y: jax.Array, lead: list[int], th: int, tw: int, h: int, w: int) -> jax.Array:
    """(ma, mb, *lead, th, tw, O) -> (*lead, h, w, O): blocks back in place, cropped."""
    ma, mb = y.shape[:2]
    k = len(lead)
    perm = [*range(2, 2 + k), 2 + k, 0, 3 + k, 1, 4 + k]
    out = y.transpose(perm).reshape(*lead, th * ma, tw * mb, y.shape[-1])
    return out[..., :h, :w, :]


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def conv2x2(x: jax.Array, kernel: jax.Array, m: int | None = None) -> jax.Array:
    """VALID 2x2 stride-1 convolution of `x` (..., H, W, C) with `kernel` (2, 2, C, O)
    by F(m x m, 2 x 2), m = `tile_for(x.shape)` unless given; (..., H-1, W-1, O), no bias.
    Sides that m does not divide are zero-padded up to whole tiles (the padded outputs
    are computed and dropped)."""
    return _forward(x, kernel, m)[0]


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def conv2x2_blocks(x: jax.Array, kernel: jax.Array, m: int | None = None) -> jax.Array:
    """`conv2x2` with the output left in the algorithm's block layout, (m, m, *lead, th,
    tw, O): `blocks[a, b, ..., t, u, :]` is output pixel (t m + a, u m + b), for inputs
    whose output m divides (`divides_output`). Putting the blocks back in place is a
    transpose of the layer's whole output (forward) and of its gradient (backward),
    which XLA:CPU ran at a fraction of memory speed; a consumer that reads the blocks as
    they are (`cpu_kernels.BlockDense`: the flatten and first dense layer after the
    authors' CNN) skips both."""
    return _forward_whole_blocks(x, kernel, m)[0]


def _tile(m: int | None, shape: tuple[int, ...]) -> int:
    m = tile_for(shape) if m is None else m
    if m not in _MATRICES:
        raise ValueError(f"Winograd tile m={m}: known tiles are {TILES}")
    return m


def _forward_whole_blocks(x, kernel, m):
    m = _tile(m, x.shape)
    if not divides_output(x.shape, m):
        raise ValueError(f"conv2x2_blocks: an input shaped {x.shape} gives an output that "
                         f"{m} x {m} blocks do not tile; use conv2x2")
    return _forward_blocks(x, kernel, m)


def _forward(x, kernel, m):
    m = _tile(m, x.shape)
    *lead, h, w, _ = x.shape
    th, tw = _grid(h, w, m)
    y, res = _forward_blocks(x, kernel, m)
    return _untile(y, lead, th, tw, h - 1, w - 1), res


def _forward_blocks(x, kernel, m):
    at, _, _ = _MATRICES[m]
    n = m + 1
    *lead, h, w, _ = x.shape
    th, tw = _grid(h, w, m)
    v = _input_tiles(x, m)
    u = _kernel_points(kernel, m)
    prod = jnp.einsum("pbc,pco->pbo", v, u).reshape(n, n, *lead, th, tw, kernel.shape[-1])
    y = _pass(at, _pass(at, prod, 0), 1)
    # the kernel, not u, for the backward pass: it takes u with its channel axes swapped
    return y, (v, kernel, x.shape)


def _backward(m, residuals, dy):
    _, _, x_shape = residuals
    m = _tile(m, x_shape)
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
    v, kernel, x_shape = residuals
    m = _tile(m, x_shape)
    at, _, bt = _MATRICES[m]
    n = m + 1
    *lead, h, w, c = x_shape
    o = blocks.shape[-1]
    th, tw = _grid(h, w, m)
    k = len(lead)
    # the output transform's adjoint: AT^T dY AT in every tile
    dprod = _pass(at.T, _pass(at.T, blocks, 0), 1).reshape(n * n, -1, o)
    du = jnp.einsum("pbc,pbo->pco", v, dprod).reshape(n, n, c, o)
    dkernel = _kernel_points_adjoint(du, m)
    # u's channel axes swapped, built from the kernel's four taps swapped (C x O each)
    # rather than a transpose of u's n*n points: contracting u's minor axis, XLA:CPU
    # would copy u into that layout first
    u_t = _kernel_points(jnp.swapaxes(kernel, -1, -2), m)
    dv = jnp.einsum("pbo,poc->pbc", dprod, u_t).reshape(n, n, *lead, th, tw, c)
    # the input transform's adjoint: BT^T dV BT per tile, then the tiles' shared last
    # row/column folded onto the next tile's first (shifted pads on the tile grid)
    dtile = _pass(bt.T, _pass(bt.T, dv, 0), 1)

    if th == 1 and tw == 1:  # one tile covers the input: nothing overlaps, nothing to fold
        return _untile(dtile, lead, 1, 1, h, w), dkernel

    def shifted(a, dt, ds):  # a[t - dt, s - ds] on a (th + 1, tw + 1) tile grid
        return jnp.pad(a, [(0, 0)] * k + [(dt, 1 - dt), (ds, 1 - ds), (0, 0)])

    folded = []
    for i in range(m):
        row = []
        for j in range(m):
            e = shifted(dtile[i, j], 0, 0)
            if i == 0:
                e = e + shifted(dtile[m, j], 1, 0)
            if j == 0:
                e = e + shifted(dtile[i, m], 0, 1)
            if i == 0 and j == 0:
                e = e + shifted(dtile[m, m], 1, 1)
            row.append(e)
        folded.append(jnp.stack(row))
    dx = _untile(jnp.stack(folded), lead, th + 1, tw + 1, h, w)
    return dx, dkernel


conv2x2.defvjp(_forward, _backward)
conv2x2_blocks.defvjp(_forward_whole_blocks, _backward_blocks)


def divides_output(shape: tuple[int, ...], m: int | None = None) -> bool:
    """Whether an input of `shape` (..., H, W, C) gives an output tiled by m x m blocks
    exactly (no padded tiles); m = `tile_for(shape)` unless given."""
    h, w = shape[-3], shape[-2]
    m = _tile(m, shape)
    return (h - 1) % m == 0 and (w - 1) % m == 0
