"""D_T as the authors built it: a random policy's coverage, the teacher's rewarded steps and
near-miss negatives (SPEC.md, "How the authors' code actually adapts the teacher").

The teacher's reward model M is regression on D_T, so what D_T covers decides where M may
invent reward. The authors' USAR D_T was 10,000 episodes of a uniformly random policy, every
rewarded transition, and near misses of the rewarded ones labelled 0 (the same state with
the agent turned or another action). Here the near misses are labelled with the env's own
reward of that (s, a) (`Environment.transition`), which is 0 nearly always, so a near miss
never teaches M a wrong label. Everything is static-shaped: samples that are not part of
D_T (the teacher's unrewarded steps where only rewarded ones are kept, the near misses not
drawn) are marked invalid and skipped by `reward_model.fit`.

Pure JAX envs only (the collection steps `env.step` under `vmap`, states kept for the near
misses); Skiing's host emulators collect D_T with `ppo.rollout` as the plain recipe does.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from artjax.reward_model import Samples


def rollout(env, env_params, policy: Callable, key: jax.Array, num_envs: int, length: int):
    """`length` steps of `num_envs` envs under `policy(obs, mask) -> logits` (None: uniform
    over the legal actions): `(obs, states, action, reward)`, each flattened to
    `num_envs * length` samples in time-major order."""
    k_reset, k_steps = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(k_reset, num_envs), env_params)
    mask = jax.vmap(env.action_mask, in_axes=(0, None))(state, env_params)

    def step(carry, k):
        obs, state, mask = carry
        k_act, k_env = jax.random.split(k)
        logits = jnp.zeros(mask.shape, jnp.float32) if policy is None else policy(obs, mask)
        action = jax.random.categorical(k_act, jnp.where(mask, logits, -jnp.inf)).astype(
            jnp.int32)
        next_obs, next_state, reward, _, _, info = jax.vmap(
            env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(k_env, num_envs), state, action, env_params)
        return (next_obs, next_state, info["action_mask"]), (obs, state, action, reward)

    _, (obs, states, action, reward) = jax.lax.scan(
        step, (obs, state, mask), jax.random.split(k_steps, length))
    flat = lambda x: x.reshape((-1, *x.shape[2:]))  # noqa: E731
    return flat(obs), jax.tree.map(flat, states), flat(action), flat(reward)


def near_misses(env, env_params, key: jax.Array, obs, states, action, reward, prob: float):
    """One near miss per sample (`env.near_miss`), labelled with the env's reward of it:
    `(Samples, valid)`, valid where the sample's reward is non-zero and a coin of
    probability `prob` says so."""
    n = action.shape[0]
    k_coin, k_miss, k_step = jax.random.split(key, 3)
    m_obs, m_state, m_action = jax.vmap(env.near_miss, in_axes=(0, 0, 0, 0, None))(
        jax.random.split(k_miss, n), obs, states, action, env_params)
    m_reward = jax.vmap(env.transition, in_axes=(0, 0, 0, None))(
        jax.random.split(k_step, n), m_state, m_action, env_params)[2]
    valid = (reward != 0) & (jax.random.uniform(k_coin, (n,)) < prob)
    return Samples(obs=m_obs, action=m_action, reward=m_reward), valid


def collect(env, env_params, teacher_policy: Callable, key: jax.Array, num_envs: int, *,
            teacher_steps: int, random_steps: int, rewarded_only: bool,
            near_miss_prob: float) -> tuple[Samples, jax.Array]:
    """D_T: `(samples, valid)` with the raw rewards, in the order random-policy steps,
    teacher steps, near misses of both. `teacher_steps` / `random_steps` are rounded up to
    whole rollouts of `num_envs`; `rewarded_only` keeps only the teacher's rewarded steps."""
    k_teacher, k_random, k_miss = jax.random.split(key, 3)
    parts, valids = [], []
    if random_steps:
        o, s, a, r = rollout(env, env_params, None, k_random, num_envs,
                             -(-random_steps // num_envs))
        parts.append((o, s, a, r))
        valids.append(jnp.ones(r.shape, bool))
    o, s, a, r = rollout(env, env_params, teacher_policy, k_teacher, num_envs,
                         max(1, -(-teacher_steps // num_envs)))
    parts.append((o, s, a, r))
    valids.append((r != 0) if rewarded_only else jnp.ones(r.shape, bool))
    cat = lambda *xs: jnp.concatenate(xs)  # noqa: E731
    obs, states, action, reward = (jax.tree.map(cat, *[p[i] for p in parts])
                                   for i in range(4))
    valid = jnp.concatenate(valids)
    samples = Samples(obs=obs, action=action, reward=reward)
    if near_miss_prob > 0:
        miss, miss_valid = near_misses(env, env_params, k_miss, obs, states, action, reward,
                                       near_miss_prob)
        samples = jax.tree.map(cat, samples, miss)
        valid = jnp.concatenate([valid, miss_valid])
    return samples, valid


def pack(samples: Samples, valid: jax.Array, size: int) -> tuple[Samples, jax.Array]:
    """The valid samples first, in their order, in `size` slots: `(samples, valid)`. The
    fit's cost follows the slot count under `vmap`, and D_T's valid samples are few beside
    its slots (the teacher's unrewarded steps and the undrawn near misses); where more than
    `size` are valid, the last ones (near misses) are dropped."""
    order = jnp.argsort(~valid, stable=True)[:size]
    return jax.tree.map(lambda x: x[order], samples), valid[order]

