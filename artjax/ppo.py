"""PPO as pure functions: rollout, truncation-aware GAE, the loss and the update.

Follows RLlib's PPO (what the authors ran): clipped surrogate, an adaptive KL penalty
(`kl_coeff` scaled by 1.5 / 0.5 when the KL leaves [0.5, 2] x `kl_target`), the squared
value error clipped at `vf_clip`, advantages standardised over the batch, and an entropy
bonus. Later methods plug in without copying PPO: `rollout` takes an `action_fn` (advice
overrides the executed action) and a `reward_fn` (reward shaping); `ppo_update` takes an
`extra_loss(params, minibatch, logits) -> (loss, metrics)` (e.g. kickstarting's distillation
term; `logits` are the learner's masked logits on the minibatch, already computed).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from artjax.config import PPOConfig
from artjax.nn.conv import CONV_KINDS
from artjax.nn.networks import ActorCritic
from envs.core import first_half


class Transition(NamedTuple):
    obs: jax.Array
    mask: jax.Array
    action: jax.Array
    log_prob: jax.Array  # behaviour log-probability stored for the ratio
    logits: jax.Array  # the policy's logits at collection, for the KL penalty
    value: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    bootstrap_value: jax.Array  # V(final_obs) where truncated, else 0 (None inside the loop)
    episode_done: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    advised: jax.Array  # bool: the executed action was the teacher's


def piecewise(schedule: tuple[tuple[int, float], ...], default: float, step: jax.Array):
    """Piecewise-linear value at env step `step` (RLlib schedules); `default` if empty."""
    if not schedule:
        return jnp.float32(default)
    xs = jnp.array([s for s, _ in schedule], jnp.float32)
    ys = jnp.array([v for _, v in schedule], jnp.float32)
    return jnp.interp(jnp.asarray(step, jnp.float32), xs, ys)


def make_optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    """Adam with global-norm clipping; the lr schedule is read in env steps."""
    per_update = cfg.num_epochs * cfg.num_minibatches

    def lr(count):
        return piecewise(cfg.lr_schedule, cfg.lr, (count // per_update) * cfg.batch_size)

    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(lr, eps=1e-5))


class _Acted(NamedTuple):
    """The policy's half of a rollout step: what it saw and what it did."""

    obs: jax.Array
    mask: jax.Array
    action: jax.Array
    log_prob: jax.Array
    logits: jax.Array
    value: jax.Array | None  # the policy's own value, where it returns one
    advised: jax.Array


def rollout(
    env,
    env_params,
    policy: Callable,
    value_fn: Callable,
    env_state,
    obs: jax.Array,
    mask: jax.Array,
    key: jax.Array,
    length: int,
    action_fn: Callable | None = None,
    reward_fn: Callable | None = None,
    pipelined: bool | None = None,
):
    """Collect `length` steps from a batch of envs: `((env_state, obs, mask), transitions)`.

    `policy(obs, mask) -> logits` and `value_fn(obs) -> value` act on a batch; `value_fn`
    None leaves the transitions' `value` and `bootstrap_value` at 0 (a rollout that only
    collects data). The critic is not needed to act, so by default it runs after the loop
    (`_add_values`), over the collected observations in minibatch-sized blocks; a policy
    whose critic costs little beside an encoding both towers share (the `objects` MLP,
    where encoding the grid is most of the work) may return `(logits, value)` instead,
    and its values are kept. V(final_obs) always runs after the loop, on the truncated
    episodes' true last observations only.
    `action_fn(key, obs, mask, logits, sampled, step) -> (action, log_prob, advised)` may
    replace the sampled action (advice; `step` is the index of the step in the rollout); by
    default the student's own sample and its log-probability.
    `reward_fn(transition_reward, obs, action, next_obs, info) -> reward` may reshape it
    (`info` is the env's, with `terminated` and `truncated` added; `info["final_obs"]` is
    the true next observation where `next_obs` is already a reset one).

    `pipelined` (default: the env's `pipelined`, i.e. Skiing's emulators) steps the batch
    as two half-batches in turn, so that one half emulates on the host while the policy and
    the env's JAX code run for the other (`_rollout_pipelined`).
    """
    num_envs = obs.shape[0]
    if pipelined is None:
        pipelined = bool(getattr(env, "pipelined", False))
    if pipelined and num_envs >= 2:
        return _rollout_pipelined(env, env_params, policy, value_fn, env_state, obs, mask,
                                  key, length, action_fn, reward_fn)
    act, record = _step_parts(policy, action_fn, reward_fn)

    def one_step(carry, xs):
        k, step = xs
        env_state, obs, mask = carry
        acted, k_env = act(k, step, obs, mask)
        out = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(k_env, num_envs), env_state, acted.action, env_params
        )
        return record(acted, out)

    carry, (traj, final_obs) = jax.lax.scan(
        one_step, (env_state, obs, mask), (jax.random.split(key, length), jnp.arange(length))
    )
    return carry, _add_values(traj, final_obs, value_fn)


VALUE_BLOCK = 128  # observations per critic call after a rollout


def _add_values(traj: Transition, final_obs: jax.Array, value_fn: Callable | None):
    """`traj` with `value` = V(obs) (where the loop left it None; a policy's own values
    are kept) and `bootstrap_value` = V(final_obs) where truncated (0 elsewhere).

    V(obs) runs in blocks of at most `VALUE_BLOCK` observations (whole rollout steps), so
    the critic's products have more rows than the env batch's while a block's activations
    stay in cache (benchmarks/RESULTS.md, "PPO"). V(final_obs) is needed only where an
    episode was truncated (a few per rollout: USAR truncates at 500 steps, its rollouts are
    128 long): those entries are gathered, truncated ones first, and the critic runs on
    `num_envs` of them at a time for as many blocks as there are truncations
    (`lax.while_loop`, usually one), not on every step's `final_obs`."""
    length, n = traj.reward.shape
    if value_fn is None:
        zeros = jnp.zeros((length, n), jnp.float32)
        return traj._replace(value=zeros if traj.value is None else traj.value,
                             bootstrap_value=zeros)
    value = traj.value
    if value is None:
        # whole steps per block, a divisor of the length: the critic sees a plain batch
        # (lax.map's own batching vmaps it, which costs a relayout copy of the CNN's blocks)
        per_block = max(d for d in range(1, length + 1)
                        if length % d == 0 and (d * n <= VALUE_BLOCK or d == 1))
        blocks = traj.obs.reshape((length // per_block, per_block * n, *traj.obs.shape[2:]))
        value = jax.lax.map(value_fn, blocks).reshape(length, n)
    flat_obs = final_obs.reshape((length * n, *final_obs.shape[2:]))
    flat = traj.truncated.reshape(-1)
    count = jnp.sum(flat, dtype=jnp.int32)
    order = jnp.nonzero(flat, size=flat.shape[0], fill_value=0)[0]

    def block(carry):
        i, boot = carry
        at = jax.lax.dynamic_slice_in_dim(order, i * n, n)
        real = i * n + jnp.arange(n) < count
        v = value_fn(flat_obs[at])
        return i + 1, boot.at[at].add(jnp.where(real, v, 0.0))  # real entries are distinct

    _, boot = jax.lax.while_loop(
        lambda c: c[0] * n < count, block, (jnp.int32(0), jnp.zeros(flat.shape, jnp.float32))
    )
    return traj._replace(value=value.astype(jnp.float32),
                         bootstrap_value=boot.reshape(length, n))


def _step_parts(policy, action_fn, reward_fn):
    """`act(key, step, obs, mask) -> (_Acted, env key)` and `record(acted, env outputs) ->
    ((env_state, next_obs, next_mask), (Transition, final_obs))`: a rollout step around
    the env step; the transition's values are filled in after the loop (`_add_values`)."""

    def act(k, step, obs, mask):
        k_act, k_env, k_adv = jax.random.split(k, 3)
        out = policy(obs, mask)
        logits, value = out if isinstance(out, tuple) else (out, None)
        sampled = jax.random.categorical(k_act, logits)
        logp_all = jax.nn.log_softmax(logits)
        if action_fn is None:
            action = sampled
            log_prob = jnp.take_along_axis(logp_all, action[:, None], axis=1)[:, 0]
            advised = jnp.zeros((obs.shape[0],), bool)
        else:
            action, log_prob, advised = action_fn(k_adv, obs, mask, logits, sampled, step)
        return _Acted(obs, mask, action, log_prob, logits, value, advised), k_env

    def record(acted: _Acted, out):
        next_obs, env_state, reward, term, trunc, info = out
        if reward_fn is not None:
            info = {**info, "terminated": term, "truncated": trunc}
            reward = reward_fn(reward, acted.obs, acted.action, next_obs, info)
        tr = Transition(
            obs=acted.obs, mask=acted.mask, action=acted.action, log_prob=acted.log_prob,
            logits=acted.logits, value=acted.value, reward=reward, terminated=term,
            truncated=trunc, bootstrap_value=None, episode_done=info["episode_done"],
            episode_return=info["episode_return"], episode_length=info["episode_length"],
            advised=acted.advised,
        )
        return (env_state, next_obs, info["action_mask"]), (tr, info["final_obs"])

    return act, record


def _rollout_pipelined(env, env_params, policy, value_fn, env_state, obs, mask, key, length,
                       action_fn, reward_fn):
    """`rollout` with the batch split into halves A and B stepped in turn.

    Each step's order: B acts and its env step starts (`env.step_begin`: for Skiing the
    emulators get B's frames and the call returns), A's step finishes (waiting for A's
    emulators), A acts on its new observation and starts its next step, B's step finishes.
    So the host emulates one half while the JAX side works on the other; the order is forced
    by data alone (each finish takes the other half's `pending_token`). Each half draws its
    own keys (the step key split in two), so the trajectories differ from `rollout`'s
    unpipelined ones, and the same key gives the same trajectories. With an env that is not
    pipelined (pure JAX) it computes the same as two half-batch rollouts, only slower.
    """
    n = obs.shape[0]
    n_a = first_half(n)  # Skiing gives each half its own emulator workers
    act, record = _step_parts(policy, action_fn, reward_fn)
    begin_v = jax.vmap(env.step_begin, in_axes=(0, 0, 0, None))
    finish_v = jax.vmap(env.step_finish, in_axes=(0, None, None))

    def begin(k_env, state, action):
        return begin_v(jax.random.split(k_env, action.shape[0]), state, action, env_params)

    def finish(pending, after_pending):
        after = jnp.min(jax.vmap(env.pending_token)(after_pending))
        return finish_v(pending, env_params, after)

    def part(tree, lo, hi):
        return jax.tree.map(lambda x: x[lo:hi], tree)

    keys = jax.vmap(jax.random.split)(jax.random.split(key, length))  # (length, 2): A, B
    steps = jnp.arange(length)
    st_a, st_b = part(env_state, 0, n_a), part(env_state, n_a, n)
    acted_a, k_env = act(keys[0, 0], steps[0], obs[:n_a], mask[:n_a])
    pend_a = begin(k_env, st_a, acted_a.action)

    def step_pair(pend_a, acted_a, st_b, obs_b, mask_b, k_b, k_a_next, t, last):
        acted_b, k_env_b = act(k_b, t, obs_b, mask_b)
        pend_b = begin(k_env_b, st_b, acted_b.action)
        (st_a, obs_a, mask_a), tr_a = record(acted_a, finish(pend_a, pend_b))
        if last:  # the rollout's last step: A starts nothing more
            (st_b, obs_b, mask_b), tr_b = record(acted_b, finish(pend_b, pend_b))
            return (st_a, obs_a, mask_a, st_b, obs_b, mask_b), (tr_a, tr_b)
        acted_a, k_env_a = act(k_a_next, t + 1, obs_a, mask_a)
        pend_a = begin(k_env_a, st_a, acted_a.action)
        (st_b, obs_b, mask_b), tr_b = record(acted_b, finish(pend_b, pend_a))
        return (pend_a, acted_a, st_b, obs_b, mask_b), (tr_a, tr_b)

    def body(carry, xs):
        (k_b, k_a_next), t = xs
        return step_pair(*carry, k_b, k_a_next, t, last=False)

    carry = (pend_a, acted_a, st_b, obs[n_a:], mask[n_a:])
    carry, (tr_a, tr_b) = jax.lax.scan(
        body, carry, ((keys[:-1, 1], keys[1:, 0]), steps[:-1])
    )
    (st_a, obs_a, mask_a, st_b, obs_b, mask_b), (last_a, last_b) = step_pair(
        *carry, keys[-1, 1], None, steps[-1], last=True
    )

    def join_time(tr, last):
        return jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]], axis=0), tr, last)

    tr_a, tr_b = join_time(tr_a, last_a), join_time(tr_b, last_b)
    traj, final_obs = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=1), tr_a, tr_b)
    state = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=0), st_a, st_b)
    carry = (state, jnp.concatenate([obs_a, obs_b]), jnp.concatenate([mask_a, mask_b]))
    return carry, _add_values(traj, final_obs, value_fn)


def gae(
    rewards: jax.Array,
    values: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    bootstrap_values: jax.Array,
    last_value: jax.Array,
    gamma: float,
    lam: float,
):
    """Generalised advantage estimation over time-major (T, N) arrays.

    The next state's value is 0 after a termination, V(final_obs) after a truncation (the
    episode did not end, the clock did), and the next step's value otherwise; the trace is
    cut at every episode boundary. Returns `(advantages, returns)`.
    """
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    next_values = jnp.where(terminated, 0.0, jnp.where(truncated, bootstrap_values, next_values))
    deltas = rewards + gamma * next_values - values
    carry_on = 1.0 - jnp.logical_or(terminated, truncated).astype(jnp.float32)

    def back(adv, x):
        delta, cont = x
        adv = delta + gamma * lam * cont * adv
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(last_value), (deltas, carry_on), reverse=True)
    return adv, adv + values


class Batch(NamedTuple):
    """A flattened PPO batch. `inputs` is what the loss's `apply_fn` reads: the encoded
    observations where the network's encoding is compact (computed once for all epochs,
    `make_batch`'s `encode`), else the raw observations. `obs` (the raw observations) is
    kept only when an extra loss needs them (e.g. the kickstarting teacher), else None."""

    inputs: jax.Array
    obs: jax.Array | None
    mask: jax.Array
    action: jax.Array
    log_prob: jax.Array
    logits: jax.Array
    advantage: jax.Array
    target: jax.Array


def ppo_loss(params, apply_fn, batch: Batch, cfg: PPOConfig, kl_coeff, entropy_coef,
             extra_loss: Callable | None = None):
    """RLlib's PPO loss on a minibatch; returns `(loss, metrics)`. `apply_fn(params,
    batch.inputs, batch.mask) -> (logits, value)`."""
    logits, value = apply_fn(params, batch.inputs, batch.mask)
    logp_all = jax.nn.log_softmax(logits)
    logp = jnp.take_along_axis(logp_all, batch.action[:, None], axis=1)[:, 0]
    ratio = jnp.exp(logp - batch.log_prob)
    adv = batch.advantage
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv)
    old_logp_all = jax.nn.log_softmax(batch.logits)
    kl = jnp.sum(jnp.exp(old_logp_all) * (old_logp_all - logp_all), axis=-1)
    entropy = -jnp.sum(jnp.exp(logp_all) * logp_all, axis=-1)
    vf_loss = jnp.clip(jnp.square(value - batch.target), 0.0, cfg.vf_clip)
    loss = (
        -surrogate.mean()
        + kl_coeff * kl.mean()
        + cfg.vf_coef * vf_loss.mean()
        - entropy_coef * entropy.mean()
    )
    metrics = {
        "policy_loss": -surrogate.mean(),
        "vf_loss": vf_loss.mean(),
        "kl": kl.mean(),
        "entropy": entropy.mean(),
        "clip_fraction": jnp.mean(jnp.abs(ratio - 1) > cfg.clip),
    }
    if extra_loss is not None:
        extra, extra_metrics = extra_loss(params, batch, logits)
        loss = loss + extra
        metrics.update(extra_metrics)
    metrics["total_loss"] = loss
    return loss, metrics


def make_batch(traj: Transition, last_value: jax.Array, cfg: PPOConfig,
               encode: Callable | None = None, keep_obs: bool = False) -> Batch:
    """Flatten a (T, N) rollout into a (T*N) batch with advantages and value targets;
    `inputs` = `encode(obs)` (None: the raw observations)."""
    adv, target = gae(
        traj.reward, traj.value, traj.terminated, traj.truncated, traj.bootstrap_value,
        last_value, cfg.gamma, cfg.gae_lambda,
    )
    if cfg.normalize_advantages:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)

    def flat(x):
        return x.reshape((-1, *x.shape[2:]))

    obs = flat(traj.obs)
    return Batch(
        inputs=obs if encode is None else encode(obs), obs=obs if keep_obs else None,
        mask=flat(traj.mask), action=flat(traj.action),
        log_prob=flat(traj.log_prob), logits=flat(traj.logits), advantage=flat(adv),
        target=flat(target),
    )


PACKED_SHUFFLE_MAX_BITS = 13  # batches up to 2^13 = 8192 samples: one single-word sort


def shuffled_indices(key: jax.Array, n: int) -> jax.Array:
    """A random order of `range(n)` for an epoch's minibatches, by one sort.

    Up to 8192 samples (b = ceil(log2 n) <= 13 bits of index), the sort is of n uint32
    words holding 32 - b random bits above the sample's index: one operand, where an
    argsort sorts (random word, index) pairs (a whole USAR PPO update about 9% slower;
    jax.random.permutation makes several rounds of such sorts). The price is ties among
    fewer random bits: a sample shares its random bits with another with probability
    about n / 2^(32-b) (1.6% of them at n = 8192), and a tied pair stays in batch order,
    next to each other, so mostly in one minibatch. Larger batches take the argsort of
    32-bit random words."""
    bits = max(1, (n - 1).bit_length())
    if bits > PACKED_SHUFFLE_MAX_BITS:
        return jnp.argsort(jax.random.bits(key, (n,)))
    words = jax.random.bits(key, (n,), jnp.uint32) >> bits << bits
    words = words | jnp.arange(n, dtype=jnp.uint32)
    return (jnp.sort(words) & jnp.uint32((1 << bits) - 1)).astype(jnp.int32)


AUTO_MICROBATCH = 64


def microbatch_size(cfg: PPOConfig, backend: str | None = None) -> int:
    """The samples of one gradient pass (`PPOConfig.microbatch_size`; 0 = automatic).

    Automatic: `AUTO_MICROBATCH` for the convolutional networks on the CPU, else the whole
    minibatch. A 256-sample forward and backward pass of the authors' CNN holds about 80 MB
    of activations and their gradients, past a CPU's caches, so its element-wise work
    (ReLUs, im2col copies, Winograd's transforms, the pool) runs at memory speed; in
    64-sample parts, taken one after another and their gradients averaged, the same
    minibatch step runs about 2x faster on one core (benchmarks/RESULTS.md, "PPO"). On an
    accelerator the whole minibatch is one pass."""
    if cfg.microbatch_size:
        return cfg.microbatch_size
    backend = backend or jax.default_backend()
    if (backend == "cpu" and cfg.network.kind in CONV_KINDS
            and cfg.minibatch_size % AUTO_MICROBATCH == 0):
        return AUTO_MICROBATCH
    return cfg.minibatch_size


def minibatch_gradient(grad_fn: Callable, params, mb: Batch, parts: int):
    """`grad_fn(params, mb) -> ((loss, metrics), grads)` over `parts` equal, consecutive
    parts of the minibatch in a `lax.scan`, averaged: the minibatch's mean-loss gradient
    and metrics (every term of PPO's loss, and of the extra losses, is a mean over
    samples), one part's activations alive at a time."""
    if parts == 1:
        return grad_fn(params, mb)
    split = jax.tree.map(lambda x: x.reshape((parts, -1, *x.shape[1:])), mb)
    shapes = jax.eval_shape(grad_fn, params, jax.tree.map(lambda x: x[0], split))
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    def add(total, part):
        return jax.tree.map(jnp.add, total, grad_fn(params, part)), None

    total, _ = jax.lax.scan(add, zeros, split)
    return jax.tree.map(lambda x: x / parts, total)


def ppo_update(params, opt_state, optimizer, apply_fn, batch: Batch, key, cfg: PPOConfig,
               kl_coeff, entropy_coef, extra_loss: Callable | None = None):
    """`num_epochs` passes of shuffled minibatch SGD. Returns `(params, opt_state, metrics)`
    with metrics averaged over all minibatches. Each minibatch's gradient is taken in
    `microbatch_size(cfg)` parts (`minibatch_gradient`)."""
    n = batch.action.shape[0]
    value_and_grad = jax.value_and_grad(ppo_loss, has_aux=True)
    parts = cfg.minibatch_size // microbatch_size(cfg)

    def grad_fn(params, mb):
        return value_and_grad(params, apply_fn, mb, cfg, kl_coeff, entropy_coef, extra_loss)

    def minibatch_step(carry, mb):
        params, opt_state = carry
        (_, metrics), grads = minibatch_gradient(grad_fn, params, mb, parts)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        metrics["grad_norm"] = optax.tree.norm(grads)
        return (params, opt_state), metrics

    def epoch(carry, k):
        perm = shuffled_indices(k, n)
        shuffled = jax.tree.map(
            lambda x: x[perm].reshape((cfg.num_minibatches, cfg.minibatch_size, *x.shape[1:])),
            batch,
        )
        return jax.lax.scan(minibatch_step, carry, shuffled)

    (params, opt_state), metrics = jax.lax.scan(
        epoch, (params, opt_state), jax.random.split(key, cfg.num_epochs)
    )
    return params, opt_state, jax.tree.map(jnp.mean, metrics)


def iteration(env, env_params, network, optimizer, cfg: PPOConfig, learner, env_steps,
              k_roll, k_upd, action_fn: Callable | None = None,
              reward_fn: Callable | None = None, extra_loss: Callable | None = None):
    """One PPO iteration of a `learner` (a struct with `params`, `opt_state`, `env_state`,
    `obs`, `mask`, `kl_coeff` and `.replace`: the student's TrainState, the ART teacher's
    state): collect `cfg.rollout_length` steps, GAE, the update, RLlib's KL rule.
    `env_steps` (the learner's steps so far) reads the entropy schedule. Returns
    `(learner, traj, last_obs, metrics)`; metrics are `ppo_update`'s plus `entropy_coef`."""

    def policy(obs, mask):  # the `objects` MLP's critic is cheap beside its shared encoding
        logits, value = network.apply(learner.params, obs, mask)
        return (logits, value) if network.compact_features else logits

    def value_fn(obs):
        return network.apply(learner.params, obs, method=ActorCritic.value)

    (env_state, obs, mask), traj = rollout(
        env, env_params, policy, value_fn, learner.env_state, learner.obs, learner.mask,
        k_roll, cfg.rollout_length, action_fn=action_fn, reward_fn=reward_fn,
    )
    if network.compact_features:
        # Encoded once here, read by every epoch's minibatches.
        def encode(o):
            return network.apply(learner.params, o, method=ActorCritic.features)

        def loss_apply(p, x, m):
            return network.apply(p, x, m, method=ActorCritic.from_features)
    else:  # grid inputs as they are
        encode, loss_apply = None, network.apply
    batch = make_batch(traj, value_fn(obs), cfg, encode=encode,
                       keep_obs=extra_loss is not None)
    entropy_coef = piecewise(cfg.entropy_schedule, cfg.entropy_coef, env_steps)
    params, opt_state, m = ppo_update(
        learner.params, learner.opt_state, optimizer, loss_apply, batch, k_upd, cfg,
        learner.kl_coeff, entropy_coef, extra_loss,
    )
    learner = learner.replace(
        params=params, opt_state=opt_state, env_state=env_state, obs=obs, mask=mask,
        kl_coeff=adapt_kl_coeff(learner.kl_coeff, m["kl"], cfg),
    )
    return learner, traj, obs, {**m, "entropy_coef": entropy_coef}


def adapt_kl_coeff(kl_coeff, kl, cfg: PPOConfig):
    """RLlib's rule: x1.5 when KL > 2 x target, x0.5 when KL < 0.5 x target."""
    return jnp.where(
        kl > 2.0 * cfg.kl_target,
        kl_coeff * 1.5,
        jnp.where(kl < 0.5 * cfg.kl_target, kl_coeff * 0.5, kl_coeff),
    )
