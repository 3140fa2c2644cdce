"""The room grid built from the authors' config string, against their layout facts."""

from collections import deque

import numpy as np

import envs
from envs.room_layout import FLOOR, WALL, count_openings, parse_room_config


def _components(free: np.ndarray) -> int:
    seen = np.zeros_like(free)
    count = 0
    for start in zip(*np.nonzero(free), strict=True):
        if seen[start]:
            continue
        count += 1
        queue = deque([start])
        seen[start] = True
        while queue:
            x, y = queue.popleft()
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                n = (x + dx, y + dy)
                if free[n] and not seen[n]:
                    seen[n] = True
                    queue.append(n)
    return count


def test_usar_layout_facts():
    layout = envs.make("usar").layout
    cells = layout.cells
    assert cells.shape == (17, 17)
    assert count_openings(layout) == 13
    assert (cells != WALL).sum() == 163
    assert (cells == WALL).sum() == 126
    assert (cells == FLOOR).sum() == 19
    assert _components(cells != WALL) == 1


def test_usar_rows_join_only_through_column_2():
    cells = envs.make("usar").layout.cells
    # Each row of rooms is a corridor; the wall rows between them open only in room column 2
    # (x in 9..11).
    for y in (4, 8, 12):
        open_x = {int(x) for x in np.nonzero(cells[:, y] != WALL)[0]}
        assert open_x and open_x <= {9, 10, 11}, (y, open_x)


def test_14_rooms():
    # Merged blocks (an 'f' wall) count as one room: components of the room interiors
    # joined by full-wall floor only, not by doorways.
    layout = envs.make("usar").layout
    cells = layout.cells.copy()
    doorway = np.zeros_like(cells, dtype=bool)
    for x in range(1, 16):
        for y in range(1, 16):
            if cells[x, y] == FLOOR:
                ns = cells[x, y - 1] == WALL and cells[x, y + 1] == WALL
                ew = cells[x - 1, y] == WALL and cells[x + 1, y] == WALL
                doorway[x, y] = ns or ew
    assert _components((cells != WALL) & ~doorway) == 14


def test_object_cells_avoid_doorways():
    layout = envs.make("usar").layout
    # A block keeps 9 cells minus one per doorway on its sides.
    assert layout.object_ok.shape == (16, 9)
    assert layout.object_ok.sum() == 16 * 9 - 2 * 13
    assert layout.object_ok.sum(axis=1).min() >= 5


def test_navigation_layout():
    layout = envs.make("navigation").layout
    assert layout.cells.shape == (12, 12)
    assert (layout.cells == WALL).sum() == 44
    assert (layout.cells == FLOOR).sum() == 0


def test_two_room_config():
    layout = parse_room_config([["wwow", "owww"]], 3)
    assert layout.cells.shape == (9, 5)
    assert count_openings(layout) == 1
    assert layout.cells[4, 2] == FLOOR
