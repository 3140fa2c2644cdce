"""Actor-critic networks (flax linen): separate actor and critic towers, masked logits.

Initialisation uses scaled normal (variance-scaling) initialisers, not flax's orthogonal
one: orthogonal init is a QR decomposition, and a batched QR under `vmap` deadlocked XLA's
CPU thread pool here (DESIGN.md). The policy head starts near uniform (scale 0.01), the
value head at unit scale.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from artjax.config import NetworkConfig
from artjax.nn import winograd

MASKED_LOGIT = -1e9  # finite, so masked entries give exact zeros in softmax and entropy
CONV_KINDS = ("cnn", "authors_cnn")  # the network kinds that start with convolutions


def _dense_init(scale: float):
    return nn.initializers.variance_scaling(scale, "fan_avg", "truncated_normal")


def _dense(features: int, scale: float = 1.0, name: str | None = None) -> nn.Dense:
    return nn.Dense(features, name=name, kernel_init=_dense_init(scale))


class Conv2x2(nn.Module):
    """A 2x2, stride-1, VALID convolution computed as one matrix product: the four shifted
    views of the input are concatenated along channels (im2col) and multiplied by the kernel
    reshaped to (4 C, out). Same parameters (`kernel` (2, 2, C, out), `bias`), the same
    initialisation and the same result as `nn.Conv(out, (2, 2), padding="VALID")`; on the
    CPU, XLA's convolutions for these small kernels (the backward pass above all) ran at a
    small fraction of its matrix-product speed.

    The product is taken on the patches flattened to 2-D, (N H W, 4 C) @ (4 C, out): with
    the 4-D patches as the operand, the kernel's gradient contracts over three axes at once,
    which XLA:CPU ran 2-4x slower than the same sums as one 2-D product (the authors' CNN's
    first layer: 12.8 ms vs 3.4 ms a 256-sample minibatch). Autodiff's input gradient (a
    product, then the four shifted views' gradients added back) beat a hand-written "full"
    convolution of the padded gradient (3.95 ms vs 6.84 ms for the last layer), so it is
    left to autodiff.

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
    product of the stacked patches and a max over its leading axis, XLA:CPU fused the
    product with the max into one kernel that ran 2.2x slower (the authors' CNN's first
    layer over 8192 USAR observations in blocks of 128, one core: 243 vs 111 ms; the
    critic after each rollout and the actor at every rollout step run it so).
    Backward: the gradient goes to the first maximal offset (as `nn.max_pool`'s and
    torch's pooling gradients do), by a chain of selects, instead of jnp's even split
    among ties (an equality mask, its count and a division over the whole input); the
    kernel's gradient is one product, `patches^T g`, shaped (K, N): autodiff of the plain
    product under `vmap` (how every run calls the network: over seeds) gave XLA:CPU the
    (N, K) product `g^T patches` instead, which for the first layer (K = 12, N = 32) ran 2x
    slower on one core (3.5-3.7 ms against 1.7-1.9 ms a 256-sample minibatch)."""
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
    bias and the ReLU (both monotone, so the order does
    not change the value). With the pool as a reshape and a max after the ReLU, the ReLU,
    the max and their gradients on the 6-D view cost about as much as the layer's products
    (27 of 199 ms of a 256-sample forward and backward pass of both towers on one core:
    XLA:CPU's element-wise loops over high-rank broadcast shapes are slow), and jnp's max
    gradient (an equality mask, its count and a division) alone 14 ms. Whole PPO updates:
    RESULTS.md, session 12. Where several entries of a window tie for the maximum the
    gradient goes to the first in (row, column) order, as `nn.max_pool`'s does. The
    convolution's outputs in an odd last row or column, which the pool drops, are not
    computed."""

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
        kernel = self.param("kernel", _dense_init(self.scale),
                            (th * ma * tw * mb * o, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        per_block = kernel.reshape(th, ma, tw, mb, o, self.features).transpose(1, 3, 0, 2, 4, 5)
        per_block = per_block.reshape(ma * mb, th * tw * o, self.features)
        rows = x.reshape(ma * mb, -1, th * tw * o)
        y = jax.lax.dot_general(rows, per_block, (((2,), (1,)), ((0,), (0,)))).sum(axis=0)
        return y.reshape(*lead, self.features) + bias


def pooled_layer(cfg: NetworkConfig, index: int) -> bool:
    """Whether convolution `index` is the authors' CNN's first layer, which pools its
    output (`Conv2x2ReLUPool`, always the im2col product)."""
    return cfg.kind == "authors_cnn" and index == 0


# per tile m, the input channels from which Winograd measured faster than im2col
# (`conv_algorithm="auto"`): m = 3 and 6 at 64 (sessions 12 and 17), m = 7 at 32 (session
# 19, the authors' 8x8x32 layer); m = 2, and m = 3 or 6 below 64 channels, never did
WINOGRAD_MIN_CHANNELS = {3: 64, 6: 64, 7: 32}


def conv_algorithm(cfg: NetworkConfig, in_shape: tuple[int, ...]) -> str:
    """The algorithm `cfg.conv_algorithm` gives a 2x2 convolution of an input shaped
    `in_shape` (..., H, W, C): `auto` picks Winograd only where it measured faster than
    im2col on the CPU (RESULTS.md, sessions 12, 17 and 19): whole output tiles of
    `winograd.tile_for`'s m and at least `WINOGRAD_MIN_CHANNELS[m]` input channels: the
    authors' CNN's 7x7x64 -> 6x6x128 layer (one tile of m = 6) and 8x8x32 -> 7x7x64 layer
    (one tile of m = 7). Its 17x17x3 layer stays im2col (3 channels: the transforms cost
    more than the products), as do padded tiles (the 8x8x32 layer as m = 2 or 3 was on par
    or slower) and m = 2 (never measured faster)."""
    if cfg.conv_algorithm != "auto":
        return cfg.conv_algorithm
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
        algorithm = "im2col" if pooled else conv_algorithm(cfg, (h, w, c))
        layers.append({"input": (h, w, c), "out": out, "pooled": pooled,
                       "algorithm": algorithm})
        h, w, c = h - 1, w - 1, out
        if pooled:
            h, w = h // 2, w // 2
    return layers


class Tower(nn.Module):
    """Dense layers (after convolutions for the CNN kinds) on encoded observations
    (`encode_observation`), ending in `out` linear units."""

    cfg: NetworkConfig
    out: int
    out_scale: float
    obs_rank: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        act = nn.tanh if cfg.activation == "tanh" else nn.relu
        x = x.astype(jnp.float32)  # the `objects` features come stored as uint8
        in_blocks = False
        if cfg.kind in CONV_KINDS:
            channels = conv_channels(cfg)
            for i, c in enumerate(channels):
                if pooled_layer(cfg, i):
                    x = Conv2x2ReLUPool(c, name=f"Conv_{i}")(x)
                    continue
                algorithm = conv_algorithm(cfg, x.shape)
                # the last convolution by Winograd hands its blocks to the dense layer
                in_blocks = (i == len(channels) - 1 and algorithm == "winograd"
                             and winograd.divides_output(x.shape))
                x = nn.relu(Conv2x2(c, algorithm, blocks=in_blocks, name=f"Conv_{i}")(x))
            if not in_blocks:
                x = x.reshape((*x.shape[:-3], -1))
        elif cfg.kind != "objects":
            x = x.reshape((*x.shape[: x.ndim - self.obs_rank], -1))
        sizes = [*cfg.hidden, self.out]
        for i, h in enumerate(sizes):
            scale = self.out_scale if i == len(sizes) - 1 else 1.0
            if i == 0 and in_blocks:
                x = BlockDense(h, scale, name="Dense_0")(x)
            else:
                x = _dense(h, scale, name=f"Dense_{i}")(x)
            if i < len(sizes) - 1:
                x = act(x)
        return x


NUM_COLOURS, NUM_STATES = 6, 4  # MiniGrid colours; states (door state, agent direction)


AGENT_CODE = 10


def object_features(obs: jax.Array, codes: tuple[int, ...],
                    dtype: jnp.dtype = jnp.float32) -> jax.Array:
    """A compact, fixed encoding of a MiniGrid-style grid: for each object code, which
    columns and which rows hold it (two binary marginals of length W and H), plus the
    agent's direction one-hot. USAR's 17x17x3 grid becomes 3 x 34 + 4 = 106 inputs instead
    of 6069 one-hot entries; the static walls, which never change, are left out. Every
    entry is 0 or 1, exact in any `dtype` (`ActorCritic.features` stores them as uint8)."""
    obj = obs[..., 0]
    feats = []
    for c in codes:
        at = obj == c
        feats += [jnp.any(at, axis=-1), jnp.any(at, axis=-2)]
    agent = obj == AGENT_CODE
    direction = jnp.sum(jnp.where(agent, obs[..., 2], 0), axis=(-2, -1)).astype(jnp.int32)
    feats = [f.astype(dtype) for f in feats]
    feats.append(jax.nn.one_hot(direction, NUM_STATES, dtype=dtype))
    return jnp.concatenate(feats, axis=-1)


def encode_observation(obs: jax.Array, cfg: NetworkConfig, obs_rank: int,
                       objects_dtype: jnp.dtype = jnp.float32) -> jax.Array:
    """Float features of an observation: raw codes as floats, or, for grid observations
    with `one_hot`, each channel one-hot (object, colour, state). One-hot matters: with the
    raw state channel the agent's direction is a magnitude at a position-dependent input,
    which a small MLP decodes poorly. The `objects` encoding (all 0 or 1) comes in
    `objects_dtype`."""
    if cfg.kind == "objects" and obs_rank == 3:
        return object_features(obs, cfg.object_codes, objects_dtype)
    if cfg.one_hot and obs_rank == 3:
        codes = obs.astype(jnp.int32)
        return jnp.concatenate(
            [
                jax.nn.one_hot(codes[..., 0], cfg.num_codes, dtype=jnp.float32),
                jax.nn.one_hot(codes[..., 1], NUM_COLOURS, dtype=jnp.float32),
                jax.nn.one_hot(codes[..., 2], NUM_STATES, dtype=jnp.float32),
            ],
            axis=-1,
        )
    return obs.astype(jnp.float32)


class ActorCritic(nn.Module):
    """`(logits, value)`; logits of illegal actions (mask False) are set to -1e9."""

    cfg: NetworkConfig
    num_actions: int
    obs_rank: int = 3

    def setup(self):
        self.actor = Tower(self.cfg, self.num_actions, 0.01, self.obs_rank)
        self.critic = Tower(self.cfg, 1, 1.0, self.obs_rank)

    def __call__(self, obs: jax.Array, mask: jax.Array | None = None):
        return self.from_features(self.features(obs), mask)

    @property
    def compact_features(self) -> bool:
        """Whether `features` is smaller than the observation (the `objects` encoding), so
        a batch is better stored encoded than raw (a float or one-hot copy of a grid would
        be 4-28x larger)."""
        return self.cfg.kind == "objects"

    def features(self, obs: jax.Array) -> jax.Array:
        """The encoded observation both towers read (no parameters). Computed once per
        observation and shared: for the `objects` kind the encoding costs about as much as
        the dense layers, and PPO's update reuses it over all its epochs. The `objects`
        features (all 0 or 1) come as uint8, a quarter of the bytes each epoch's shuffle
        gathers (3% off a USAR update on one core); the towers read them as float32."""
        return encode_observation(obs, self.cfg, self.obs_rank, objects_dtype=jnp.uint8)

    def from_features(self, x: jax.Array, mask: jax.Array | None = None):
        """`(logits, value)` from `features(obs)`."""
        logits = self.actor(x)
        if mask is not None:
            logits = jnp.where(mask, logits, MASKED_LOGIT)
        return logits, self.critic(x)[..., 0]

    def value(self, obs: jax.Array) -> jax.Array:
        """The critic alone (e.g. to bootstrap from a truncated episode's last observation)."""
        return self.critic(self.features(obs))[..., 0]


def count_flops(cfg: NetworkConfig, obs_shape: tuple[int, ...], num_actions: int,
                executed: bool = False) -> int:
    """Multiply-add FLOPs (2 per MAC) of one forward pass of actor plus critic, the
    convolutions counted as direct ones (the network's nominal arithmetic, what a FLOP/s
    figure against the matmul peak is defined by). `executed=True` counts the products
    actually run instead: a Winograd layer (`conv_algorithm`) does (m+1)^2 per m x m
    output block and channel pair, padded blocks included, instead of 4 m^2. Reads the
    parameters' shapes only (`jax.eval_shape`): initialising the CNN op by op took seconds."""
    params = jax.eval_shape(ActorCritic(cfg, num_actions, len(obs_shape)).init,
                            jax.random.PRNGKey(0), jnp.zeros((1, *obs_shape), jnp.uint8))
    convs = 0  # one tower's
    for layer in conv_layers(cfg, obs_shape):
        (h, w, c), pairs = layer["input"], layer["input"][-1] * layer["out"]
        if executed and layer["algorithm"] == "winograd":
            convs += 2 * winograd.products((h, w, c), winograd.tile_for((h, w, c))) * pairs
        else:
            convs += 2 * (h - 1) * (w - 1) * 4 * pairs
    total = 0
    for tower in ("actor", "critic"):
        layers = params["params"][tower]
        total += convs + sum(2 * layers[name]["kernel"].size for name in layers
                             if not name.startswith("Conv"))
    return int(total)
