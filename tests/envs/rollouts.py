"""Random legal play, vmapped and scanned, returned as numpy for invariant checks."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np


@functools.cache
def _runner(env, num_envs: int, num_steps: int):
    """One compiled player per (env, sizes): tests that share sizes share the compile."""

    def one_step(params, carry, k):
        obs, state, mask = carry
        k_act, k_env = jax.random.split(k)
        action = jax.random.categorical(k_act, jnp.where(mask, 0.0, -jnp.inf))
        nobs, nstate, r, te, tr, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(k_env, num_envs), state, action, params
        )
        out = dict(
            state=state, obs=obs, mask=mask, action=action, reward=r, terminated=te,
            truncated=tr, next_obs=nobs, next_state=nstate, **info,
        )
        return (nobs, nstate, info["action_mask"]), out

    @jax.jit
    def run(key, params):
        k0, k1 = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, num_envs), params)
        mask = jax.vmap(env.action_mask, in_axes=(0, None))(state, params)
        _, traj = jax.lax.scan(
            functools.partial(one_step, params), (obs, state, mask), jax.random.split(k1, num_steps)
        )
        return traj

    return run


def random_legal_rollout(env, params, key, num_envs: int, num_steps: int):
    """Play uniformly random legal actions; returns a dict of (T, N, ...) numpy arrays.

    Keys: `state` (the state each action was taken in, a pytree), `obs` (its observation),
    `mask` (its action mask), `action`, `reward`, `terminated`, `truncated`, `next_obs`,
    `next_state` (after auto-reset) and every `info` entry.
    """
    return jax.tree.map(np.asarray, _runner(env, num_envs, num_steps)(key, params))
