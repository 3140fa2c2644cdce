"""Feature-based Pacman (SPEC.md "Feature-based Pacman"): Berkeley CS188 rules, 24 features.

Pacman moves N/S/E/W (an illegal move is a stop; there is no action mask). Four
`DirectionalGhost`s follow in turn, each checked for a collision after its move; a round
ends early when Pacman dies or wins. Observations are the authors' 24 binary features
(`featureExtractors.py` VectorFeatureExtractor), computed from per-layout tables so a step
does no search. Ghost positions are kept in half cells (`ghost_pos2` = 2 x the Berkeley
position, int32) because scared ghosts move at speed 0.5; everything else is on the grid.

Tasks are params: `target` (Berkeley scores), `source` (the authors' ghost chaser,
`pacman_chase_ghost.py`: its rewards and its dynamics, every ghost scared with timer 80
after each Pacman move, half speed, collision tolerance 0.4) and `source_reward_only`
(the chaser's rewards under the target's dynamics).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import pacman_layout as pl
from envs import sampling
from envs.core import Environment

EVENT_NAMES = ("food", "capsule", "ghost_eaten", "death", "win", "step")
BEST_PROB = 0.8  # DirectionalGhost prob_attack = prob_scaredFlee
BIG = pl.UNREACHABLE


@struct.dataclass
class PacmanParams:
    """A Pacman task: event weights, step limit and the dynamics the authors varied."""

    reward_weights: jax.Array  # (6,) over EVENT_NAMES
    max_steps: jax.Array  # () int32
    scared_time: jax.Array  # () int32: a capsule's (and always_scared's) timer
    always_scared: jax.Array  # () bool: every timer reset to scared_time after Pacman moves
    ghost_speed: jax.Array  # () float32: speed of a ghost that is not scared (scared: 0.5)
    collision_tolerance: jax.Array  # () float32: Manhattan distance that counts as contact
    authors_timer_bug: jax.Array  # () bool: timer feature reads the previous agent's timer


@struct.dataclass
class PacmanState:
    pacman_pos: jax.Array  # (2,) int32 grid [x, y]
    ghost_pos2: jax.Array  # (G, 2) int32: twice the ghost positions (half cells)
    ghost_dir: jax.Array  # (G,) int32 direction of travel, 0-3 N/S/E/W, 4 stop
    scared_timer: jax.Array  # (G,) int32
    food: jax.Array  # (W, H) bool
    capsules: jax.Array  # (C,) bool: which of the layout's capsules remain
    ghosts_eaten: jax.Array  # () int32 this episode
    time: jax.Array  # () int32
    episode_return: jax.Array  # () float32


def pacman_params(
    weights,
    max_steps: int = 600,
    scared_time: int = 50,
    always_scared: bool = False,
    ghost_speed: float = 1.0,
    collision_tolerance: float = 0.7,
    authors_timer_bug: bool = True,
) -> PacmanParams:
    """`weights` maps event names to weights (missing events weigh 0)."""
    unknown = set(weights) - set(EVENT_NAMES)
    if unknown:
        raise ValueError(f"unknown Pacman events {sorted(unknown)}; known: {EVENT_NAMES}")
    return PacmanParams(
        reward_weights=jnp.array([weights.get(e, 0.0) for e in EVENT_NAMES], jnp.float32),
        max_steps=jnp.int32(max_steps),
        scared_time=jnp.int32(scared_time),
        always_scared=jnp.bool_(always_scared),
        ghost_speed=jnp.float32(ghost_speed),
        collision_tolerance=jnp.float32(collision_tolerance),
        authors_timer_bug=jnp.bool_(authors_timer_bug),
    )


TARGET_WEIGHTS = {"food": 10, "capsule": 150, "ghost_eaten": 0, "death": -500, "win": 1000}
SOURCE_WEIGHTS = {
    "food": 10, "capsule": 200, "ghost_eaten": 5000, "death": -100, "win": 100, "step": 1,
}
CHASER_DYNAMICS = dict(
    scared_time=80, always_scared=True, ghost_speed=0.5, collision_tolerance=0.4
)


class Pacman(Environment):
    """`pacman`: tasks `target`, `source` (the authors' chaser) and `source_reward_only`."""

    event_names = EVENT_NAMES
    stat_names = ("food_eaten_fraction", "ghosts_eaten", "won", "died")
    has_action_mask = False
    num_actions = 4
    observation_shape = (24,)
    observation_dtype = jnp.uint8
    observation_high = 1

    def __init__(self, layout: str | Path | None = None, name: str = "pacman"):
        self.name = name
        self.layout = lay = pl.load_layout(layout)
        self.num_ghosts = lay.num_ghosts
        self.num_food = lay.num_food
        self._walls = jnp.asarray(lay.walls)
        self._food0 = jnp.asarray(lay.food)
        self._capsule_pos = jnp.asarray(lay.capsules)
        self._pacman_start = jnp.asarray(lay.pacman_start)
        self._ghost_start2 = jnp.asarray(2 * lay.ghost_starts)
        self._cells = jnp.asarray(lay.cells)
        self._cell_index = jnp.asarray(lay.cell_index)
        self._neighbours = jnp.asarray(lay.neighbours)
        self._distance = jnp.asarray(lay.distance)
        self._first_step = jnp.asarray(lay.first_step)
        self._dist_grid = jnp.asarray(lay.grid_table(lay.distance, BIG))
        # First steps as bit codes (1 << step; 0 where none) so the food bits are one OR.
        steps = lay.grid_table(lay.first_step, -1)
        self._step_bits = jnp.asarray(np.where(steps >= 0, 1 << np.maximum(steps, 0), 0), jnp.uint8)
        self._capsule_cells = jnp.asarray(lay.cell_index[lay.capsules[:, 0], lay.capsules[:, 1]])
        self._near = jnp.asarray(lay.near)
        self._vectors = jnp.asarray(pl.VECTORS)
        self._reverse = jnp.asarray(pl.REVERSE)
        self._task_table = {
            "target": pacman_params(TARGET_WEIGHTS),
            "source": pacman_params(SOURCE_WEIGHTS, **CHASER_DYNAMICS),
            "source_reward_only": pacman_params(SOURCE_WEIGHTS),
        }

    def _tasks(self):
        return self._task_table

    # --- states ------------------------------------------------------------------------
    def initial_state(self) -> PacmanState:
        g = self.num_ghosts
        return PacmanState(
            pacman_pos=self._pacman_start,
            ghost_pos2=self._ghost_start2,
            ghost_dir=jnp.full((g,), pl.STOP, jnp.int32),
            scared_timer=jnp.zeros((g,), jnp.int32),
            food=self._food0,
            capsules=jnp.ones((self.layout.num_capsules,), bool),
            ghosts_eaten=jnp.int32(0),
            time=jnp.int32(0),
            episode_return=jnp.float32(0.0),
        )

    def make_state(self, pacman_pos, ghost_pos=None, ghost_dir=None, scared_timer=None,
                   food=None, capsules=None, time=0) -> PacmanState:
        """A hand-built state; `ghost_pos` in Berkeley coordinates (multiples of 0.5).

        As in play, there is no food under Pacman. Agents inside walls are a ValueError.
        """
        s = self.initial_state()
        g, walls = self.num_ghosts, self.layout.walls
        px, py = (int(v) for v in pacman_pos)
        if walls[px, py]:
            raise ValueError(f"Pacman at {(px, py)} is inside a wall")
        rep = {"pacman_pos": jnp.asarray(pacman_pos, jnp.int32), "time": jnp.int32(time)}
        if ghost_pos is not None:
            g2 = np.round(2 * np.asarray(ghost_pos, float)).astype(np.int32).reshape(g, 2)
            for lo, hi in zip(g2 // 2, (g2 + 1) // 2, strict=True):
                if walls[lo[0], lo[1]] or walls[hi[0], hi[1]]:
                    raise ValueError(f"a ghost at {tuple(lo / 1.0)}-{tuple(hi / 1.0)} is in a wall")
            rep["ghost_pos2"] = jnp.asarray(g2)
        if ghost_dir is not None:
            rep["ghost_dir"] = jnp.broadcast_to(jnp.asarray(ghost_dir, jnp.int32), (g,))
        if scared_timer is not None:
            rep["scared_timer"] = jnp.broadcast_to(jnp.asarray(scared_timer, jnp.int32), (g,))
        rep["food"] = (s.food if food is None else jnp.asarray(food, bool)).at[px, py].set(False)
        if capsules is not None:
            rep["capsules"] = jnp.asarray(capsules, bool)
        return s.replace(**rep)

    @staticmethod
    def ghost_positions(state) -> jax.Array:
        """Ghost positions in Berkeley coordinates (float32, multiples of 0.5)."""
        return state.ghost_pos2.astype(jnp.float32) / 2

    def reset_env(self, key, params):
        state = self.initial_state()  # Berkeley's start is deterministic
        return self.observe(state, params), state

    # --- step --------------------------------------------------------------------------
    def _ghost_moves(self, state, pac2, u, params):
        """Every ghost's DirectionalGhost move from `state` (vectorised over ghosts)."""
        pos2, gdir, timer = state.ghost_pos2, state.ghost_dir, state.scared_timer
        on_grid = jnp.all(pos2 % 2 == 0, axis=-1)
        cell = self._cell_index[pos2[:, 0] // 2, pos2[:, 1] // 2]
        dirs = jnp.arange(4)
        # Between grid points a ghost keeps going; on one it may not stop or reverse
        # (unless the reverse is its only move).
        possible = jnp.where(
            on_grid[:, None], self._neighbours[cell] >= 0, dirs[None] == gdir[:, None]
        )
        is_reverse = dirs[None] == self._reverse[gdir][:, None]
        legal = possible & ~(is_reverse & (possible.sum(-1) > 1)[:, None])
        scared = timer > 0
        look2 = jnp.where(scared, 1, 2)  # DirectionalGhost's speed-scaled look-ahead
        ahead = pos2[:, None, :] + look2[:, None, None] * self._vectors[None, :4]
        dist = jnp.abs(ahead - pac2).sum(-1)
        far = jnp.max(jnp.where(legal, dist, -BIG), axis=-1)
        near = jnp.min(jnp.where(legal, dist, BIG), axis=-1)
        best = legal & (dist == jnp.where(scared, far, near)[:, None])
        prob = BEST_PROB * best / best.sum(-1, keepdims=True) + (1 - BEST_PROB) * legal / legal.sum(
            -1, keepdims=True
        )
        cum = jnp.cumsum(prob, axis=-1)
        choice = jnp.argmax(cum > u[:, None] * cum[:, -1:], axis=-1).astype(jnp.int32)
        speed2 = jnp.where(scared, 1, jnp.round(2 * params.ghost_speed).astype(jnp.int32))
        new2 = pos2 + speed2[:, None] * self._vectors[choice]
        # At timer 1 a ghost snaps to the nearest grid point (Berkeley rounds halves up).
        new2 = jnp.where((timer == 1)[:, None], new2 + new2 % 2, new2)
        return new2, choice, jnp.maximum(timer - 1, 0)

    def step_env(self, key, state, action, params):
        g = self.num_ghosts
        # 1. Pacman moves (an illegal move is a stop), eats, and is checked against ghosts.
        p = self._cell_index[state.pacman_pos[0], state.pacman_pos[1]]
        m = self._neighbours[p, jnp.clip(action, 0, 3)]
        pos = self._cells[jnp.where(m >= 0, m, p)]
        ate_food = state.food[pos[0], pos[1]]
        food = state.food.at[pos[0], pos[1]].set(False)
        win = ate_food & ~jnp.any(food)
        cap_hit = state.capsules & jnp.all(self._capsule_pos == pos, axis=-1)
        ate_capsule = jnp.any(cap_hit)
        timer = jnp.where(ate_capsule | params.always_scared, params.scared_time,
                          state.scared_timer)
        pac2 = 2 * pos
        tol2 = 2 * params.collision_tolerance

        def contact(pos2):
            return jnp.abs(pos2 - pac2).sum(-1).astype(jnp.float32) <= tol2

        hit = contact(state.ghost_pos2)
        eaten_p = hit & (timer > 0)
        lethal_p = hit & (timer <= 0) & ~win
        stop = jnp.full((g,), pl.STOP, jnp.int32)
        ghost_pos2 = jnp.where(eaten_p[:, None], self._ghost_start2, state.ghost_pos2)
        ghost_dir = jnp.where(eaten_p, stop, state.ghost_dir)
        timer = jnp.where(eaten_p, 0, timer)
        over = win | jnp.any(lethal_p)

        # 2. Ghosts move in turn; each is checked after its move; a death ends the round.
        u = (sampling.draw_bits(key, g) >> 8).astype(jnp.float32) * (2.0**-24)
        mid = state.replace(ghost_pos2=ghost_pos2, ghost_dir=ghost_dir, scared_timer=timer)
        new2, new_dir, new_timer = self._ghost_moves(mid, pac2, u, params)
        hit = contact(new2)
        kill = hit & (new_timer <= 0)
        active = ~over & (jnp.cumsum(kill) - kill == 0)  # no earlier ghost killed Pacman
        eaten_g = active & hit & (new_timer > 0)
        new2 = jnp.where(eaten_g[:, None], self._ghost_start2, new2)
        new_dir = jnp.where(eaten_g, stop, new_dir)
        new_timer = jnp.where(eaten_g, 0, new_timer)
        ghost_pos2 = jnp.where(active[:, None], new2, ghost_pos2)
        ghost_dir = jnp.where(active, new_dir, ghost_dir)
        timer = jnp.where(active, new_timer, timer)
        died_g = jnp.any(kill & active)

        ghosts = jnp.sum(eaten_p) + jnp.sum(eaten_g)
        # Berkeley charges the death penalty once per lethal ghost met on Pacman's move.
        deaths = jnp.sum(lethal_p) + died_g
        new_state = state.replace(
            pacman_pos=pos,
            ghost_pos2=ghost_pos2,
            ghost_dir=ghost_dir,
            scared_timer=timer,
            food=food,
            capsules=state.capsules & ~cap_hit,
            ghosts_eaten=state.ghosts_eaten + ghosts.astype(jnp.int32),
            time=state.time + 1,
        )
        events = jnp.stack(
            [ate_food, ate_capsule, ghosts, deaths, win, jnp.int32(1)]
        ).astype(jnp.float32)
        died = deaths > 0
        terminated = win | died
        truncated = (new_state.time >= params.max_steps) & ~terminated
        stats = {
            "food_eaten_fraction": 1.0 - jnp.sum(food).astype(jnp.float32) / self.num_food,
            "ghosts_eaten": new_state.ghosts_eaten.astype(jnp.float32),
            "won": win.astype(jnp.float32),
            "died": died.astype(jnp.float32),
        }
        obs = self.observe(new_state, params)
        return obs, new_state, events, terminated, truncated, stats

    # --- observation -------------------------------------------------------------------
    def observe(self, state, params=None) -> jax.Array:
        """The 24 binary features (uint8), blocks of four in N/S/E/W order (SPEC.md)."""
        params = self.default_params if params is None else params
        dirs = jnp.arange(4, dtype=jnp.int8)
        p = self._cell_index[state.pacman_pos[0], state.pacman_pos[1]]
        wall = self._neighbours[p] < 0
        # Ghost near that way: a BFS 2 deep from the neighbour (so up to 3 steps from
        # Pacman) that never enters Pacman's cell; only ghosts exactly on a cell are seen.
        pos2 = state.ghost_pos2
        on_grid = jnp.all(pos2 % 2 == 0, axis=-1)
        cell_t = self._cell_index[pos2[:, 0] // 2, pos2[:, 1] // 2]  # truncated to integers
        exact = jnp.where(on_grid, cell_t, -2)
        near = self._near[p]
        ghost_near = jnp.any((near[:, :, None] == exact[None, None]) & (near[:, :, None] >= 0),
                             axis=(1, 2))

        def first_steps(targets, steps):  # (T,) bool, (T,) steps -> (4,) OR of their steps
            return jnp.any(targets[:, None] & (steps[:, None] == dirs[None]), axis=0)

        # First step toward the nearest ghost(s), by truncated position.
        gdist = self._distance[p, cell_t]
        nearest = gdist == jnp.min(gdist)
        ghost_way = first_steps(nearest, self._first_step[p, cell_t].astype(jnp.int8))
        # Nearest ghost's timer; the authors index agentStates by the ghost's list index
        # (agent 0 is Pacman), and keep only the first ghost listed at each cell.
        g = self.num_ghosts
        earlier = jnp.tril(cell_t[:, None] == cell_t[None, :], k=-1)
        first_at_cell = ~jnp.any(earlier, axis=1)
        shifted = jnp.concatenate([jnp.zeros((1,), jnp.int32), state.scared_timer[: g - 1]])
        bug = params.authors_timer_bug
        timers = jnp.where(bug, shifted, state.scared_timer)
        chosen = nearest & jnp.where(bug, first_at_cell, True)
        t = jnp.max(jnp.where(chosen, timers, 0))
        timer_bits = t > jnp.array([0, 10, 20, 30])
        # First step toward the nearest food(s) (the search stops at food, which cannot
        # change the nearest foods or their first steps).
        fdist = jnp.where(state.food, self._dist_grid[p], BIG)
        nearest_food = state.food & (fdist == jnp.min(fdist))
        codes = jnp.where(nearest_food, self._step_bits[p], jnp.uint8(0))
        code = jax.lax.reduce(codes, jnp.uint8(0), jax.lax.bitwise_or, (0, 1))
        food_way = ((code >> jnp.arange(4, dtype=jnp.uint8)) & 1).astype(bool)
        # First step toward the nearest remaining capsule(s).
        cdist = jnp.where(state.capsules, self._distance[p, self._capsule_cells], BIG)
        capsule_way = first_steps(
            state.capsules & (cdist == jnp.min(cdist, initial=BIG)),
            self._first_step[p, self._capsule_cells].astype(jnp.int8),
        )
        feats = [wall, ghost_near, ghost_way, food_way, timer_bits, capsule_way]
        return jnp.concatenate(feats).astype(jnp.uint8)

    # --- rendering ---------------------------------------------------------------------
    def render(self, state, tile: int = 8) -> jax.Array:
        """An RGB image (H*tile, W*tile, 3) uint8 of the board, north up."""
        w, h = self.layout.width, self.layout.height
        col = (jnp.arange(w * tile) + 0.5) / tile - 0.5  # x of each pixel column
        row = (h - 1) - ((jnp.arange(h * tile) + 0.5) / tile - 0.5)  # y of each pixel row
        x, y = col[None, :], row[:, None]
        cx, cy = jnp.round(x).astype(jnp.int32), jnp.round(y).astype(jnp.int32)
        r2 = (x - cx) ** 2 + (y - cy) ** 2
        img = jnp.zeros((h * tile, w * tile, 3), jnp.float32)

        def paint(img, where, rgb):
            return jnp.where(where[..., None], jnp.asarray(rgb, jnp.float32), img)

        img = paint(img, self._walls[cx, cy], (30, 40, 200))
        img = paint(img, state.food[cx, cy] & (r2 < 0.15**2), (255, 255, 255))
        for c in range(self.layout.num_capsules):
            cap = (cx == self._capsule_pos[c, 0]) & (cy == self._capsule_pos[c, 1])
            img = paint(img, cap & state.capsules[c] & (r2 < 0.3**2), (255, 255, 255))
        colours = ((255, 0, 0), (255, 184, 255), (0, 255, 255), (255, 184, 82))
        gpos = self.ghost_positions(state)
        for i in range(self.num_ghosts):
            d2 = (x - gpos[i, 0]) ** 2 + (y - gpos[i, 1]) ** 2
            rgb = jnp.where(state.scared_timer[i] > 0, jnp.array([80.0, 80.0, 255.0]),
                            jnp.asarray(colours[i % 4], jnp.float32))
            img = jnp.where((d2 < 0.42**2)[..., None], rgb, img)
        d2 = (x - state.pacman_pos[0]) ** 2 + (y - state.pacman_pos[1]) ** 2
        img = paint(img, d2 < 0.42**2, (255, 255, 0))
        return img.astype(jnp.uint8)
