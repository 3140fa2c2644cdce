"""Evaluation rollouts: one episode per environment copy, the paper's statistics per episode.

`evaluate_policy` plays `num_episodes` episodes in parallel (one per env copy, no
auto-reset) until every episode has ended (or the env's step limit) and returns each
episode's return, length and the env's statistics (e.g. USAR's `rubble_removed`,
`victim_found`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from artjax.run import launch
from artjax.run.errors import RunError


def evaluate_policy(
    env,
    params,
    policy: Callable,
    key: jax.Array,
    num_episodes: int,
    max_steps: int | None = None,
    policy_params=None,
) -> dict[str, np.ndarray]:
    """Play one episode per copy with `policy(key, obs, mask) -> actions` (batched), or,
    with `policy_params`, `policy(policy_params, key, obs, mask)`.

    `max_steps` bounds the loop (default: the task's step limit, read on the host); the
    loop stops as soon as every episode has ended, so a policy that finishes in 40 steps
    does not pay for the 500-step limit. The env's task params and `policy_params` are
    arguments of the compiled program, not constants: evaluations of same-shaped policies
    (a sweep's members, the same teacher in several figures) compile once and hit the
    persistent compilation cache after that.
    Returns numpy arrays of shape (num_episodes,): `episode_return`, `episode_length` and
    each of `env.stat_names`, and `completed` (the episode ended within the bound).
    """
    steps = int(params.max_steps) if max_steps is None else int(max_steps)
    limit = max_parallel_episodes(env)
    if limit is not None and num_episodes > limit:
        # Batches of equal size (one compile), the surplus of the last dropped.
        batches = -(-num_episodes // limit)
        size = -(-num_episodes // batches)
        parts = [evaluate_policy(env, params, policy, jax.random.fold_in(key, i), size,
                                 max_steps, policy_params) for i in range(batches)]
        return {k: np.concatenate([p[k] for p in parts])[:num_episodes] for k in parts[0]}
    if policy_params is None:
        policy_params, policy = (), _without_params(policy)
    play = _player(env, policy, num_episodes, steps)
    stats, done = play(key, params, policy_params)
    out = {k: np.asarray(v) for k, v in stats.items()}
    out["completed"] = np.asarray(done)
    return out


def _without_params(policy):
    def with_params(_, key, obs, mask):
        return policy(key, obs, mask)

    return with_params


@functools.lru_cache(maxsize=64)
def _player(env, policy, num_episodes: int, steps: int):
    """The jitted `play(key, env_params, policy_params) -> (stats, done)`."""
    names = ("episode_return", "episode_length", *env.stat_names)

    def play(key, params, policy_params):
        k_reset, k_run = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(k_reset, num_episodes), params
        )
        mask = jax.vmap(env.action_mask, in_axes=(0, None))(state, params)
        done = jnp.zeros((num_episodes,), dtype=bool)
        stats = {k: jnp.zeros((num_episodes,), jnp.float32) for k in names}
        step_keys = jax.random.split(k_run, steps)  # step t's key, however long it runs

        def body(carry):
            t, obs, state, mask, done, stats = carry
            k_act, k_env = jax.random.split(step_keys[t])
            action = policy(policy_params, k_act, obs, mask)
            obs, state, _, te, tr, info = jax.vmap(env.transition, in_axes=(0, 0, 0, None))(
                jax.random.split(k_env, num_episodes), state, action, params
            )
            ends = (te | tr) & ~done
            stats = {n: jnp.where(ends, info[n].astype(jnp.float32), stats[n]) for n in names}
            return t + 1, obs, state, info["action_mask"], done | te | tr, stats

        def running(carry):
            t, *_, done, _ = carry
            return (t < steps) & ~jnp.all(done)

        carry = (jnp.int32(0), obs, state, mask, done, stats)
        _, _, _, _, done, stats = jax.lax.while_loop(running, body, carry)
        return stats, done

    return jax.jit(play)


def max_parallel_episodes(env) -> int | None:
    """Episodes to play at once in `env`, or None for no bound. An env with a host pool of
    emulators (Skiing) has `max_emulators` of them, each reset takes fresh ones and a full
    pool recycles the least recently stepped: evaluate in batches of at most half of it,
    so an evaluation never needs more than the pool holds, nor takes emulators from a
    training batch that shares the pool."""
    capacity = getattr(getattr(env, "pool", None), "capacity", None)
    return max(1, int(capacity) // 2) if capacity else None


def sampler(network):
    """`policy(net_params, key, obs, mask)`: sample the network's (masked) policy."""

    def policy(net_params, key, obs, mask):
        logits, _ = network.apply(net_params, obs, mask)
        return jax.random.categorical(key, logits)

    return policy


def summarise(stats: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean and standard error of each statistic."""
    out = {}
    for k, v in stats.items():
        v = np.asarray(v, dtype=np.float64)
        out[k] = float(v.mean())
        out[k + "_se"] = float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0
    return out


def evaluate_run(run_dir, episodes: int, seed: int = 12345, task: str | None = None) -> dict:
    """Evaluate each seed's final policy of a run (sampled actions) on its task, or on
    `task` (e.g. a source-trained agent on the target task); write `eval.json` (another
    task: `eval_TASK.json`). A sweep's members are evaluated on their own tasks (`task`
    not allowed) and aggregated per task: `per_task[TASK]` holds `per_seed` and
    `aggregate` as a single-task run's file does."""
    import json
    from pathlib import Path

    cfg, trainer, env, state = launch.open_run(run_dir)
    if cfg.sweep_tasks and task is not None:
        raise RunError(f"--task: {run_dir} is a sweep over {', '.join(cfg.sweep_tasks)}; its "
                       "members are evaluated on their own tasks, so drop --task")
    task = task or cfg.task
    if task not in env.task_names():
        raise RunError(f"--task: unknown task {task!r} for env {cfg.env!r}; known tasks: "
                       f"{', '.join(env.task_names())}")
    per_task: dict[str, dict] = {}
    policy = sampler(trainer.network)
    for i, (member_task, member_seed) in enumerate(cfg.members):
        net_params = jax.tree.map(lambda x, i=i: x[i], state.params)
        on = member_task if cfg.sweep_tasks else task
        # Seed s's evaluation key is the same whatever its task (and as in a plain run).
        stats = evaluate_policy(env, env.task(on), policy,
                                jax.random.PRNGKey(seed + member_seed - cfg.seed), episodes,
                                policy_params=net_params)
        per_task.setdefault(on, {})[str(member_seed)] = summarise(stats)
    tables = {t: {"per_seed": ps, "aggregate": _aggregate(ps)} for t, ps in per_task.items()}
    result = {"env": cfg.env, "task": task, "trained_on": cfg.task, "episodes": episodes}
    if cfg.sweep_tasks:
        result = {"env": cfg.env, "tasks": list(cfg.sweep_tasks), "episodes": episodes,
                  "per_task": tables}
    else:
        result.update(tables[task])
    name = "eval.json" if task == cfg.task or cfg.sweep_tasks else f"eval_{task}.json"
    result["file"] = str(Path(run_dir, name))
    Path(result["file"]).write_text(json.dumps(result, indent=1))
    return result


def _aggregate(per_seed: dict[str, dict]) -> dict[str, float]:
    """Mean over seeds of each statistic's per-seed mean, with its standard error."""
    keys = next(iter(per_seed.values())).keys()
    means = {k: [s[k] for s in per_seed.values()] for k in keys if not k.endswith("_se")}
    aggregate = {}
    for k, v in means.items():
        aggregate[k] = float(np.mean(v))
        aggregate[k + "_se"] = float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0
    return aggregate
