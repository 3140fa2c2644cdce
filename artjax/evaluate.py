"""Evaluation rollouts: one episode per environment copy, the paper's statistics per episode.

`evaluate_policy` plays `num_episodes` episodes in parallel (one per env copy, no
auto-reset) for the env's full step limit and returns each episode's return, length and the
env's statistics (e.g. USAR's `rubble_removed`, `victim_found`).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np


def evaluate_policy(
    env,
    params,
    policy: Callable[[jax.Array, jax.Array, jax.Array], jax.Array],
    key: jax.Array,
    num_episodes: int,
    max_steps: int | None = None,
) -> dict[str, np.ndarray]:
    """Play one episode per copy with `policy(key, obs, mask) -> actions` (batched).

    `max_steps` bounds the scan (default: the task's step limit, read on the host).
    Returns numpy arrays of shape (num_episodes,): `episode_return`, `episode_length` and
    each of `env.stat_names`.
    """
    steps = int(params.max_steps) if max_steps is None else int(max_steps)
    names = ("episode_return", "episode_length", *env.stat_names)

    def play(key):
        k_reset, k_run = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(k_reset, num_episodes), params
        )
        mask = jax.vmap(env.action_mask, in_axes=(0, None))(state, params)
        done = jnp.zeros((num_episodes,), dtype=bool)
        stats = {k: jnp.zeros((num_episodes,), jnp.float32) for k in names}

        def body(carry, k):
            obs, state, mask, done, stats = carry
            k_act, k_env = jax.random.split(k)
            action = policy(k_act, obs, mask)
            obs, state, _, te, tr, info = jax.vmap(env.transition, in_axes=(0, 0, 0, None))(
                jax.random.split(k_env, num_episodes), state, action, params
            )
            ends = (te | tr) & ~done
            stats = {n: jnp.where(ends, info[n].astype(jnp.float32), stats[n]) for n in names}
            return (obs, state, info["action_mask"], done | te | tr, stats), None

        (_, _, _, done, stats), _ = jax.lax.scan(
            body, (obs, state, mask, done, stats), jax.random.split(k_run, steps)
        )
        return stats, done

    stats, done = jax.jit(play)(key)
    out = {k: np.asarray(v) for k, v in stats.items()}
    out["completed"] = np.asarray(done)
    return out


def summarise(stats: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean and standard error of each statistic."""
    out = {}
    for k, v in stats.items():
        v = np.asarray(v, dtype=np.float64)
        out[k] = float(v.mean())
        out[k + "_se"] = float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0
    return out


def evaluate_run(run_dir, episodes: int, seed: int = 12345) -> dict:
    """Evaluate each seed's final policy of a run (sampled actions); write `eval.json`."""
    import json
    from pathlib import Path

    from artjax.runner import load_run

    cfg, trainer, env, state = load_run(run_dir)
    params_env = env.task(cfg.task)
    per_seed = {}
    for i in range(cfg.seeds):
        net_params = jax.tree.map(lambda x, i=i: x[i], state.params)

        def policy(key, obs, mask, net_params=net_params):
            logits, _ = trainer.network.apply(net_params, obs, mask)
            return jax.random.categorical(key, logits)

        stats = evaluate_policy(env, params_env, policy, jax.random.PRNGKey(seed + i), episodes)
        per_seed[str(cfg.seed + i)] = summarise(stats)
    keys = next(iter(per_seed.values())).keys()
    means = {k: [s[k] for s in per_seed.values()] for k in keys if not k.endswith("_se")}
    aggregate = {}
    for k, v in means.items():
        aggregate[k] = float(np.mean(v))
        aggregate[k + "_se"] = float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0
    result = {"env": cfg.env, "task": cfg.task, "episodes": episodes, "per_seed": per_seed,
              "aggregate": aggregate}
    Path(run_dir, "eval.json").write_text(json.dumps(result, indent=1))
    return result
