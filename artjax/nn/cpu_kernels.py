"""The 2x2 convolutions as XLA:CPU runs them fastest: im2col products, the authors' first
layer with its pool folded into the products, and a dense layer that reads Winograd's block
layout. Each has the parameters and the value of the plain flax layers it replaces
(`nn.Conv`, `nn.max_pool`, `nn.Dense`), so checkpoints move freely between them; on the
CPU XLA's own convolutions for these small kernels run at a small fraction of its
matrix-product speed (benchmarks/RESULTS.md, "PPO")."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from artjax.nn import winograd
from artjax.nn.init import dense_init


class Conv2x2(nn.Module):
    """A 2x2, stride-1, VALID convolution computed as one matrix product: the four shifted
    views of the input are concatenated along channels (im2col) and multiplied by the kernel
    reshaped to (4 C, out). Same parameters (`kernel` (2, 2, C, out), `bias`), the same
    initialisation and the same result as `nn.Conv(out, (2, 2), padding="VALID")`; on the
    CPU, XLA's convolutions for these small kernels (the backward pass above all) run at a
    small fraction of its matrix-product speed.

    The product is taken on the patches flattened to 2-D, (N H W, 4 C) @ (4 C, out): with
    the 4-D patches as the operand, the kernel's gradient contracts over three axes at once,
    which XLA:CPU runs several times slower than the same sums as one 2-D product. The
    input gradient is left to autodiff (a product, then the four shifted views' gradients
    added back), which is faster than a hand-written "full" convolution of the padded
    gradient (benchmarks/RESULTS.md, "Things that did not pay").

    `algorithm="winograd"` computes the same convolution by `artjax.nn.winograd.conv2x2`
    (F(m x m, 2 x 2), m by `winograd.tile_for`: F(6x6, 2x2) on a 7x7 input, 2.94x fewer
    multiply-adds; its own backward pass); equal up to float32 rounding."""

    features: int
    algorithm: str = "im2col"
    blocks: bool = False  # Winograd only: the output in its block layout (`BlockDense`)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (2, 2, c, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        if self.algorithm == "winograd":
            conv = winograd.conv2x2_blocks if self.blocks else winograd.conv2x2
            return conv(x, kernel) + bias
        if self.algorithm != "im2col":
            raise ValueError(f"Conv2x2 algorithm {self.algorithm!r}: use 'im2col' or 'winograd'")
        patches = jnp.concatenate(
            [x[..., :-1, :-1, :], x[..., :-1, 1:, :], x[..., 1:, :-1, :], x[..., 1:, 1:, :]],
            axis=-1,
        )
        out = patches.reshape(-1, 4 * c) @ kernel.reshape(4 * c, self.features)
        return out.reshape((*patches.shape[:-1], self.features)) + bias


@jax.custom_vjp
def pooled_product(patches: tuple[jax.Array, ...], kernel: jax.Array) -> jax.Array:
    """`max_k patches[k] @ kernel` for a tuple of 2-D im2col patches (rows, K), one per
    pool offset, and a kernel (K, N): a convolution's output max-pooled over the offsets.

    Forward: one product per offset and an element-wise maximum of their outputs. As one
    product of the stacked patches and a max over its leading axis, XLA:CPU fuses the
    product with the max into one kernel that runs about 2x slower (the critic after each
    rollout and the actor at every rollout step run this forward pass alone).
    Backward: the gradient goes to the first maximal offset (as `nn.max_pool`'s and
    torch's pooling gradients do), by a chain of selects, instead of jnp's even split
    among ties (an equality mask, its count and a division over the whole input); the
    kernel's gradient is one product, `patches^T g`, shaped (K, N): autodiff of the plain
    product under `vmap` (how every run calls the network: over seeds) gives XLA:CPU the
    (N, K) product `g^T patches` instead, which for the first layer (K = 12, N = 32) runs
    about 2x slower on one core."""
    return _pooled_product_fwd(patches, kernel)[0]


def _pooled_product_fwd(patches, kernel):
    outs = [p @ kernel for p in patches]
    y = outs[0]
    for o in outs[1:]:
        y = jnp.maximum(y, o)
    return y, (patches, kernel, outs, y)


def _pooled_product_bwd(res, dy):
    patches, kernel, outs, y = res
    taken = jnp.zeros(y.shape, bool)
    parts = []
    for o in outs:
        win = (o == y) & ~taken
        taken = taken | win
        parts.append(jnp.where(win, dy, jnp.zeros_like(dy)))
    g = jnp.concatenate(parts)
    stacked = jnp.concatenate(patches)
    dpatches = jnp.split(g @ kernel.T, len(patches))
    return tuple(dpatches), stacked.T @ g


pooled_product.defvjp(_pooled_product_fwd, _pooled_product_bwd)


class Conv2x2ReLUPool(nn.Module):
    """A 2x2 convolution, ReLU and 2x2 stride-2 max-pool in one: the authors' CNN's first
    layer, with the parameters of `Conv2x2` (`kernel` (2, 2, C, out), `bias`) and the value
    of `nn.max_pool(nn.relu(nn.Conv(out, (2, 2), padding="VALID")(x)), (2, 2), (2, 2))`.

    Computed so that nothing runs on the pool's 6-D (..., H/2, 2, W/2, 2, C) view: the
    im2col patches are gathered separately for each of the four pool offsets, one product
    each, and the pool is their element-wise maximum (`pooled_product`), taken before the
    bias and the ReLU (both monotone, so the order does not change the value). With the
    pool as a reshape and a max after the ReLU, the ReLU, the max and their gradients on
    the 6-D view cost about as much as the layer's products (XLA:CPU's element-wise loops
    over high-rank broadcast shapes are slow), jnp's max gradient (an equality mask, its
    count and a division) about half of it. Where several entries of a window tie for the
    maximum the gradient goes to the first in (row, column) order, as `nn.max_pool`'s
    does. The convolution's outputs in an odd last row or column, which the pool drops,
    are not computed."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        *lead, h, w, c = x.shape
        h2, w2 = (h - 1) // 2, (w - 1) // 2
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (2, 2, c, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))

        def tap(r, s):  # x[..., 2p + r, 2q + s, :] for p < h2, q < w2
            return x[..., r : r + 2 * h2 - 1 : 2, s : s + 2 * w2 - 1 : 2, :]

        offsets = [
            jnp.concatenate([tap(i, j), tap(i, j + 1), tap(i + 1, j), tap(i + 1, j + 1)], axis=-1)
            for i in (0, 1) for j in (0, 1)
        ]
        patches = tuple(o.reshape(-1, 4 * c) for o in offsets)
        out = pooled_product(patches, kernel.reshape(4 * c, self.features))
        out = nn.relu(out + bias)
        return out.reshape(*lead, h2, w2, self.features)


class BlockDense(nn.Module):
    """The flatten of a convolution's (..., H, W, O) output and a dense layer on it, read
    from the output in Winograd's block layout (`winograd.conv2x2_blocks`: (m, m, ...,
    th, tw, O), pixel (t m + a, u m + b) at [a, b, ..., t, u]) without putting the blocks
    back in place. Same parameters as `nn.Dense` on the flattened (H, W, O) output
    (`kernel` (H W O, features), `bias`), the same initialisation and value: the kernel's
    rows are permuted to the block order (a gather of the parameters, not of the
    activations) and the product is taken per block position, m^2 batched products whose
    sum is the layer (so the gradient reaches the convolution in block layout too)."""

    features: int
    scale: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        ma, mb, *lead, th, tw, o = x.shape
        kernel = self.param("kernel", dense_init(self.scale),
                            (th * ma * tw * mb * o, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        per_block = kernel.reshape(th, ma, tw, mb, o, self.features).transpose(1, 3, 0, 2, 4, 5)
        per_block = per_block.reshape(ma * mb, th * tw * o, self.features)
        rows = x.reshape(ma * mb, -1, th * tw * o)
        y = jax.lax.dot_general(rows, per_block, (((2,), (1,)), ((0,), (0,)))).sum(axis=0)
        return y.reshape(*lead, self.features) + bias
