"""Pacman layouts (Berkeley CS188 `.lay` files) and the search tables the features need.

Everything here is numpy, computed once per layout at construction, so a JAX step only
gathers from tables: maze distances and BFS first steps between all free cells, and the
depth-2 neighbourhoods of the "ghost near" feature. Coordinates follow Berkeley: `(x, y)`
with `(0, 0)` the bottom-left corner, north is +y; the text's first line is the top row.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

# Direction order of the actions and of every search (Berkeley `Actions._directionsAsList`).
NORTH, SOUTH, EAST, WEST, STOP = 0, 1, 2, 3, 4
DIRECTION_NAMES = ("north", "south", "east", "west")
VECTORS = np.array([[0, 1], [0, -1], [1, 0], [-1, 0], [0, 0]], dtype=np.int32)
REVERSE = np.array([SOUTH, NORTH, WEST, EAST, STOP], dtype=np.int32)
UNREACHABLE = 1_000_000  # distance of cells a search cannot reach (and of walls)
GHOST_RADIUS = 2  # depth of the "ghost near" search (featureExtractors.py ghost_radius)
LAYOUT_CHARS = set("%.oGP 1234")


@dataclass(frozen=True)
class PacmanLayout:
    """A parsed layout and its precomputed tables (all numpy)."""

    walls: np.ndarray  # (W, H) bool
    food: np.ndarray  # (W, H) bool, the initial food
    capsules: np.ndarray  # (C, 2) int32, in Berkeley's scan order
    pacman_start: np.ndarray  # (2,) int32
    ghost_starts: np.ndarray  # (G, 2) int32, in Berkeley's agent order (sorted by (x, y))
    cells: np.ndarray  # (N, 2) int32: the free cells
    cell_index: np.ndarray  # (W, H) int32: index into `cells`, -1 on walls
    neighbours: np.ndarray  # (N, 4) int32: neighbour cell N/S/E/W, -1 where a wall
    distance: np.ndarray  # (N, N) int32 maze distance, UNREACHABLE if disconnected
    first_step: np.ndarray  # (N, N) int32 first move of the BFS src -> dst, -1 if none
    near: np.ndarray  # (N, 4, K) int32: cells within GHOST_RADIUS of each neighbour, -1 pad

    @property
    def width(self) -> int:
        return self.walls.shape[0]

    @property
    def height(self) -> int:
        return self.walls.shape[1]

    @property
    def num_cells(self) -> int:
        return self.cells.shape[0]

    @property
    def num_ghosts(self) -> int:
        return self.ghost_starts.shape[0]

    @property
    def num_capsules(self) -> int:
        return self.capsules.shape[0]

    @property
    def num_food(self) -> int:
        return int(self.food.sum())

    def grid_table(self, table: np.ndarray, fill: int) -> np.ndarray:
        """An (N, N) table as (N, W, H): row `src` over grid positions, `fill` on walls."""
        out = np.full((self.num_cells, self.width, self.height), fill, dtype=table.dtype)
        out[:, self.cells[:, 0], self.cells[:, 1]] = table
        return out


def default_layout_path() -> Path:
    """The `originalClassic.lay` shipped in the package."""
    return Path(str(resources.files("envs") / "data" / "originalClassic.lay"))


def parse_layout_text(text: str) -> tuple:
    """`(walls, food, capsules, pacman_start, ghost_starts)` from a `.lay` text.

    Lines are stripped as Berkeley's `tryToLoad` does; blank lines at the ends are dropped.
    Agents are ordered as in Berkeley's `Layout`: `P` first, then ghosts sorted by
    (digit or 1 for `G`, x, y), which is the ghosts' turn order.
    """
    lines = [line.strip() for line in text.splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    while lines and not lines[0]:
        lines.pop(0)
    if not lines:
        raise ValueError("empty Pacman layout")
    width, height = len(lines[0]), len(lines)
    if any(len(line) != width for line in lines):
        raise ValueError(f"Pacman layout rows must all have width {width}")
    bad = set("".join(lines)) - LAYOUT_CHARS
    if bad:
        raise ValueError(f"unknown Pacman layout characters {sorted(bad)}; known: '%.oGP 1234'")
    walls = np.zeros((width, height), dtype=bool)
    food = np.zeros((width, height), dtype=bool)
    capsules, agents = [], []
    for y in range(height):
        row = lines[height - 1 - y]
        for x, ch in enumerate(row):
            if ch == "%":
                walls[x, y] = True
            elif ch == ".":
                food[x, y] = True
            elif ch == "o":
                capsules.append((x, y))
            elif ch == "P":
                agents.append((0, (x, y)))
            elif ch == "G":
                agents.append((1, (x, y)))
            elif ch in "1234":
                agents.append((int(ch), (x, y)))
    agents.sort()
    pacman = [pos for i, pos in agents if i == 0]
    ghosts = [pos for i, pos in agents if i != 0]
    if len(pacman) != 1:
        raise ValueError(f"a Pacman layout needs exactly one 'P', found {len(pacman)}")
    if not ghosts:
        raise ValueError("a Pacman layout needs at least one ghost ('G' or '1'-'4')")
    return (
        walls,
        food,
        np.array(capsules, dtype=np.int32).reshape(-1, 2),
        np.array(pacman[0], dtype=np.int32),
        np.array(ghosts, dtype=np.int32),
    )


def _bfs(src: int, neighbours: np.ndarray, blocked: int = -1):
    """Distances and first steps from `src`, exploring N, S, E, W in order (FIFO).

    A cell's first step is that of the path through its earliest-expanded neighbour, which
    is what the authors' searches record (they push duplicates and skip expanded cells on
    pop; the first entry of a cell is the one pushed first). `blocked` is never entered.
    """
    n = neighbours.shape[0]
    dist = np.full(n, UNREACHABLE, dtype=np.int32)
    step = np.full(n, -1, dtype=np.int32)
    dist[src] = 0
    queue = deque([src])
    while queue:
        c = queue.popleft()
        for d in range(4):
            m = neighbours[c, d]
            if m < 0 or m == blocked or dist[m] != UNREACHABLE:
                continue
            dist[m] = dist[c] + 1
            step[m] = d if c == src else step[c]
            queue.append(m)
    return dist, step


def build_layout(text: str) -> PacmanLayout:
    """Parse a layout and precompute its tables."""
    walls, food, capsules, pacman, ghosts = parse_layout_text(text)
    width, height = walls.shape
    cells = np.argwhere(~walls).astype(np.int32)  # sorted by (x, y)
    cell_index = np.full((width, height), -1, dtype=np.int32)
    cell_index[cells[:, 0], cells[:, 1]] = np.arange(len(cells), dtype=np.int32)
    neighbours = np.full((len(cells), 4), -1, dtype=np.int32)
    for i, (x, y) in enumerate(cells):
        for d in range(4):
            nx, ny = x + VECTORS[d, 0], y + VECTORS[d, 1]
            if 0 <= nx < width and 0 <= ny < height and not walls[nx, ny]:
                neighbours[i, d] = cell_index[nx, ny]
    n = len(cells)
    distance = np.empty((n, n), dtype=np.int32)
    first_step = np.empty((n, n), dtype=np.int32)
    for s in range(n):
        distance[s], first_step[s] = _bfs(s, neighbours)
    # "Ghost near" (featureExtractors.py `_findGhosts`): cells within GHOST_RADIUS of the
    # neighbour in each direction, by paths that never enter Pacman's cell.
    near_lists = [[[] for _ in range(4)] for _ in range(n)]
    for s in range(n):
        for d in range(4):
            m = neighbours[s, d]
            if m >= 0:
                dist, _ = _bfs(m, neighbours, blocked=s)
                near_lists[s][d] = list(np.nonzero(dist <= GHOST_RADIUS)[0])
    k = max(1, max(len(lst) for row in near_lists for lst in row))
    near = np.full((n, 4, k), -1, dtype=np.int32)
    for s in range(n):
        for d in range(4):
            near[s, d, : len(near_lists[s][d])] = near_lists[s][d]
    return PacmanLayout(
        walls=walls,
        food=food,
        capsules=capsules,
        pacman_start=pacman,
        ghost_starts=ghosts,
        cells=cells,
        cell_index=cell_index,
        neighbours=neighbours,
        distance=distance,
        first_step=first_step,
        near=near,
    )


def load_layout(path: str | Path | None = None) -> PacmanLayout:
    """A layout from a `.lay` file (default: the shipped originalClassic)."""
    path = default_layout_path() if path is None else Path(path)
    return build_layout(path.read_text())
