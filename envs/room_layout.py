"""Room-grid layouts from the authors' room-config strings, built once at construction.

A layout is rows of rooms; each room is four letters for its left, top, right and bottom
walls: `w` a wall, `o` a one-cell opening in the wall's middle, `f` no wall at all (two
rooms merge). Rooms are `room_size` x `room_size` cells with one wall cell between them.
The grid is built the way the authors' MiniGrid code builds it (each room's wall square
drawn in row-major order, then its openings carved), so a config whose neighbours disagree
gives the same grid as theirs. Arrays are indexed `[x, y]` (x = column), as MiniGrid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Cell kinds of the static grid.
EMPTY, WALL, FLOOR = 0, 1, 2

_SIDES = "ltrb"


@dataclass(frozen=True)
class RoomLayout:
    """Static structure of a room grid (numpy arrays, made once)."""

    cells: np.ndarray  # (W, H) int8 of EMPTY / WALL / FLOOR
    room_size: int
    block_origins: np.ndarray  # (B, 2) upper-left wall corner of each room block
    block_cells: np.ndarray  # (B, room_size**2, 2) interior cells of each block
    object_ok: np.ndarray  # (B, room_size**2) bool: not on or next to a doorway

    @property
    def width(self) -> int:
        return self.cells.shape[0]

    @property
    def height(self) -> int:
        return self.cells.shape[1]

    @property
    def num_blocks(self) -> int:
        return self.block_origins.shape[0]


def parse_room_config(config: list[list[str]], room_size: int) -> RoomLayout:
    """Build the grid of a room config; raises ValueError on malformed configs."""
    if not config or not all(config) or len({len(row) for row in config}) != 1:
        raise ValueError("room config must be a non-empty rectangle of rooms")
    if room_size < 1:
        raise ValueError(f"room_size must be >= 1, got {room_size}")
    rows, cols = len(config), len(config[0])
    span = room_size + 1
    cells = np.full((cols * span + 1, rows * span + 1), EMPTY, dtype=np.int8)
    mid = (room_size + 2) // 2
    for r, row in enumerate(config):
        for c, walls in enumerate(row):
            if len(walls) != 4 or set(walls) - set("wof"):
                raise ValueError(
                    f"room ({r}, {c}) has walls {walls!r}: give four of 'w', 'o', 'f' "
                    "for left, top, right, bottom"
                )
            x0, y0 = c * span, r * span
            x1, y1 = x0 + span, y0 + span
            cells[x0 : x1 + 1, [y0, y1]] = WALL
            cells[[x0, x1], y0 : y1 + 1] = WALL
            for side, kind in zip(_SIDES, walls, strict=True):
                if kind == "w":
                    continue
                if side in "lr":
                    x = x0 if side == "l" else x1
                    ys = [y0 + mid] if kind == "o" else range(y0 + 1, y1)
                    for y in ys:
                        cells[x, y] = FLOOR
                else:
                    y = y0 if side == "t" else y1
                    xs = [x0 + mid] if kind == "o" else range(x0 + 1, x1)
                    for x in xs:
                        cells[x, y] = FLOOR
    entrances = _entrances(cells)
    origins, block_cells, object_ok = [], [], []
    for r in range(rows):
        for c in range(cols):
            x0, y0 = c * span, r * span
            inner = [(x0 + 1 + i, y0 + 1 + j) for j in range(room_size) for i in range(room_size)]
            origins.append((x0, y0))
            block_cells.append(inner)
            object_ok.append([not _near(entrances, x, y) for x, y in inner])
    return RoomLayout(
        cells=cells,
        room_size=room_size,
        block_origins=np.asarray(origins, dtype=np.int32),
        block_cells=np.asarray(block_cells, dtype=np.int32),
        object_ok=np.asarray(object_ok, dtype=bool),
    )


def _entrances(cells: np.ndarray) -> np.ndarray:
    """Doorway cells: floor with walls on two opposite sides and none on the other two."""
    w, h = cells.shape
    out = np.zeros_like(cells, dtype=bool)
    for x in range(1, w - 1):
        for y in range(1, h - 1):
            if cells[x, y] != FLOOR:
                continue
            n, s = cells[x, y - 1] == WALL, cells[x, y + 1] == WALL
            west, east = cells[x - 1, y] == WALL, cells[x + 1, y] == WALL
            out[x, y] = (n and s and not east and not west) or (east and west and not n and not s)
    return out


def _near(entrances: np.ndarray, x: int, y: int) -> bool:
    return any(entrances[x + dx, y + dy] for dx, dy in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)))


def count_openings(layout: RoomLayout) -> int:
    """Number of one-cell doorways (for tests against the authors' layout facts)."""
    return int(_entrances(layout.cells).sum())
