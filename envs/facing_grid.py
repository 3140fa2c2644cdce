"""Shared pieces of the MiniGrid-style worlds (USAR, navigation): codes, moves, mask, pixels.

The agent has a cell and a facing direction (0 = +x, 1 = +y, 2 = -x, 3 = -y) and MiniGrid's
seven actions. Observations are MiniGrid's full-grid `Grid.encode()`: a `[x, y, channel]`
array of (object index, colour index, state) codes, with the agent's cell overwritten by
(10, 0, dir), exactly as the authors' `FullyObsWrapper` builds it, so that policies trained
in their environment see the same numbers here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.room_layout import EMPTY, FLOOR, WALL

# MiniGrid actions.
LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE, DONE = range(7)
ACTION_NAMES = ("left", "right", "forward", "pickup", "drop", "toggle", "done")
NUM_ACTIONS = 7

# MiniGrid (object, colour, state) codes.
CODE_EMPTY = (1, 0, 0)
CODE_WALL = (2, 5, 0)  # grey wall
CODE_FLOOR = (3, 2, 0)  # blue floor: doorways, merged walls, removed rubble
CODE_RUBBLE = (6, 0, 0)  # red ball
CODE_GOAL = (8, 1, 0)  # green goal: the victim in USAR
AGENT_OBJECT, AGENT_COLOUR = 10, 0

# numpy, not jnp: a jnp constant here would start JAX's backends at `import envs`, before an
# env can ask for the XLA flags it needs (`envs.xla_flags`).
DIR_VEC = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int32)


class TurnedNearMiss:
    """Near misses as the authors built theirs (`world_model/process_data/augment_nonzero.py`):
    with probability 3/4 the agent turned to one of its three other directions, the action
    kept; otherwise another legal action (`Environment.near_miss`). Mix in before
    `Environment` in an env with `agent_dir` in its state and an `observe(state)`."""

    def near_miss(self, key, obs, state, action, params):
        k_turn, k_dir, k_act = jax.random.split(key, 3)
        turned = state.replace(
            agent_dir=(state.agent_dir + jax.random.randint(k_dir, (), 1, 4)) % 4)
        obs_a, state_a, action_a = super().near_miss(k_act, obs, state, action, params)
        turn = jax.random.uniform(k_turn) < 0.75
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(turn, x, y), a, b)  # noqa: E731
        return (jnp.where(turn, self.observe(turned, params), obs_a), pick(turned, state_a),
                jnp.where(turn, action, action_a))


def base_codes(cells: np.ndarray) -> np.ndarray:
    """The (W, H, 3) uint8 encoding of the static grid (no objects, no agent)."""
    table = np.zeros((3, 3), dtype=np.uint8)
    table[EMPTY], table[WALL], table[FLOOR] = CODE_EMPTY, CODE_WALL, CODE_FLOOR
    return table[cells]


def turn(direction: jax.Array, action: jax.Array) -> jax.Array:
    """MiniGrid's left/right turns; other actions keep the direction."""
    delta = jnp.where(action == LEFT, -1, jnp.where(action == RIGHT, 1, 0))
    return (direction + delta) % 4


def front_cell(pos: jax.Array, direction: jax.Array) -> jax.Array:
    return pos + jnp.asarray(DIR_VEC)[direction]


def encode(
    base: jax.Array,
    object_cells: jax.Array,
    object_codes: jax.Array,
    agent_pos: jax.Array,
    agent_dir: jax.Array,
) -> jax.Array:
    """The full-grid encoding: static codes, then objects, then the agent on top.

    `object_cells` (k, 2) must be distinct cells (rubble and victim never share one); the
    agent is written last, so it hides whatever it stands on, as in MiniGrid. Two flat
    scatters are about 3x cheaper under `vmap` than painting with whole-grid selects.
    """
    w, h, c = base.shape
    flat = base.reshape(w * h, c)
    if object_cells.shape[0]:
        ids = object_cells[:, 0] * h + object_cells[:, 1]
        flat = flat.at[ids].set(object_codes.astype(base.dtype), unique_indices=True)
    flat = flat.at[agent_pos[0] * h + agent_pos[1]].set(agent_code(agent_dir))
    return flat.reshape(w, h, c)


def agent_code(direction: jax.Array) -> jax.Array:
    return jnp.stack(
        [jnp.uint8(AGENT_OBJECT), jnp.uint8(AGENT_COLOUR), direction.astype(jnp.uint8)]
    )


def minigrid_mask(front_is_wall: jax.Array, front_is_rubble: jax.Array) -> jax.Array:
    """The authors' 7-entry mask: turns always legal, forward unless a wall is ahead,
    pickup/drop/done never; facing rubble, toggle (remove) is the only legal action."""
    normal = jnp.array([True, True, False, False, False, False, False]).at[FORWARD].set(
        ~front_is_wall
    )
    rubble = jnp.zeros((NUM_ACTIONS,), dtype=bool).at[TOGGLE].set(True)
    return jnp.where(front_is_rubble, rubble, normal)


def decayed_reward(
    events: jax.Array, weights: jax.Array, time: jax.Array, max_steps: jax.Array, decay
) -> jax.Array:
    """Each event pays `max(0, w - decay * t / max_steps)` at step t (the authors' rule)."""
    frac = time.astype(jnp.float32) / max_steps.astype(jnp.float32)
    per_event = jnp.maximum(0.0, weights - decay * frac)
    return jnp.dot(events, per_event)


# --- pixels -----------------------------------------------------------------------------
_COLOURS = np.zeros((16, 3), dtype=np.uint8)
_COLOURS[1] = (20, 20, 20)  # empty
_COLOURS[2] = (110, 110, 110)  # wall
_COLOURS[3] = (60, 80, 160)  # floor
_COLOURS[6] = (200, 40, 40)  # rubble
_COLOURS[8] = (40, 180, 60)  # victim / goal
_COLOURS[10] = (20, 20, 20)  # agent cell background


def _arrow_tiles(tile: int) -> np.ndarray:
    """(4, tile, tile) bool triangles pointing +x, +y, -x, -y."""
    u = (np.arange(tile) + 0.5) / tile
    x, y = np.meshgrid(u, u, indexing="ij")
    east = (x > 0.15) & (np.abs(y - 0.5) < 0.45 * (x - 0.1))
    return np.stack([east, east.T, east[::-1, :], east.T[:, ::-1]])


def render_codes(obs: jax.Array, tile: int = 12) -> jax.Array:
    """A uint8 RGB image (H*tile, W*tile, 3) of an encoded grid; the agent is a red arrow."""
    obj = obs[..., 0].astype(jnp.int32)
    rgb = jnp.asarray(_COLOURS)[obj]  # (W, H, 3)
    img = jnp.repeat(jnp.repeat(rgb, tile, axis=0), tile, axis=1)  # (W*t, H*t, 3)
    arrows = jnp.asarray(_arrow_tiles(tile))[obs[..., 2].astype(jnp.int32) % 4]  # (W,H,t,t)
    is_agent = obj == AGENT_OBJECT
    w, h = obj.shape
    arrow = (arrows & is_agent[..., None, None]).transpose(0, 2, 1, 3).reshape(w * tile, h * tile)
    img = jnp.where(arrow[..., None], jnp.array([230, 30, 30], jnp.uint8), img)
    edge = (jnp.arange(w * tile) % tile == 0)[:, None] | (jnp.arange(h * tile) % tile == 0)[None]
    img = jnp.where(edge[..., None], (img * 0.6).astype(jnp.uint8), img)
    return jnp.transpose(img, (1, 0, 2))  # image rows are y
