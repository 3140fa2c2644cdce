"""Reward model M (eq. 2), error model E (eq. 3) and the adapted reward M + E.

M is fit by regression on the teacher's own (s, a, r) in its source task (D_T); E is fit on
the student's (s, a, r) in the target task (D_S) to the residual r - M(s, a); the teacher
then fine-tunes on M + E. Both are the same network (`RewardNet`) with different parameters.
Fitting is a pure, static-shaped function, so it jits and vmaps over seeds; the student
samples live in a fixed-size ring buffer on the device (`Buffer`), a pytree that checkpoints
with the rest of the training state.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from artjax.config import LossWeights, NetworkConfig, RewardModelConfig
from artjax.nn.init import dense
from artjax.nn.networks import encode_observation

NONZERO_EPS = 1e-6  # |target| above this counts as a non-zero (sparse-reward event) sample


# --- the network ---------------------------------------------------------------------------
class RewardNet(nn.Module):
    """A scalar reward prediction from an observation and an action (M or E of the paper).

    The observation is encoded as the policy network encodes it (`cfg.network`), the action
    one-hot; relu dense layers `cfg.hidden`; a linear scalar head, ReLU'd where
    `cfg.nonnegative`. Variance-scaling initialisers only (orthogonal init deadlocks XLA CPU
    under vmap, DESIGN.md).
    """

    cfg: RewardModelConfig
    num_actions: int
    obs_rank: int = 3

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        net_cfg = NetworkConfig(kind=self.cfg.network)
        x = encode_observation(obs, net_cfg, self.obs_rank)
        if not (net_cfg.kind == "objects" and self.obs_rank == 3):
            # Raw (or one-hot) features still carry the observation dims: flatten them.
            lead = x.ndim - self.obs_rank
            x = x.reshape((*x.shape[:lead], math.prod(x.shape[lead:])))
        a = jax.nn.one_hot(action, self.num_actions, dtype=jnp.float32)
        x = jnp.concatenate([x, a], axis=-1)
        for h in self.cfg.hidden:
            x = nn.relu(dense(h)(x))
        out = dense(1)(x)[..., 0]
        return nn.relu(out) if self.cfg.nonnegative else out


def scale_head(params: Any, factor: jax.Array) -> Any:
    """`params` with the scalar output layer (the last Dense) multiplied by `factor`, which
    multiplies the network's output by `factor`."""
    layers = dict(params["params"])
    head = max(layers, key=lambda n: int(n.split("_")[-1]))
    layers[head] = jax.tree.map(lambda x: x * factor, layers[head])
    return {**params, "params": layers}


def init_params(net: RewardNet, key: jax.Array, obs_example: jax.Array) -> Any:
    """Fresh parameters of `net`; `obs_example` is one observation or a batch of them."""
    obs = jnp.asarray(obs_example)
    if obs.ndim == net.obs_rank:
        obs = obs[None]
    action = jnp.zeros(obs.shape[: obs.ndim - net.obs_rank], jnp.int32)
    return net.init(key, obs, action)


# --- the sample buffer (D_S) ---------------------------------------------------------------
class Samples(NamedTuple):
    """(s, a, r) samples with a leading sample axis N."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array


class Buffer(NamedTuple):
    """A fixed-size ring buffer of samples on the device; `count` is the samples ever added.

    Fixed shapes keep the fit static-shaped whatever the fill level (`buffer_valid` marks the
    slots holding data); a NamedTuple of arrays, so it is a pytree and checkpoints as one.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    count: jax.Array


def buffer_init(capacity: int, obs_shape: tuple[int, ...], obs_dtype: Any) -> Buffer:
    """An empty buffer of `capacity` slots."""
    if capacity <= 0:
        raise ValueError(f"buffer capacity must be positive, got {capacity}")
    return Buffer(
        obs=jnp.zeros((capacity, *obs_shape), obs_dtype),
        action=jnp.zeros((capacity,), jnp.int32),
        reward=jnp.zeros((capacity,), jnp.float32),
        count=jnp.zeros((), jnp.int32),
    )


def buffer_add(buf: Buffer, samples: Samples) -> Buffer:
    """Append n samples (n static, at most the capacity), overwriting the oldest ones."""
    capacity = buf.reward.shape[0]
    n = samples.reward.shape[0]
    if n > capacity:
        raise ValueError(f"cannot add {n} samples to a buffer of capacity {capacity}")
    chex.assert_shape(samples.obs, (n, *buf.obs.shape[1:]))
    chex.assert_shape(samples.action, (n,))
    idx = (buf.count + jnp.arange(n, dtype=jnp.int32)) % capacity
    return Buffer(
        obs=buf.obs.at[idx].set(samples.obs.astype(buf.obs.dtype)),
        action=buf.action.at[idx].set(samples.action.astype(jnp.int32)),
        reward=buf.reward.at[idx].set(samples.reward.astype(jnp.float32)),
        count=buf.count + n,
    )


def buffer_valid(buf: Buffer) -> jax.Array:
    """(capacity,) bool: which slots hold data (all of them once the buffer has wrapped)."""
    capacity = buf.reward.shape[0]
    return jnp.arange(capacity) < jnp.minimum(buf.count, capacity)


def buffer_samples(buf: Buffer) -> Samples:
    """All slots as Samples (pair with `buffer_valid`; slot order is not time order)."""
    return Samples(buf.obs, buf.action, buf.reward)


# --- the loss ------------------------------------------------------------------------------
def sample_weights(targets: jax.Array, valid: jax.Array | None, nonzero_weight: float) -> jax.Array:
    """Per-sample loss weights: `nonzero_weight` where |target| > 1e-6, else 1; 0 if invalid.

    Up-weighting the rare non-zero targets keeps a sparse reward from being fit as all zeros
    (the authors' weighting; 1 gives the plain MSE of eq. 2 and 3).
    """
    w = jnp.where(jnp.abs(targets) > NONZERO_EPS, jnp.float32(nonzero_weight), 1.0)
    if valid is not None:
        w = jnp.where(valid, w, 0.0)
    return w.astype(jnp.float32)


def rounding_weights(pred: jax.Array, targets: jax.Array, w: LossWeights) -> jax.Array:
    """The authors' extra weights (`LossWeights`): `wrong` where the rounded prediction
    misses the rounded target, `over` where it exceeds it, `positive` where the target is
    positive; added to the base weight of each valid sample. No gradient flows through."""
    rp, rt = jnp.round(pred), jnp.round(targets)
    extra = (w.wrong * (rp != rt) + w.over * (rp > rt) + w.positive * (targets > 0))
    return jax.lax.stop_gradient(extra.astype(jnp.float32))


def weighted_loss(pred: jax.Array, targets: jax.Array, weights: jax.Array) -> jax.Array:
    """sum(w * (pred - target)^2) / max(sum(w), 1): the weighted MSE that `fit` minimises.

    The error of a zero-weight sample is replaced by 0 before squaring, so garbage in unused
    buffer slots (even inf) changes neither the loss nor its gradient.
    """
    err = jnp.where(weights > 0, pred - targets, 0.0)
    return jnp.sum(weights * err**2) / jnp.maximum(jnp.sum(weights), 1.0)


def _masked_mse(pred: jax.Array, targets: jax.Array, mask: jax.Array) -> jax.Array:
    err = jnp.where(mask, pred - targets, 0.0)
    return jnp.sum(err**2) / jnp.maximum(jnp.sum(mask), 1)


# --- fitting (eq. 2 for M, eq. 3 for E) ----------------------------------------------------
def split_sizes(n: int, cfg: RewardModelConfig) -> tuple[int, int, int, int]:
    """(num_holdout, num_train, minibatch, steps_per_epoch) for n samples, all static.

    At least one sample is held out when `holdout` > 0 (and one kept for training); with
    fewer training samples than `minibatch_size` one minibatch holds them all.
    """
    if n < 1:
        raise ValueError("fit needs at least one sample")
    num_holdout = int(round(n * cfg.holdout))
    if cfg.holdout > 0:
        num_holdout = max(num_holdout, 1)
    num_holdout = min(num_holdout, n - 1)
    num_train = n - num_holdout
    minibatch = min(cfg.minibatch_size, num_train)
    return num_holdout, num_train, minibatch, num_train // minibatch


def fit(
    net: RewardNet,
    params: Any,
    samples: Samples,
    valid: jax.Array | None,
    key: jax.Array,
    cfg: RewardModelConfig,
    targets: jax.Array | None = None,
    rewards: jax.Array | None = None,
    loss_weights: LossWeights | None = None,
    epochs: int | None = None,
    lr: float | None = None,
    block: int = 0,
) -> tuple[Any, dict[str, jax.Array]]:
    """Regress `net(obs, action)` onto `targets` (default: the rewards) by Adam minibatches.

    M: `targets` = r on D_T (eq. 2). E: `targets` = r - M(s, a) on D_S (eq. 3). A random
    `cfg.holdout` split (from `key`) is excluded from training and scores the result. Each of
    the `cfg.epochs` passes takes the valid training samples first, in a fresh random order,
    and skips the minibatches left with no valid sample, so a partly filled buffer gets the
    same number of passes over its data as a full one. Warm-starts from `params`
    with a fresh optimiser state. Static-shaped: jit and vmap (over keys and params) freely.

    `rewards` (default: the targets) decides which samples count as non-zero, for the
    `nonzero_weight` and the held-out non-zero/zero split. For E pass the student's rewards:
    its targets r - M(s, a) are almost never exactly 0, the rewards are. `loss_weights`
    adds the rounding-aware weights (`rounding_weights`, in the targets' own units) to every
    valid sample's; `epochs` and `lr` override `cfg.epochs` and `cfg.lr`; `block`
    scores the held-out part in blocks (`predict`).
    """
    epochs = cfg.epochs if epochs is None else epochs
    lr = cfg.lr if lr is None else lr
    extra_w = loss_weights if loss_weights and any(
        (loss_weights.wrong, loss_weights.over, loss_weights.positive)) else None
    n = samples.reward.shape[0]
    targets = samples.reward if targets is None else targets
    targets = jnp.asarray(targets, jnp.float32)
    chex.assert_shape([samples.action, samples.reward, targets], (n,))
    chex.assert_axis_dimension(samples.obs, 0, n)
    valid = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool)
    chex.assert_shape(valid, (n,))
    rewards = targets if rewards is None else jnp.asarray(rewards, jnp.float32)
    weights = sample_weights(rewards, valid, cfg.nonzero_weight)

    num_holdout, num_train, minibatch, steps = split_sizes(n, cfg)
    split_key, epochs_key = jax.random.split(key)
    perm = jax.random.permutation(split_key, n)
    holdout_idx, train_idx = perm[:num_holdout], perm[num_holdout:]

    opt = optax.adam(lr)
    original_targets = targets
    scale = jnp.float32(1.0)
    if cfg.scale_targets:
        # Train in units of the targets' RMS over the valid training samples, with the
        # output layer rescaled to match; rescaling it back after training makes the model
        # predict in the original units exactly (the head is linear).
        v = valid[train_idx].astype(jnp.float32)
        rms = jnp.sqrt(jnp.sum(v * targets[train_idx] ** 2) / jnp.maximum(v.sum(), 1.0))
        scale = jnp.maximum(rms, 1e-6)
        targets = targets / scale
        params = scale_head(params, 1.0 / scale)

    def loss_fn(p, idx):
        pred = net.apply(p, samples.obs[idx], samples.action[idx])
        w = weights[idx]
        if extra_w is not None:  # judged in the targets' own units
            w = w + jnp.where(w > 0, rounding_weights(pred * scale, targets[idx] * scale,
                                                      extra_w), 0.0)
        return weighted_loss(pred, targets[idx], w), w

    def sgd_step(carry, idx):
        p, opt_state = carry
        (loss, w), grads = jax.value_and_grad(loss_fn, has_aux=True)(p, idx)
        updates, new_opt_state = opt.update(grads, opt_state, p)
        new_p = optax.apply_updates(p, updates)
        w_sum = jnp.sum(w)
        # A minibatch of invalid slots only: leave params and Adam's moments as they are.
        keep = w_sum > 0
        p, opt_state = jax.tree.map(
            lambda new, old: jnp.where(keep, new, old), (new_p, new_opt_state), (p, opt_state)
        )
        return (p, opt_state), (loss * jnp.maximum(w_sum, 1.0), w_sum)

    def epoch(carry, k):
        # Valid samples first, each group in a random order.
        score = jax.random.uniform(k, (num_train,)) + jnp.where(valid[train_idx], 0.0, 2.0)
        order = train_idx[jnp.argsort(score)][: steps * minibatch].reshape(steps, minibatch)
        carry, (loss_sums, w_sums) = jax.lax.scan(sgd_step, carry, order)
        return carry, jnp.sum(loss_sums) / jnp.maximum(jnp.sum(w_sums), 1.0)

    epoch_keys = jax.random.split(epochs_key, epochs)
    (params, _), epoch_losses = jax.lax.scan(epoch, (params, opt.init(params)), epoch_keys)
    train_loss = epoch_losses[-1] if epochs > 0 else jnp.float32(0.0)
    params = scale_head(params, scale)
    train_loss = train_loss * scale**2
    targets = original_targets

    # Held-out scores with the final parameters.
    h_target = targets[holdout_idx]
    h_valid = valid[holdout_idx]
    h_pred = predict(net, params, samples.obs[holdout_idx], samples.action[holdout_idx],
                     block)
    h_nonzero = jnp.abs(rewards[holdout_idx]) > NONZERO_EPS
    h_count = jnp.sum(h_valid)
    h_mean = jnp.sum(jnp.where(h_valid, h_target, 0.0)) / jnp.maximum(h_count, 1)
    metrics = {
        "train_loss": train_loss,
        "holdout_loss": _masked_mse(h_pred, h_target, h_valid),
        "holdout_nonzero_loss": _masked_mse(h_pred, h_target, h_valid & h_nonzero),
        "holdout_zero_loss": _masked_mse(h_pred, h_target, h_valid & ~h_nonzero),
        "holdout_target_var": _masked_mse(h_mean, h_target, h_valid),
        "holdout_count": h_count,
        "holdout_nonzero_count": jnp.sum(h_valid & h_nonzero),
    }
    return params, {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}


def predict(net, params: Any, obs: jax.Array, action: jax.Array, block: int = 0) -> jax.Array:
    """`net.apply(params, obs, action)` over a leading sample axis, `block` samples at a
    time (`lax.map`) where `block` > 0 and smaller than the batch: a convolutional M over
    all of D_T or D_S at once holds every sample's activations (tens of GB for USAR's)."""
    n = obs.shape[0]
    if not block or n <= block:
        return net.apply(params, obs, action)
    # Whole blocks through the network as it is, padded to a multiple of `block`.
    count = -(-n // block)
    pad = count * block - n
    obs_b = jnp.pad(obs, [(0, pad)] + [(0, 0)] * (obs.ndim - 1)).reshape(
        (count, block, *obs.shape[1:]))
    act_b = jnp.pad(action, (0, pad)).reshape((count, block))
    out = jax.lax.map(lambda x: net.apply(params, x[0], x[1]), (obs_b, act_b))
    return out.reshape(-1)[:n]


def scores(net, params: Any, samples: Samples, valid: jax.Array | None = None,
           rewards: jax.Array | None = None, block: int = 0) -> dict[str, jax.Array]:
    """`fit`'s metrics for a model that is not fit (a pretrained M): every valid sample
    counts as held out, and the training loss is the same MSE (`predict` by `block`)."""
    valid = jnp.ones(samples.reward.shape, bool) if valid is None else valid
    rewards = samples.reward if rewards is None else rewards
    pred = predict(net, params, samples.obs, samples.action, block)
    target = samples.reward
    nonzero = jnp.abs(rewards) > NONZERO_EPS
    count = jnp.sum(valid)
    mean = jnp.sum(jnp.where(valid, target, 0.0)) / jnp.maximum(count, 1)
    mse = _masked_mse(pred, target, valid)
    metrics = {
        "train_loss": mse, "holdout_loss": mse,
        "holdout_nonzero_loss": _masked_mse(pred, target, valid & nonzero),
        "holdout_zero_loss": _masked_mse(pred, target, valid & ~nonzero),
        "holdout_target_var": _masked_mse(mean, target, valid),
        "holdout_count": count, "holdout_nonzero_count": jnp.sum(valid & nonzero),
    }
    return {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}


# --- the adapted reward --------------------------------------------------------------------
def adapted_reward(
    net: RewardNet,
    m_params: Any,
    e_params: Any | None,
    obs: jax.Array,
    action: jax.Array,
    rounding: str = "none",
    error_target: str = "r_minus_m",
) -> jax.Array:
    """M'(s, a) = M(s, a) + E(s, a) (section 4, after eq. 3; M - E where E was fit to
    M - r, `error_target` "m_minus_r"); M alone when `e_params` is None.

    `rounding` "round" rounds it to the nearest integer (the authors' USAR variant, which
    snaps small prediction errors of a sparse reward to 0); "none" leaves it as predicted.
    """
    if rounding not in ("none", "round"):
        raise ValueError(f"rounding: use 'none' or 'round', got {rounding!r}")
    r = net.apply(m_params, obs, action)
    if e_params is not None:
        sign = -1.0 if error_target == "m_minus_r" else 1.0
        r = r + sign * net.apply(e_params, obs, action)
    return jnp.round(r) if rounding == "round" else r
