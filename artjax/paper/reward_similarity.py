"""How different two rewards are: the paper's D and D_norm (section 5.4) and EPIC.

D = mean over state-action pairs of D(s, a) = |R_1(s, a) - R_2(s, a)|, and
D_norm = D / max D(s, a) (section 5.4). The paper counted its pairs by hand (appendix B:
USAR's 422 "valid" pairs, Ski's 10800, Pacman's 280 cells). Here the pairs are measured,
not counted: states are those a uniformly random legal policy visits from the env's random
resets, every action is tried in each (`env.transition` from the same state and key under
each task's params, so each task's own dynamics and events decide its reward), and both
numbers are averages over those pairs. Where almost every pair has the same reward in both
tasks (sparse events), D is small however large the events; D_norm is D in units of the
largest single difference, as the paper's.

EPIC (Gleave et al. 2021) is the Pearson distance between canonically shaped rewards, so it
is 0 for rewards that differ by a positive scale or a potential-based shaping, and 1 for a
negated one. `epic` works on any reward given as a batched function `R(s, a, s')`; env
rewards and the reward models are functions of (s, a), which it takes as they are.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Pairs(NamedTuple):
    """Visited states with every action tried: rewards (num_states, num_actions) per task,
    the legal-action mask, and the visiting policy's transitions as index arrays (state,
    action taken, next state) within episodes, EPIC's coverage distribution."""

    reward_a: np.ndarray
    reward_b: np.ndarray
    legal: np.ndarray
    s_idx: np.ndarray
    action: np.ndarray
    next_idx: np.ndarray
    obs: np.ndarray | None = None  # the states' observations, for reward models


def visited_states(env, params, key: jax.Array, num_envs: int = 64, steps: int = 64):
    """States (a batched env-state pytree, num_envs * steps of them, index t * num_envs + e)
    of a uniformly random legal policy from random resets, with their observations, action
    masks, the actions taken and whether the step ended an episode."""
    k_reset, k_run = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, num_envs),
                                                        params)

    def step(carry, k):
        state, obs = carry
        k_act, k_env = jax.random.split(k)
        mask = jax.vmap(env.action_mask, in_axes=(0, None))(state, params)
        action = jax.random.categorical(k_act, jnp.where(mask, 0.0, -jnp.inf))
        nxt_obs, nxt, _, _, _, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(k_env, num_envs), state, action, params
        )
        return (nxt, nxt_obs), (state, obs, mask, action, info["episode_done"])

    _, (states, obs, masks, actions, done) = jax.lax.scan(step, (state, obs),
                                                           jax.random.split(k_run, steps))

    def flat(x):
        return x.reshape((-1, *x.shape[2:]))

    return (jax.tree.map(flat, states), flat(obs), flat(masks), actions.reshape(-1),
            done.reshape(-1))


def all_action_rewards(env, params, states, key: jax.Array) -> jax.Array:
    """R(s, a) for every state of `states` and every action: (num_states, num_actions)."""
    n = jax.tree.leaves(states)[0].shape[0]
    keys = jax.random.split(key, n)
    actions = jnp.arange(env.num_actions)

    def per_state(k, s):
        s_task = env.retask(s, params)  # e.g. navigation's goal, copied into the state

        def per_action(a):
            return env.transition(k, s_task, a, params)[2]

        return jax.vmap(per_action)(actions)

    return jax.vmap(per_state)(keys, states)


def state_action_pairs(env, params_a, params_b, key: jax.Array, num_envs: int = 64,
                       steps: int = 64) -> Pairs:
    """The pairs D is measured on: states visited under `params_b` (the student's task),
    every action in each, rewarded by both tasks with the same randomness."""
    k_states, k_rew = jax.random.split(key)
    states, obs, legal, actions, done = jax.jit(visited_states, static_argnums=(0, 3, 4))(
        env, params_b, k_states, num_envs, steps)
    rewards = jax.jit(all_action_rewards, static_argnums=0)
    n = num_envs * steps
    idx = np.arange(n - num_envs)  # every state with a successor in the batch...
    keep = ~np.asarray(done)[idx]  # ...inside the same episode
    return Pairs(
        reward_a=np.asarray(rewards(env, params_a, states, k_rew)),
        reward_b=np.asarray(rewards(env, params_b, states, k_rew)),
        legal=np.asarray(legal),
        s_idx=idx[keep], action=np.asarray(actions)[idx][keep], next_idx=idx[keep] + num_envs,
        obs=np.asarray(obs),
    )


def host_state_action_pairs(env, params_a, params_b, key: jax.Array, num_envs: int = 16,
                            steps: int = 128) -> Pairs:
    """`state_action_pairs` for an env whose state lives on the host (Skiing's emulators),
    which cannot be vmapped over actions: at each visited state the emulators are saved
    (`env.host_state`, ALE cloneState with its RNG), every action is tried from a copy
    restored from them, and the random policy's own action is then taken from another
    copy, all with the same key, so that the step taken is one of the steps tried. Both
    tasks' rewards come from the same tried step (its events), as in the JAX version."""
    if not hasattr(env, "host_state"):
        raise ValueError(f"{env.name} keeps no host state; use state_action_pairs")
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))

    @jax.jit
    def tried(keys, state, action):
        _, new, _, _, _, info = jax.vmap(env.transition, in_axes=(0, 0, 0, None))(
            keys, state, action, params_b)
        reward = jax.vmap(env.reward, in_axes=(0, 0, None))
        return reward(info["events"], new, params_a), reward(info["events"], new, params_b)

    k_reset, k_run = jax.random.split(key)
    obs, state = reset(jax.random.split(k_reset, num_envs), params_b)
    rec = {"obs": [], "a": [], "b": [], "legal": [], "action": [], "done": []}
    for k in jax.random.split(k_run, steps):
        k_act, k_env = jax.random.split(k)
        keys = jax.random.split(k_env, num_envs)
        legal = jax.vmap(env.action_mask, in_axes=(0, None))(state, params_b)
        action = jax.random.categorical(k_act, jnp.where(legal, 0.0, -jnp.inf))
        saved = env.host_state(state)
        ra, rb = zip(*(tried(keys, env.restore_host_state(state, saved),
                             jnp.full((num_envs,), a, jnp.int32))
                       for a in range(env.num_actions)), strict=True)
        rec["obs"].append(np.asarray(obs))
        rec["a"].append(np.stack([np.asarray(r) for r in ra], 1))
        rec["b"].append(np.stack([np.asarray(r) for r in rb], 1))
        rec["legal"].append(np.asarray(legal))
        rec["action"].append(np.asarray(action))
        obs, state, reward, _, _, info = step(keys, env.restore_host_state(state, saved),
                                              action, params_b)
        taken = rec["b"][-1][np.arange(num_envs), rec["action"][-1]]
        if not np.array_equal(np.asarray(reward), taken):  # the emulators did not branch
            raise RuntimeError(f"{env.name}: a step from restored emulators differs from the "
                               "same step tried before; cloneState does not branch exactly")
        rec["done"].append(np.asarray(info["episode_done"]))
    n = num_envs * steps
    idx = np.arange(n - num_envs)
    keep = ~np.concatenate(rec["done"])[idx]
    return Pairs(
        reward_a=np.concatenate(rec["a"]), reward_b=np.concatenate(rec["b"]),
        legal=np.concatenate(rec["legal"]), s_idx=idx[keep],
        action=np.concatenate(rec["action"])[idx][keep], next_idx=idx[keep] + num_envs,
        obs=np.concatenate(rec["obs"]),
    )


def reward_difference(pairs: Pairs, legal_only: bool = True) -> dict:
    """The paper's D and D_norm over `pairs` (legal actions only, by default: the paper
    counted moves into walls and other invalid actions out)."""
    diff = np.abs(pairs.reward_a.astype(np.float64) - pairs.reward_b)
    keep = pairs.legal if legal_only else np.ones_like(pairs.legal)
    d = diff[keep]
    max_d = float(d.max()) if d.size else 0.0
    mean = float(d.mean()) if d.size else 0.0
    return {
        "D": mean,
        "D_norm": mean / max_d if max_d > 0 else 0.0,
        "max_D": max_d,
        "pairs": int(d.size),
        "differing_fraction": float(np.mean(d > 0)) if d.size else 0.0,
    }


# --- EPIC ------------------------------------------------------------------------------------
RewardFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


def canonicalize(reward: RewardFn, obs, action, next_obs, sample_obs, sample_action,
                 gamma: float) -> jax.Array:
    """EPIC's canonically shaped reward at each (s, a, s') of the coverage batch:
    C(R)(s, a, s') = R(s, a, s') + E[gamma R(s', A, S') - R(s, A, S') - gamma R(S, A, S')],
    the expectation over S, S' ~ `sample_obs` (independent, shifted copies) and A ~
    `sample_action`, estimated on all of the m samples. Potential shaping cancels exactly in
    expectation; with a finite sample it cancels up to its Monte Carlo error."""
    m = sample_action.shape[0]
    s_prime = jnp.roll(sample_obs, 1, axis=0)  # S' independent of S within the sample

    def expect_from(x):
        # E_{A, S'} R(x, A, S') for one state x
        xs = jnp.broadcast_to(x, (m, *x.shape))
        return jnp.mean(reward(xs, sample_action, s_prime))

    mean_next = jax.vmap(expect_from)(next_obs)
    mean_here = jax.vmap(expect_from)(obs)
    mean_all = jnp.mean(reward(sample_obs, sample_action, s_prime))
    return reward(obs, action, next_obs) + gamma * mean_next - mean_here - gamma * mean_all


def pearson_distance(x: jax.Array, y: jax.Array) -> float:
    """sqrt((1 - rho) / 2), in [0, 1]; 0 when either side is constant and the other too."""
    x = np.asarray(x, np.float64) - np.mean(x)
    y = np.asarray(y, np.float64) - np.mean(y)
    nx, ny = np.linalg.norm(x), np.linalg.norm(y)
    if nx == 0 or ny == 0:
        return 0.0 if nx == ny else float(np.sqrt(0.5))
    # sqrt((1 - rho) / 2) is half the distance between the unit vectors; computed that way
    # it has no cancellation near rho = 1 (where 1 - rho would leave only rounding noise,
    # whose square root reads ~1e-8 for equivalent rewards).
    return float(np.clip(np.linalg.norm(x / nx - y / ny) / 2.0, 0.0, 1.0))


def epic(reward_a: RewardFn, reward_b: RewardFn, obs, action, next_obs, sample_obs,
         sample_action, gamma: float) -> float:
    """EPIC distance between two rewards on a coverage batch of transitions (s, a, s')."""
    ca = canonicalize(reward_a, obs, action, next_obs, sample_obs, sample_action, gamma)
    cb = canonicalize(reward_b, obs, action, next_obs, sample_obs, sample_action, gamma)
    return pearson_distance(ca, cb)


def epic_tabular(table_a: np.ndarray, table_b: np.ndarray, s_idx: np.ndarray,
                 action: np.ndarray, next_idx: np.ndarray, gamma: float) -> float:
    """EPIC between two rewards of (s, a) tabulated on the same states, (num_states,
    num_actions) each, over the coverage transitions (s_idx, action, next_idx). With
    R(s, a, s') = R(s, a), D_S the tabulated states and D_A uniform over the actions,
    C(R)(s, a, s') = R(s, a) + gamma mean_A R(s', A) - mean_A R(s, A) - gamma mean R."""

    def canon(table):
        t = np.asarray(table, np.float64)
        row = t.mean(axis=1)
        return t[s_idx, action] + gamma * row[next_idx] - row[s_idx] - gamma * row.mean()

    return pearson_distance(canon(table_a), canon(table_b))


def state_action_reward(fn: Callable[[jax.Array, jax.Array], jax.Array]) -> RewardFn:
    """A reward of (s, a) (a reward model, an env's tabulated reward) as R(s, a, s')."""
    return lambda obs, action, next_obs: fn(obs, action)
