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

MASKED_LOGIT = -1e9  # finite, so masked entries give exact zeros in softmax and entropy


def _dense(features: int, scale: float = 1.0) -> nn.Dense:
    return nn.Dense(
        features,
        kernel_init=nn.initializers.variance_scaling(scale, "fan_avg", "truncated_normal"),
    )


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
    left to autodiff."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (2, 2, c, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        patches = jnp.concatenate(
            [x[..., :-1, :-1, :], x[..., :-1, 1:, :], x[..., 1:, :-1, :], x[..., 1:, 1:, :]],
            axis=-1,
        )
        out = patches.reshape(-1, 4 * c) @ kernel.reshape(4 * c, self.features)
        return out.reshape((*patches.shape[:-1], self.features)) + bias


def max_pool_2x2(x: jax.Array) -> jax.Array:
    """2x2, stride-2 max-pooling (VALID, an odd last row/column dropped) as a reshape and a
    max: `nn.max_pool`'s result, with a cheaper backward pass than XLA's select-and-scatter
    on the CPU."""
    *lead, h, w, c = x.shape
    h2, w2 = h // 2, w // 2
    x = x[..., : 2 * h2, : 2 * w2, :].reshape((*lead, h2, 2, w2, 2, c))
    return x.max(axis=(-4, -2))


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
        if cfg.kind in ("cnn", "authors_cnn"):
            channels = (32, 64, 128) if cfg.kind == "authors_cnn" else cfg.conv_channels
            for i, c in enumerate(channels):
                x = Conv2x2(c, name=f"Conv_{i}")(x)
                x = nn.relu(x)
                if cfg.kind == "authors_cnn" and i == 0:
                    x = max_pool_2x2(x)
            x = x.reshape((*x.shape[:-3], -1))
        elif cfg.kind != "objects":
            x = x.reshape((*x.shape[: x.ndim - self.obs_rank], -1))
        for h in cfg.hidden:
            x = act(_dense(h)(x))
        return _dense(self.out, self.out_scale)(x)


NUM_COLOURS, NUM_STATES = 6, 4  # MiniGrid colours; states (door state, agent direction)


AGENT_CODE = 10


def object_features(obs: jax.Array, codes: tuple[int, ...]) -> jax.Array:
    """A compact, fixed encoding of a MiniGrid-style grid: for each object code, which
    columns and which rows hold it (two binary marginals of length W and H), plus the
    agent's direction one-hot. USAR's 17x17x3 grid becomes 3 x 34 + 4 = 106 inputs instead
    of 6069 one-hot entries; the static walls, which never change, are left out."""
    obj = obs[..., 0]
    feats = []
    for c in codes:
        at = obj == c
        feats += [jnp.any(at, axis=-1), jnp.any(at, axis=-2)]
    agent = obj == AGENT_CODE
    direction = jnp.sum(jnp.where(agent, obs[..., 2], 0), axis=(-2, -1)).astype(jnp.int32)
    feats = [f.astype(jnp.float32) for f in feats]
    feats.append(jax.nn.one_hot(direction, NUM_STATES, dtype=jnp.float32))
    return jnp.concatenate(feats, axis=-1)


def encode_observation(obs: jax.Array, cfg: NetworkConfig, obs_rank: int) -> jax.Array:
    """Float features of an observation: raw codes as floats, or, for grid observations
    with `one_hot`, each channel one-hot (object, colour, state). One-hot matters: with the
    raw state channel the agent's direction is a magnitude at a position-dependent input,
    which a small MLP decodes poorly."""
    if cfg.kind == "objects" and obs_rank == 3:
        return object_features(obs, cfg.object_codes)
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
        the dense layers, and PPO's update reuses it over all its epochs."""
        return encode_observation(obs, self.cfg, self.obs_rank)

    def from_features(self, x: jax.Array, mask: jax.Array | None = None):
        """`(logits, value)` from `features(obs)`."""
        logits = self.actor(x)
        if mask is not None:
            logits = jnp.where(mask, logits, MASKED_LOGIT)
        return logits, self.critic(x)[..., 0]

    def value(self, obs: jax.Array) -> jax.Array:
        """The critic alone (e.g. to bootstrap from a truncated episode's last observation)."""
        return self.critic(self.features(obs))[..., 0]


def count_flops(cfg: NetworkConfig, obs_shape: tuple[int, ...], num_actions: int) -> int:
    """Multiply-add FLOPs (2 per MAC) of one forward pass of actor plus critic."""
    params = ActorCritic(cfg, num_actions, len(obs_shape)).init(
        jax.random.PRNGKey(0), jnp.zeros((1, *obs_shape), jnp.uint8)
    )
    total = 0
    spatial = obs_shape[:-1]
    for tower in ("actor", "critic"):
        layers = params["params"][tower]
        h, w = spatial if len(spatial) == 2 else (1, 1)
        for name in sorted(layers, key=lambda n: (not n.startswith("Conv"), int(n.split("_")[1]))):
            kernel = layers[name]["kernel"]
            if name.startswith("Conv"):
                h, w = h - 1, w - 1
                total += 2 * h * w * kernel.size
                if cfg.kind == "authors_cnn" and name == "Conv_0":
                    h, w = h // 2, w // 2
            else:
                total += 2 * kernel.size
    return int(total)
