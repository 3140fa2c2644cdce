"""The environment protocol every artjax environment follows (gymnax-1.0 shaped).

An environment object holds only static structure (layout, sizes); everything a task may
vary (reward weights, goal, step limit) lives in a `params` pytree, so a source and a
target task are two params values of one environment and a reward sweep is a `vmap` over
params. All methods are pure functions of their arguments: jittable and vmappable.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

# Keys every env's `info` carries, besides its own episode statistics.
EPISODE_KEYS = ("episode_return", "episode_length")


def first_half(n: int) -> int:
    """Envs in the first half-batch of a pipelined rollout of `n` envs (the larger half)."""
    return (n + 1) // 2


class Environment:
    """Base class: subclasses implement `reset_env`, `step_env`, `action_mask` and the tasks.

    Contract for subclasses:
      * `reset_env(key, params) -> (obs, state)`; the state is a `flax.struct` dataclass with
        int32 `time` (steps taken in the episode) and float32 `episode_return` fields.
      * `step_env(key, state, action, params) -> (obs, state, events, terminated, truncated,
        stats)` for one step without reset; `state.time` already incremented; `stats` maps each
        name of `stat_names` to the episode statistic as it stands after this step.
      * `reward(events, state, params) -> float32`: the reward of this step's events, where
        `state` is the post-step state (for time decay).
    The base class adds the reward, the episode bookkeeping and the same-step auto-reset.
    """

    name: str = "env"
    num_actions: int
    observation_shape: tuple[int, ...]
    observation_dtype: Any = jnp.uint8
    observation_low: int | float = 0
    observation_high: int | float = 255
    event_names: tuple[str, ...] = ()
    stat_names: tuple[str, ...] = ()
    default_task: str = "target"
    has_action_mask: bool = False
    # True where `step` should encode the observation of the state it returns (`observe`)
    # instead of selecting between the ended step's and the reset's encodings (the reset's
    # own encoding is then dead code). Cheaper where the encoding is a few writes into a
    # grid (USAR, navigation), dearer for Pacman's feature search, so it is opt-in
    # (benchmarks/RESULTS.md, "Environments").
    observe_returned_state: bool = False

    # --- tasks -------------------------------------------------------------------------
    def _tasks(self) -> Mapping[str, Any]:
        raise NotImplementedError

    def task_names(self) -> tuple[str, ...]:
        """Names accepted by `task`."""
        return tuple(self._tasks())

    def task(self, name: str):
        """The params pytree of a named task (the reward weights, goal and step limit)."""
        tasks = self._tasks()
        if name not in tasks:
            raise ValueError(
                f"unknown task {name!r} for env {self.name!r}; known tasks: "
                f"{', '.join(tasks)}"
            )
        return tasks[name]

    @property
    def default_params(self):
        """The student's target task."""
        return self.task(self.default_task)

    # --- subclass hooks ----------------------------------------------------------------
    def reset_env(self, key: jax.Array, params):
        raise NotImplementedError

    def step_env(self, key: jax.Array, state, action: jax.Array, params):
        raise NotImplementedError

    def reward(self, events: jax.Array, state, params) -> jax.Array:
        return jnp.dot(events, params.reward_weights)

    def action_mask(self, state, params) -> jax.Array:
        """Legal actions of `state` as a bool vector (all True where the env has no mask)."""
        return jnp.ones((self.num_actions,), dtype=bool)

    def observe(self, state, params=None) -> jax.Array:
        """The observation of `state`, where an env can compute it from the state alone (its
        `reset_env` then returns `observe(state, params)`)."""
        raise NotImplementedError(f"{self.name} has no observe(state)")

    def retask(self, state, params):
        """`state` as the task of `params` would have it: the identity, except where an env
        copies part of its task into the state at reset (navigation's goal), so that two
        tasks' rewards can be compared on the same state."""
        return state

    def render(self, state) -> jax.Array:
        raise NotImplementedError(f"{self.name} has no renderer")

    def near_miss(self, key: jax.Array, obs: jax.Array, state, action: jax.Array, params):
        """A near miss of the step `(state, action)`: `(obs, state, action)` of the same
        state with another legal action, drawn uniformly (`action` itself where no other is
        legal). The authors' negatives for a reward model: what the rewarded step looks
        like when it should not pay (label it with `transition`'s reward)."""
        mask = self.action_mask(state, params)
        others = mask & (jnp.arange(self.num_actions) != action)
        other = jax.random.categorical(key, jnp.where(others, 0.0, -jnp.inf))
        return obs, state, jnp.where(others.any(), other, action).astype(jnp.int32)

    # --- public API --------------------------------------------------------------------
    def reset(self, key: jax.Array, params=None):
        """Start an episode: `(obs, state)`."""
        params = self.default_params if params is None else params
        return self.reset_env(key, params)

    def transition(self, key: jax.Array, state, action: jax.Array, params=None):
        """One step without auto-reset (what a single gymnasium env does).

        Returns `(obs, state, reward, terminated, truncated, info)`; `info` holds `events`,
        `action_mask` of the returned state, and the episode statistics as they stand.
        """
        params = self.default_params if params is None else params
        action = jnp.asarray(action, dtype=jnp.int32)
        return self._transition_from(state, params, *self.step_env(key, state, action, params))

    def _transition_from(self, state, params, obs, new_state, events, terminated, truncated,
                         stats):
        """`transition`'s result from `step_env`'s outputs (the reward and the info)."""
        reward = self.reward(events, new_state, params).astype(jnp.float32)
        new_state = new_state.replace(episode_return=state.episode_return + reward)
        info = {
            "events": events.astype(jnp.float32),
            "action_mask": self.action_mask(new_state, params),
            "episode_return": new_state.episode_return,
            "episode_length": new_state.time,
            **stats,
        }
        return obs, new_state, reward, terminated, truncated, info

    def step(self, key: jax.Array, state, action: jax.Array, params=None):
        """One step with same-step auto-reset.

        When the episode ends (`terminated | truncated`), the returned `obs` and `state`
        are those of a fresh episode; `info["final_obs"]` is the observation that ended the
        episode (equal to `obs` otherwise), for bootstrapping truncations.
        `info["episode_done"]` marks the steps that ended an episode; the episode statistics
        (`episode_return`, `episode_length` and the env's `stat_names`) hold that episode's
        values there and 0 elsewhere, so `sum(stat) / sum(episode_done)` is a mean over
        completed episodes. `info["action_mask"]` is the mask of the returned `obs`.
        """
        params = self.default_params if params is None else params
        key_step, key_reset = jax.random.split(key)
        obs_end, state_end, reward, terminated, truncated, info = self.transition(
            key_step, state, action, params
        )
        obs_new, state_new = self.reset_env(key_reset, params)
        done = jnp.logical_or(terminated, truncated)
        state = jax.tree.map(lambda a, b: jnp.where(done, a, b), state_new, state_end)
        if self.observe_returned_state:
            obs = self.observe(state, params)
        else:
            obs = jnp.where(done, obs_new, obs_end)
        for k in (*EPISODE_KEYS, *self.stat_names):
            info[k] = jnp.where(done, info[k], jnp.zeros_like(info[k]))
        info["action_mask"] = self.action_mask(state, params)
        info["final_obs"] = obs_end
        info["episode_done"] = done
        return obs, state, reward, terminated, truncated, info

    # --- a step in two halves (the pipelined rollout of `artjax.ppo.rollout`) ------------
    pipelined = False  # True where `step_begin` starts work that runs on while JAX goes on

    def step_begin(self, key: jax.Array, state, action: jax.Array, params=None):
        """Start `step(key, state, action, params)`; `step_finish` of the result gives its
        outputs. A pure JAX env defers the whole step to `step_finish`; a host-backed env
        (Skiing) sends the step to its emulators here and returns at once, so the caller
        can compute something else (the other half-batch's policy) while they run."""
        return (key, state, action)

    def step_finish(self, pending, params=None, after=None):
        """The outputs of `step` for `pending` (from `step_begin`). `after` (int32) is only
        a data dependence: the finish comes after whatever computed it (see
        `pending_token`)."""
        key, state, action = pending
        return self.step(key, state, action, params)

    def pending_token(self, pending) -> jax.Array:
        """An int32 that exists only once `pending`'s step has been started (its host
        ticket), to order another half-batch's `step_finish` after this `step_begin`."""
        return jnp.int32(0)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"
