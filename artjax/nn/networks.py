"""Actor-critic networks (flax linen): separate actor and critic towers, masked logits.

Dense layers start from scaled normal initialisers (`init.dense`, not orthogonal: see
there); the policy head starts near uniform (scale 0.01), the value head at unit scale.
The convolutions of the CNN kinds and the kernels that compute them are `conv`'s.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from artjax.config import NetworkConfig
from artjax.nn import winograd
from artjax.nn.conv import CONV_KINDS, conv_layers, conv_stack
from artjax.nn.init import dense

MASKED_LOGIT = -1e9  # finite, so masked entries give exact zeros in softmax and entropy


class Tower(nn.Module):
    """Dense layers (after convolutions for the CNN kinds, `conv.conv_stack`) on encoded
    observations (`encode_observation`), ending in `out` linear units."""

    cfg: NetworkConfig
    out: int
    out_scale: float
    obs_rank: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        act = nn.tanh if cfg.activation == "tanh" else nn.relu
        x = x.astype(jnp.float32)  # the `objects` features come stored as uint8
        first_dense = dense
        if cfg.kind in CONV_KINDS:
            x, first_dense = conv_stack(cfg, x)
        elif cfg.kind != "objects":
            x = x.reshape((*x.shape[: x.ndim - self.obs_rank], -1))
        sizes = [*cfg.hidden, self.out]
        for i, h in enumerate(sizes):
            last = i == len(sizes) - 1
            layer = first_dense if i == 0 else dense
            x = layer(h, self.out_scale if last else 1.0, name=f"Dense_{i}")(x)
            if not last:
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
    parameters' shapes only (`jax.eval_shape`): initialising the CNN op by op takes seconds."""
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
