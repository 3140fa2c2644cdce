"""The one seam between a network's convolutions and the kernels that compute them.

`conv_stack(cfg, x)` runs a tower's 2x2 convolutions and tells the tower which dense layer
reads their output. `conv_algorithm` picks the kernels: on the CPU the im2col and Winograd
kernels of `cpu_kernels` (chosen from thresholds measured there), on other backends XLA's
own convolutions (`nn.Conv`, `nn.max_pool`), unless `NetworkConfig.conv_algorithm` names
one. Every choice has the same parameters (`Conv_i`, `Dense_0`) and the same value up to
float32 rounding.
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax

from artjax.config import NetworkConfig
from artjax.nn import winograd
from artjax.nn.cpu_kernels import BlockDense, Conv2x2, Conv2x2ReLUPool
from artjax.nn.init import dense

CONV_KINDS = ("cnn", "authors_cnn")  # the network kinds that start with convolutions
XLA = "xla"  # `auto` off the CPU: XLA's own convolution (not a `conv_algorithm` option)


def pooled_layer(cfg: NetworkConfig, index: int) -> bool:
    """Whether convolution `index` is the authors' CNN's first layer, which pools its
    output (`Conv2x2ReLUPool`, always the im2col product)."""
    return cfg.kind == "authors_cnn" and index == 0


# per tile m, the input channels from which Winograd is faster than im2col on the CPU
# (`conv_algorithm="auto"`; benchmarks/RESULTS.md, "PPO"); m = 2 never is
WINOGRAD_MIN_CHANNELS = {3: 64, 6: 64, 7: 32}


def conv_algorithm(cfg: NetworkConfig, in_shape: tuple[int, ...]) -> str:
    """The algorithm `cfg.conv_algorithm` gives a 2x2 convolution of an input shaped
    `in_shape` (..., H, W, C): `auto` takes XLA's own convolution off the CPU; on the CPU
    it picks Winograd only where it measured faster than im2col (benchmarks/RESULTS.md,
    "PPO"): whole output tiles of
    `winograd.tile_for`'s m and at least `WINOGRAD_MIN_CHANNELS[m]` input channels: the
    authors' CNN's 7x7x64 -> 6x6x128 layer (one tile of m = 6) and 8x8x32 -> 7x7x64 layer
    (one tile of m = 7). Its 17x17x3 layer stays im2col (3 channels: the transforms cost
    more than the products), as do padded tiles (the 8x8x32 layer as m = 2 or 3 is on par
    or slower) and m = 2 (never faster)."""
    if cfg.conv_algorithm != "auto":
        return cfg.conv_algorithm
    if jax.default_backend() != "cpu":
        return XLA
    m = winograd.tile_for(in_shape)
    wide = in_shape[-1] >= WINOGRAD_MIN_CHANNELS.get(m, float("inf"))
    return "winograd" if wide and winograd.divides_output(in_shape) else "im2col"


AUTHORS_CHANNELS = (32, 64, 128)  # the authors' CNN's convolutions


def conv_channels(cfg: NetworkConfig) -> tuple[int, ...]:
    """The output channels of a tower's 2x2 convolutions (none for the dense kinds)."""
    if cfg.kind not in CONV_KINDS:
        return ()
    return AUTHORS_CHANNELS if cfg.kind == "authors_cnn" else cfg.conv_channels


def conv_layers(cfg: NetworkConfig, obs_shape: tuple[int, ...]) -> list[dict]:
    """A tower's convolutions on observations shaped `obs_shape` (H, W, C), in order: each
    one's `input` (H, W, C), `out` channels, whether it is the `pooled` first layer and
    the `algorithm` it runs (`conv_algorithm`; the pooled layer always im2col)."""
    channels = conv_channels(cfg)
    if not channels:  # the dense kinds, on observations of any rank
        return []
    layers, (h, w, c) = [], obs_shape
    for i, out in enumerate(channels):
        pooled = pooled_layer(cfg, i)
        algorithm = conv_algorithm(cfg, (h, w, c))
        if pooled and algorithm != XLA:
            algorithm = "im2col"
        layers.append({"input": (h, w, c), "out": out, "pooled": pooled,
                       "algorithm": algorithm})
        h, w, c = h - 1, w - 1, out
        if pooled:
            h, w = h // 2, w // 2
    return layers




def conv_stack(cfg: NetworkConfig, x: jax.Array) -> tuple[jax.Array, Callable[..., nn.Module]]:
    """A tower's convolutions (each with its ReLU; the authors' first layer pooled) on `x`
    (..., H, W, C), called inside the tower's compact method so the layers are its own
    `Conv_i`. Returns the output, flattened to (..., features) unless the last layer left
    it in Winograd's block layout, and the constructor of the dense layer that reads it
    (`dense`, or `BlockDense` for the block layout), called as `(features, scale, name)`."""
    channels = conv_channels(cfg)
    in_blocks = False
    for i, c in enumerate(channels):
        algorithm = conv_algorithm(cfg, x.shape)
        if algorithm == XLA:
            x = nn.relu(nn.Conv(c, (2, 2), padding="VALID", name=f"Conv_{i}")(x))
            if pooled_layer(cfg, i):
                x = nn.max_pool(x, (2, 2), (2, 2))
            continue
        if pooled_layer(cfg, i):
            x = Conv2x2ReLUPool(c, name=f"Conv_{i}")(x)
            continue
        # the last convolution by Winograd hands its blocks to the dense layer
        in_blocks = (i == len(channels) - 1 and algorithm == "winograd"
                     and winograd.divides_output(x.shape))
        x = nn.relu(Conv2x2(c, algorithm, blocks=in_blocks, name=f"Conv_{i}")(x))
    if in_blocks:
        return x, BlockDense
    return x.reshape((*x.shape[:-3], -1)), dense
