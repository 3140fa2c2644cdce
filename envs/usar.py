"""USAR: urban search and rescue in 14 rooms (the paper's main gridworld, SPEC.md "USAR").

The agent searches a 4x4 block of rooms for one victim; rubble lies in some blocks and can
be removed (MiniGrid's toggle). Events are (rubble removed, victim reached); a task weights
them, and an event at step t pays `max(0, w - 0.9 * t / max_steps)`. Reaching the victim
ends the episode; 500 steps truncate it. The source task ignores rubble (weight 0), the
target task values it (0.5), which is the reward difference ART has to discover.

Actions outside the mask behave as in MiniGrid where that is defined: turns turn, forward
into a wall or rubble does not move; pickup, drop and done do nothing, and so does toggle
unless rubble is ahead.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs import facing_grid as fg
from envs import sampling
from envs.core import Environment
from envs.room_layout import WALL, RoomLayout, parse_room_config

# The authors' 14-room layout (SPEC.md): rows of rooms, walls left/top/right/bottom.
USAR_ROOMS = (
    ("wwow", "owow", "owof", "owww"),
    ("wwow", "owow", "ofoo", "owww"),
    ("wwow", "owow", "ooof", "owww"),
    ("wwow", "owow", "ofow", "owww"),
)


@struct.dataclass
class USARParams:
    """A USAR task: weights of (rubble removed, victim reached) and the step limit."""

    reward_weights: jax.Array
    max_steps: jax.Array
    time_decay: jax.Array


@struct.dataclass
class USARState:
    agent_pos: jax.Array  # (2,) int32 [x, y]
    agent_dir: jax.Array  # () int32
    rubble_pos: jax.Array  # (R, 2) int32
    rubble_present: jax.Array  # (R,) bool
    victim_pos: jax.Array  # (2,) int32
    time: jax.Array  # () int32
    episode_return: jax.Array  # () float32


def usar_params(rubble: float, victim: float = 1.0, max_steps: int = 500) -> USARParams:
    return USARParams(
        reward_weights=jnp.array([rubble, victim], dtype=jnp.float32),
        max_steps=jnp.int32(max_steps),
        time_decay=jnp.float32(0.9),
    )


class USAR(fg.TurnedNearMiss, Environment):
    """USAR with `num_rubble` rubble in distinct blocks and one victim (`usar`, `usar10`)."""

    event_names = ("rubble_removed", "victim_reached")
    stat_names = ("rubble_removed", "victim_found")
    has_action_mask = True
    observe_returned_state = True  # see Environment
    num_actions = fg.NUM_ACTIONS

    def __init__(
        self,
        num_rubble: int = 1,
        rooms=USAR_ROOMS,
        room_size: int = 3,
        name: str = "usar",
    ):
        layout: RoomLayout = parse_room_config([list(r) for r in rooms], room_size)
        if not 0 <= num_rubble <= layout.num_blocks:
            raise ValueError(
                f"num_rubble must be in [0, {layout.num_blocks}] (one per block), got {num_rubble}"
            )
        self.name = name
        self.layout = layout
        self.num_rubble = num_rubble
        self.observation_shape = (layout.width, layout.height, 3)
        self._walls = jnp.asarray(layout.cells == WALL)
        self._base = jnp.asarray(fg.base_codes(layout.cells))
        self._block_cells = jnp.asarray(layout.block_cells)
        self._object_ok = jnp.asarray(layout.object_ok)
        if num_rubble == 1:
            self.default_task = "target"
            self._task_table = {"source": usar_params(0.0), "target": usar_params(0.5)}
        else:
            self.default_task = "rubble_0.5"
            self._task_table = {"teacher": usar_params(1.0)}
            for w in (0.5, 0.25, 0.125, 0.0625):
                self._task_table[f"rubble_{w}"] = usar_params(w)

    def _tasks(self):
        return self._task_table

    # --- reset -------------------------------------------------------------------------
    def reset_env(self, key, params):
        nb, ncell, r = self.layout.num_blocks, self.layout.room_size**2, self.num_rubble
        # One bulk draw of as few words as the choices need (`sampling.packed_ints`): the
        # agent's block, cell and direction, the victim's block (and, with one rubble, its
        # block) share words; then a word per cell choice among the allowed cells; with
        # several rubble, one word per block to pick their distinct blocks.
        sizes = (nb, ncell, 4, nb) + ((nb,) if r == 1 else ())
        n_packed = len(sampling.pack_plan(sizes))
        bits = sampling.draw_bits(key, n_packed + 1 + r + (nb if r > 1 else 0))
        a_block, a_cell, agent_dir, v_block, *r_block = sampling.packed_ints(
            bits[:n_packed], sizes)
        v_bits, r_bits = bits[n_packed], bits[n_packed + 1 : n_packed + 1 + r]
        agent_pos = self._block_cells[a_block, a_cell]

        def not_agent(cells):  # (..., n, 2) -> (..., n) bool
            return ~jnp.all(cells == agent_pos, axis=-1)

        # Rubble: distinct blocks, a uniform allowed cell in each (not on the agent).
        if r == 1:
            r_blocks = jnp.stack(r_block)
        else:
            r_blocks = sampling.distinct_subset(bits[n_packed + 1 + r :], r)
        r_cells = self._block_cells[r_blocks]  # (R, n, 2)
        r_ok = self._object_ok[r_blocks] & not_agent(r_cells)
        r_idx = sampling.choose_valid(r_bits, r_ok)
        rubble_pos = jnp.take_along_axis(r_cells, r_idx[:, None, None], axis=1)[:, 0]

        # Victim: any block, independently; not on the agent or on rubble.
        v_cells = self._block_cells[v_block]  # (n, 2)
        on_rubble = jnp.any(jnp.all(v_cells[:, None] == rubble_pos[None], axis=-1), axis=-1)
        v_ok = self._object_ok[v_block] & not_agent(v_cells) & ~on_rubble
        state = USARState(
            agent_pos=agent_pos,
            agent_dir=agent_dir,
            rubble_pos=rubble_pos.astype(jnp.int32),
            rubble_present=jnp.ones((r,), dtype=bool),
            victim_pos=v_cells[sampling.choose_valid(v_bits, v_ok)],
            time=jnp.int32(0),
            episode_return=jnp.float32(0.0),
        )
        return self.observe(state), state

    # --- step --------------------------------------------------------------------------
    def _rubble_ahead(self, state):
        front = fg.front_cell(state.agent_pos, state.agent_dir)
        return state.rubble_present & jnp.all(state.rubble_pos == front, axis=-1), front

    def step_env(self, key, state, action, params):
        ahead, front = self._rubble_ahead(state)
        facing_rubble = jnp.any(ahead)
        blocked = self._walls[front[0], front[1]] | facing_rubble
        moved = (action == fg.FORWARD) & ~blocked
        pos = jnp.where(moved, front, state.agent_pos)
        removed = ahead & (action == fg.TOGGLE)
        reached = moved & jnp.all(pos == state.victim_pos)
        time = state.time + 1
        new_state = state.replace(
            agent_pos=pos,
            agent_dir=fg.turn(state.agent_dir, action),
            rubble_present=state.rubble_present & ~removed,
            time=time,
        )
        events = jnp.stack([jnp.sum(removed), reached]).astype(jnp.float32)
        terminated = reached
        truncated = (time >= params.max_steps) & ~terminated
        num_removed = self.num_rubble - jnp.sum(new_state.rubble_present)
        stats = {
            "rubble_removed": num_removed.astype(jnp.float32) / max(self.num_rubble, 1),
            "victim_found": reached.astype(jnp.float32),
        }
        return self.observe(new_state), new_state, events, terminated, truncated, stats

    def reward(self, events, state, params):
        return fg.decayed_reward(
            events, params.reward_weights, state.time, params.max_steps, params.time_decay
        )

    def action_mask(self, state, params=None):
        ahead, front = self._rubble_ahead(state)
        return fg.minigrid_mask(self._walls[front[0], front[1]], jnp.any(ahead))

    # --- observation -------------------------------------------------------------------
    def observe(self, state, params=None) -> jax.Array:
        """The MiniGrid full-grid encoding (W, H, 3) uint8 of a state."""
        rubble_codes = jnp.where(
            state.rubble_present[:, None],
            jnp.array(fg.CODE_RUBBLE, jnp.uint8),
            jnp.array(fg.CODE_FLOOR, jnp.uint8),
        )
        cells = jnp.concatenate([state.rubble_pos, state.victim_pos[None]])
        codes = jnp.concatenate([rubble_codes, jnp.array([fg.CODE_GOAL], jnp.uint8)])
        return fg.encode(self._base, cells, codes, state.agent_pos, state.agent_dir)

    def render(self, state, tile: int = 12) -> jax.Array:
        return fg.render_codes(self.observe(state), tile)
