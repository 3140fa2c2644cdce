"""gymnasium adapters, for users of other RL libraries.

`to_gymnasium(env, params)` is a single `gymnasium.Env` (no auto-reset, as gymnasium
expects; passes `gymnasium.utils.env_checker.check_env`); `to_gymnasium_vector(env,
params, num_envs)` is a `gymnasium.vector.VectorEnv` stepping all copies in one jitted,
vmapped call with same-step auto-reset (`info["final_obs"]` holds the ending observation).
Both draw their JAX keys from the seed given to `reset`, so the same seed gives the same
episodes. `info["action_mask"]` is the legal-action mask of the returned observation.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from envs.core import Environment


def _observation_space(env: Environment) -> spaces.Box:
    return spaces.Box(
        low=env.observation_low,
        high=env.observation_high,
        shape=env.observation_shape,
        dtype=np.dtype(env.observation_dtype),
    )


def _to_numpy(tree) -> dict[str, Any]:
    return {k: np.asarray(v) for k, v in tree.items()}


def _seed_key(seed: int | None) -> jax.Array:
    if seed is None:
        seed = int(np.random.SeedSequence().entropy % (2**31))
    return jax.random.key(int(seed))


def _check_action(space: spaces.Space, action) -> None:
    """Integers inside the action space pass; anything else is a ValueError saying why."""
    arr = np.asarray(action)
    ok = arr.dtype.kind in "iu" and arr.shape == space.shape
    if ok:
        ok = space.contains(arr.astype(np.int64))
    if not ok:
        raise ValueError(
            f"invalid action {action!r}: expected an integer in [0, {space.n})"
            if isinstance(space, spaces.Discrete)
            else f"invalid actions {action!r}: expected {space}"
        )


class GymnasiumEnv(gymnasium.Env):
    """One artjax environment as a `gymnasium.Env` with fixed task params."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, env: Environment, params=None, seed: int | None = None, render_mode=None):
        self.env = env
        self.params = env.default_params if params is None else params
        self.observation_space = _observation_space(env)
        self.action_space = spaces.Discrete(env.num_actions)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self._key = _seed_key(seed)
        self._state = None
        self._reset = jax.jit(env.reset)
        self._transition = jax.jit(env.transition)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = _seed_key(seed)
        self._key, sub = jax.random.split(self._key)
        obs, self._state = self._reset(sub, self.params)
        mask = self.env.action_mask(self._state, self.params)
        return np.asarray(obs), {"action_mask": np.asarray(mask, dtype=np.int8)}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        _check_action(self.action_space, action)
        self._key, sub = jax.random.split(self._key)
        obs, self._state, reward, terminated, truncated, info = self._transition(
            sub, self._state, jnp.int32(int(action)), self.params
        )
        info = _to_numpy(info)
        info["action_mask"] = info["action_mask"].astype(np.int8)
        return np.asarray(obs), float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self._state is None:
            return None
        return np.asarray(self.env.render(self._state))


class GymnasiumVectorEnv(VectorEnv):
    """`num_envs` copies stepped by one jitted `vmap`; same-step auto-reset."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, env: Environment, params=None, num_envs: int = 8, seed: int | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.env = env
        self.params = env.default_params if params is None else params
        self.num_envs = num_envs
        self.single_observation_space = _observation_space(env)
        self.single_action_space = spaces.Discrete(env.num_actions)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)
        self._key = _seed_key(seed)
        self._state = None
        self._reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
        self._step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._key = _seed_key(seed)
        self._key, sub = jax.random.split(self._key)
        obs, self._state = self._reset(jax.random.split(sub, self.num_envs), self.params)
        mask = jax.vmap(self.env.action_mask, in_axes=(0, None))(self._state, self.params)
        return np.asarray(obs), {"action_mask": np.asarray(mask, dtype=np.int8)}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        _check_action(self.action_space, actions)
        self._key, sub = jax.random.split(self._key)
        obs, self._state, reward, terminated, truncated, info = self._step(
            jax.random.split(sub, self.num_envs),
            self._state,
            jnp.asarray(actions, dtype=jnp.int32),
            self.params,
        )
        info = _to_numpy(info)
        info["action_mask"] = info["action_mask"].astype(np.int8)
        return (
            np.asarray(obs),
            np.asarray(reward),
            np.asarray(terminated),
            np.asarray(truncated),
            info,
        )


def to_gymnasium(env: Environment, params=None, seed: int | None = None, render_mode=None):
    """A `gymnasium.Env` of `env` on the task `params` (default: the target task)."""
    return GymnasiumEnv(env, params, seed=seed, render_mode=render_mode)


def to_gymnasium_vector(env: Environment, params=None, num_envs: int = 8, seed: int | None = None):
    """A `gymnasium.vector.VectorEnv` of `num_envs` copies on the task `params`."""
    return GymnasiumVectorEnv(env, params, num_envs=num_envs, seed=seed)
