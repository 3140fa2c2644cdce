"""Bidirectional navigation (paper appendix C): one 10x10 room, the goal in a corner.

Same agent, actions, mask and encoding as USAR. The goal corner is part of the task
(params), so the teacher's task (top-left) and the student's (bottom-right) are two params
values. The agent may start on the goal: only moving forward onto it counts, paying
`1 - 0.9 * t / max_steps` and ending the episode. The step limit is a params field because
the authors' teacher-adaptation env used 90 steps and the student's 100.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs import facing_grid as fg
from envs import sampling
from envs.core import Environment
from envs.room_layout import WALL, parse_room_config


@struct.dataclass
class NavigationParams:
    reward_weights: jax.Array  # (1,): goal reached
    goal_pos: jax.Array  # (2,) int32 [x, y]
    max_steps: jax.Array
    time_decay: jax.Array


@struct.dataclass
class NavigationState:
    agent_pos: jax.Array
    agent_dir: jax.Array
    goal_pos: jax.Array
    time: jax.Array
    episode_return: jax.Array


class Navigation(fg.TurnedNearMiss, Environment):
    """`navigation`: tasks `source` (goal top-left) and `target` (goal bottom-right)."""

    event_names = ("goal_reached",)
    stat_names = ("goal_reached",)
    has_action_mask = True
    observe_returned_state = True  # see Environment
    num_actions = fg.NUM_ACTIONS

    def __init__(self, room_size: int = 10, name: str = "navigation"):
        layout = parse_room_config([["wwww"]], room_size)
        self.name = name
        self.layout = layout
        self.observation_shape = (layout.width, layout.height, 3)
        self._walls = jnp.asarray(layout.cells == WALL)
        self._base = jnp.asarray(fg.base_codes(layout.cells))
        self._cells = jnp.asarray(layout.block_cells[0])
        corner = {"top_left": (1, 1), "bottom_right": (room_size, room_size)}
        self._task_table = {
            "source": self.make_params(corner["top_left"]),
            "target": self.make_params(corner["bottom_right"]),
            "source_90": self.make_params(corner["top_left"], max_steps=90),
        }

    @staticmethod
    def make_params(goal, max_steps: int = 100, weight: float = 1.0) -> NavigationParams:
        return NavigationParams(
            reward_weights=jnp.array([weight], dtype=jnp.float32),
            goal_pos=jnp.asarray(goal, dtype=jnp.int32),
            max_steps=jnp.int32(max_steps),
            time_decay=jnp.float32(0.9),
        )

    def _tasks(self):
        return self._task_table

    def reset_env(self, key, params):
        bits = sampling.draw_bits(key, 2)
        state = NavigationState(
            agent_pos=self._cells[sampling.below(bits[0], self._cells.shape[0])],
            agent_dir=sampling.below(bits[1], 4),
            goal_pos=jnp.asarray(params.goal_pos, dtype=jnp.int32),
            time=jnp.int32(0),
            episode_return=jnp.float32(0.0),
        )
        return self.observe(state), state

    def step_env(self, key, state, action, params):
        front = fg.front_cell(state.agent_pos, state.agent_dir)
        moved = (action == fg.FORWARD) & ~self._walls[front[0], front[1]]
        pos = jnp.where(moved, front, state.agent_pos)
        reached = moved & jnp.all(pos == state.goal_pos)
        time = state.time + 1
        new_state = state.replace(
            agent_pos=pos, agent_dir=fg.turn(state.agent_dir, action), time=time
        )
        events = reached.astype(jnp.float32)[None]
        truncated = (time >= params.max_steps) & ~reached
        stats = {"goal_reached": reached.astype(jnp.float32)}
        return self.observe(new_state), new_state, events, reached, truncated, stats

    def retask(self, state, params):
        return state.replace(goal_pos=jnp.asarray(params.goal_pos, dtype=jnp.int32))

    def reward(self, events, state, params):
        return fg.decayed_reward(
            events, params.reward_weights, state.time, params.max_steps, params.time_decay
        )

    def action_mask(self, state, params=None):
        front = fg.front_cell(state.agent_pos, state.agent_dir)
        return fg.minigrid_mask(self._walls[front[0], front[1]], jnp.bool_(False))

    def observe(self, state, params=None) -> jax.Array:
        return fg.encode(
            self._base,
            state.goal_pos[None],
            jnp.array([fg.CODE_GOAL], jnp.uint8),
            state.agent_pos,
            state.agent_dir,
        )

    def render(self, state, tile: int = 12) -> jax.Array:
        return fg.render_codes(self.observe(state), tile)
