"""The nearest JAX peer of our Pacman: Jumanji's `PacMan-v1`, played the same way.

Jumanji (InstaDeep) ships a pure-JAX Pac-Man with its own 31x28 maze, four ghosts with
scatter/chase modes and a grid observation. It is not the Berkeley CS188 game our `pacman`
implements (SPEC.md), so the comparison is of stepping cost between two JAX Pac-Man
engines, not of identical dynamics. To match `envs.Environment.step`, which auto-resets in
the same step, the env is wrapped in Jumanji's `AutoResetWrapper`; actions are uniformly
random among the legal ones (Jumanji's `action_mask`), as for our envs in
`benchmarks/env_throughput.py`.

Jumanji is a benchmark-only dependency (`pip install -e '.[bench]'`); this module imports
it lazily so the rest of the benchmarks run without it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def available() -> bool:
    """Whether jumanji (and its dm-tree dependency) imports."""
    try:
        import jumanji  # noqa: F401
        import jumanji.wrappers  # noqa: F401
    except ImportError:
        return False
    return True


def runner(num_envs: int, num_steps: int, env_id: str = "PacMan-v1"):
    """A jitted `key -> total reward` playing random legal actions for num_steps."""
    import jumanji
    from jumanji.wrappers import AutoResetWrapper

    env = AutoResetWrapper(jumanji.make(env_id))

    def body(carry, key):
        state, mask, total = carry
        action = jax.random.categorical(key, jnp.where(mask, 0.0, -jnp.inf))
        state, timestep = jax.vmap(env.step)(state, action)
        # Every observation field is read (a learner would), as our envs' benchmark reads
        # theirs, so XLA computes them on both sides.
        seen = sum(x.astype(jnp.float32).sum() for x in jax.tree.leaves(timestep.observation))
        return (state, timestep.observation.action_mask,
                total + timestep.reward.sum() + 0.0 * seen), None

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        state, timestep = jax.vmap(env.reset)(jax.random.split(k0, num_envs))
        carry = (state, timestep.observation.action_mask, jnp.float32(0))
        (_, _, total), _ = jax.lax.scan(body, carry, jax.random.split(k1, num_steps))
        return total

    return run
