"""Feature-based Pacman: Berkeley rules on hand-built states, the 24 features, the tables.

Coordinates are Berkeley's (x right, y up, (0, 0) bottom-left). Useful spots of
originalClassic: y=1 is a corridor whose north side is open only at x=1, 12, 15, 26; y=21
is open from x=1 to 26, with walls north and south at x=2..5; (6, 21) is a four-way
crossing; capsules at (1, 6), (26, 6), (1, 23), (26, 23); ghosts start at (10, 13),
(13, 13), (14, 13), (17, 13) (the outer two are dead ends); Pacman at (14, 1).
"""

import functools
from collections import deque

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs import pacman_layout as pl
from tests.envs.rollouts import random_legal_rollout

ENV = envs.make("pacman")
TARGET, SOURCE = ENV.task("target"), ENV.task("source")
STEP = jax.jit(ENV.transition)
OBS = jax.jit(ENV.observe)
N, S, E, W = 0, 1, 2, 3
KEY = jax.random.key(0)


def far_ghosts():
    """Ghost positions in the ghost house (their starts)."""
    return np.asarray(ENV.layout.ghost_starts, float)


def ghosts_with(i, pos):
    g = far_ghosts()
    g[i] = pos
    return g


def only_food(*cells):
    food = np.zeros_like(ENV.layout.food)
    for x, y in cells:
        food[x, y] = True
    return food


# --- layout and tables ------------------------------------------------------------------
def test_tasks_and_spaces():
    assert ENV.task_names() == ("target", "source", "source_reward_only")
    assert ENV.num_actions == 4 and ENV.observation_shape == (24,) and not ENV.has_action_mask
    assert ENV.action_mask(ENV.initial_state(), TARGET).tolist() == [True] * 4
    np.testing.assert_array_equal(TARGET.reward_weights, [10, 150, 0, -500, 1000, 0])
    np.testing.assert_array_equal(SOURCE.reward_weights, [10, 200, 5000, -100, 100, 1])
    assert bool(SOURCE.always_scared) and int(SOURCE.scared_time) == 80
    assert float(SOURCE.ghost_speed) == 0.5
    assert float(SOURCE.collision_tolerance) == pytest.approx(0.4)
    reward_only = ENV.task("source_reward_only")
    assert not bool(reward_only.always_scared)
    assert float(reward_only.collision_tolerance) == pytest.approx(0.7)
    assert bool(TARGET.authors_timer_bug) and int(TARGET.max_steps) == 600
    with pytest.raises(ValueError, match="unknown Pacman events"):
        envs.pacman.pacman_params({"fruit": 1})


def test_two_lethal_ghosts_on_pacmans_move_cost_two_penalties():
    g = far_ghosts()
    g[0], g[1] = (4, 21), (4.5, 21)
    s0 = ENV.make_state((3, 21), g, ghost_dir=[4, W, 4, 4])
    _, _, r, te, *_, info = step(s0, E)
    assert bool(te) and float(info["events"][3]) == 2 and float(r) == 10 - 1000


def test_layout_facts():
    lay = ENV.layout
    assert (lay.width, lay.height) == (28, 27)
    assert lay.num_food == 229 and lay.num_capsules == 4 and lay.num_ghosts == 4
    assert tuple(lay.pacman_start) == (14, 1)
    assert lay.ghost_starts.tolist() == [[10, 13], [13, 13], [14, 13], [17, 13]]
    assert sorted(map(tuple, lay.capsules.tolist())) == [(1, 6), (1, 23), (26, 6), (26, 23)]
    assert lay.walls[:, 0].all() and lay.walls[:, -1].all()
    assert lay.walls[0].all() and lay.walls[-1].all()


def _grid_bfs(walls, start):
    """Plain BFS over the grid (a second implementation, for the tables)."""
    dist = np.full(walls.shape, -1)
    dist[start] = 0
    queue = deque([start])
    while queue:
        x, y = queue.popleft()
        for dx, dy in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            n = (x + dx, y + dy)
            if not walls[n] and dist[n] < 0:
                dist[n] = dist[x, y] + 1
                queue.append(n)
    return dist


def test_precomputed_distances_are_bfs_distances():
    lay = ENV.layout
    for s, (x, y) in enumerate(lay.cells):
        ref = _grid_bfs(lay.walls, (x, y))
        np.testing.assert_array_equal(lay.distance[s], ref[lay.cells[:, 0], lay.cells[:, 1]])
    assert lay.distance.max() < pl.UNREACHABLE  # one connected maze
    # Each first step starts a shortest path.
    src, dst = np.nonzero(lay.distance > 0)
    nxt = lay.neighbours[src, lay.first_step[src, dst]]
    assert (nxt >= 0).all()
    np.testing.assert_array_equal(lay.distance[nxt, dst], lay.distance[src, dst] - 1)
    assert (lay.first_step[np.arange(lay.num_cells), np.arange(lay.num_cells)] == -1).all()


def test_first_step_is_the_earliest_direction_of_any_shortest_path():
    # BFS exploring N, S, E, W keeps each level's queue sorted by first step, so the
    # recorded first step is the smallest direction that starts some shortest path.
    lay = ENV.layout
    src, dst = np.nonzero(lay.distance > 0)
    expected = np.full(src.shape, 4)
    for d in range(3, -1, -1):
        nb = lay.neighbours[src, d]
        ok = nb >= 0
        starts = np.zeros_like(ok)
        starts[ok] = lay.distance[nb[ok], dst[ok]] == lay.distance[src[ok], dst[ok]] - 1
        expected = np.where(starts, d, expected)
    np.testing.assert_array_equal(lay.first_step[src, dst], expected)


def test_hand_built_agents_inside_walls_are_refused():
    with pytest.raises(ValueError, match="Pacman at"):
        ENV.make_state((14, 2))
    with pytest.raises(ValueError, match="ghost"):
        ENV.make_state((14, 1), ghosts_with(0, (13.5, 2)))


def test_custom_layout_and_bad_layouts(tmp_path):
    lay = tmp_path / "tiny.lay"
    lay.write_text("%%%%%\n%P.G%\n%%%%%\n")
    env = envs.make("pacman", layout=lay)
    assert env.layout.num_food == 1 and env.num_ghosts == 1
    obs, _ = env.reset(KEY)
    assert obs.shape == (24,)
    bad = tmp_path / "bad.lay"
    bad.write_text("%%%\n%x%\n%%%\n")
    with pytest.raises(ValueError, match="unknown Pacman layout characters"):
        envs.make("pacman", layout=bad)
    bad.write_text("%%%%\n%.G%\n%%%%\n")
    with pytest.raises(ValueError, match="exactly one 'P'"):
        envs.make("pacman", layout=bad)


# --- the rules, on hand-built states ----------------------------------------------------
def step(state, action, params=TARGET, key=KEY):
    return STEP(key, state, jnp.int32(action), params)


def test_eating_food_and_illegal_move_is_a_stop():
    s0 = ENV.initial_state()
    _, s, r, te, tr, info = step(s0, N)  # a wall north of the start
    assert tuple(s.pacman_pos) == (14, 1) and float(r) == 0.0
    _, s, r, te, tr, info = step(s0, E)
    assert tuple(s.pacman_pos) == (15, 1)
    assert float(r) == 10.0 and not bool(s.food[15, 1]) and bool(s0.food[15, 1])
    np.testing.assert_array_equal(info["events"], [1, 0, 0, 0, 0, 1])
    assert float(info["food_eaten_fraction"]) == pytest.approx(1 / 229, rel=1e-5)
    assert not te and not tr


def test_capsule_scares_ghosts_who_then_move_at_half_speed():
    s0 = ENV.make_state((1, 7))
    _, s, r, *_, info = step(s0, S)
    assert tuple(s.pacman_pos) == (1, 6) and float(r) == 150.0
    assert not bool(s.capsules[0]) and bool(s.capsules[1:].all())  # (1, 6) is listed first
    np.testing.assert_array_equal(s.scared_timer, [49] * 4)  # 50, minus each ghost's turn
    moved = np.abs(np.asarray(s.ghost_pos2) - np.asarray(s0.ghost_pos2)).sum(-1)
    np.testing.assert_array_equal(moved, [1] * 4)  # half a cell each


def test_half_speed_ghost_keeps_going_between_grid_points():
    s0 = ENV.make_state((14, 1), ghosts_with(0, (5.5, 1)), ghost_dir=W, scared_timer=20)
    s = step(s0, N)[1]
    assert ENV.ghost_positions(s)[0].tolist() == [5.0, 1.0]
    assert int(s.ghost_dir[0]) == W and int(s.scared_timer[0]) == 19


@pytest.mark.parametrize("direction,end", [(W, 5.0), (E, 6.0)])
def test_snap_to_grid_at_timer_one(direction, end):
    # (5, 1) in the bottom corridor: a ghost travelling W (or E) can only go on.
    s0 = ENV.make_state((14, 1), ghosts_with(0, (5, 1)), ghost_dir=direction, scared_timer=1)
    s = step(s0, N)[1]
    # It moves half a cell, then Berkeley's nearestPoint rounds halves up.
    assert ENV.ghost_positions(s)[0].tolist() == [end, 1.0]
    assert int(s.scared_timer[0]) == 0


def test_eating_a_scared_ghost_sends_it_home():
    s0 = ENV.make_state((3, 21), ghosts_with(0, (4, 21)), scared_timer=[10, 0, 0, 0])
    _, s, r, te, _, info = step(s0, E)
    np.testing.assert_array_equal(info["events"], [1, 0, 1, 0, 0, 1])
    assert float(r) == 10.0  # target: ghosts are worth 0
    assert not te and float(info["ghosts_eaten"]) == 1 and int(s.ghosts_eaten) == 1
    # Home, timer 0, then its own (full-speed) move out of its dead-end start.
    assert int(s.scared_timer[0]) == 0
    assert np.abs(ENV.ghost_positions(s)[0] - np.array([10.0, 13.0])).sum() == 1.0
    r_source = step(s0, E, SOURCE)[2]
    assert float(r_source) == 5000 + 10 + 1


def test_being_eaten_on_pacmans_move_ends_the_round():
    s0 = ENV.make_state((3, 21), ghosts_with(0, (4, 21)))
    _, s, r, te, tr, info = step(s0, E)
    assert bool(te) and not bool(tr)
    assert float(r) == 10 - 500
    assert float(info["died"]) == 1 and float(info["won"]) == 0
    np.testing.assert_array_equal(s.ghost_pos2, s0.ghost_pos2)  # no ghost moved after


def test_being_eaten_on_a_ghost_move_stops_the_later_ghosts():
    # Ghost 1 at (5, 1) travelling W must step onto Pacman at (4, 1) (north is a wall).
    g = far_ghosts()
    g[1] = (5, 1)
    s0 = ENV.make_state((4, 1), g, ghost_dir=[4, W, 4, 4])
    _, s, r, te, *_ , info = step(s0, N)
    assert bool(te) and float(r) == -500 and float(info["died"]) == 1
    gp = ENV.ghost_positions(s)
    assert gp[1].tolist() == [4.0, 1.0]
    assert not np.array_equal(gp[0], g[0])  # ghost 0 moved before
    np.testing.assert_array_equal(gp[2:], g[2:])  # ghosts 2 and 3 never moved


def test_winning():
    s0 = ENV.make_state((14, 1), food=only_food((15, 1)))
    _, s, r, te, tr, info = step(s0, E)
    assert bool(te) and float(r) == 1010 and float(info["won"]) == 1
    assert float(info["food_eaten_fraction"]) == 1.0
    np.testing.assert_array_equal(s.ghost_pos2, s0.ghost_pos2)
    assert float(step(s0, E, SOURCE)[2]) == 10 + 100 + 1


def _ghost0_moves(state, params, n=4000):
    keys = jax.random.split(jax.random.key(7), n)
    out = jax.jit(jax.vmap(lambda k: ENV.transition(k, state, jnp.int32(N), params)[1]))(keys)
    delta = np.asarray(out.ghost_pos2[:, 0] - state.ghost_pos2[0])
    moves = {N: (0, 1), S: (0, -1), E: (1, 0), W: (-1, 0)}
    freq = {}
    for d, v in moves.items():
        freq[d] = np.mean(np.all(np.sign(delta) == v, axis=-1))
    return freq


GHOST_SAMPLES = 16_000


def _assert_chases_with_probability_point_eight(f, best, other, n=GHOST_SAMPLES):
    """The ghost takes one of its 2 best directions with 0.8 / 2 + 0.2 / 4 = 0.45 each and
    the 2 others with 0.2 / 4 = 0.05 each (4 legal moves). Tolerances: 4 standard errors of
    a frequency over n = 16000 draws, sqrt(p (1 - p) / n): 4 x 0.0039 = 0.016 at 0.45,
    4 x 0.0017 = 0.0069 at 0.05. A chase probability q gives q / 2 + (1 - q) / 4 and
    (1 - q) / 4; q = 0.7 or 0.9 moves them by 0.025 (6 and 14 standard errors), so neither
    passes. The chase probability itself, f(best) - f(other) summed, is an average of +-1
    draws with sd sqrt(1 - 0.8^2) = 0.6: 4 x 0.6 / sqrt(n) = 0.019, against 0.1 to 0.7/0.9."""
    for d in best:
        assert f[d] == pytest.approx(0.45, abs=4 * np.sqrt(0.45 * 0.55 / n)), f
    for d in other:
        assert f[d] == pytest.approx(0.05, abs=4 * np.sqrt(0.05 * 0.95 / n)), f
    chase = sum(f[d] for d in best) - sum(f[d] for d in other)
    assert chase == pytest.approx(0.8, abs=4 * 0.6 / np.sqrt(n)), f


def test_ghost_moves_toward_pacman_with_probability_point_eight():
    # Ghost at the (6, 21) crossing, Pacman to the south-east: S and E are best.
    s0 = ENV.make_state((14, 1), ghosts_with(0, (6, 21)))
    f = _ghost0_moves(s0, TARGET, n=GHOST_SAMPLES)
    _assert_chases_with_probability_point_eight(f, best=(S, E), other=(N, W))


def test_scared_ghost_moves_away():
    s0 = ENV.make_state((14, 1), ghosts_with(0, (6, 21)), scared_timer=30)
    f = _ghost0_moves(s0, TARGET, n=GHOST_SAMPLES)
    _assert_chases_with_probability_point_eight(f, best=(N, W), other=(S, E))


def test_ghost_does_not_reverse_unless_at_a_dead_end(tmp_path):
    # Travelling E at the crossing: W (reverse) is never taken.
    s0 = ENV.make_state((14, 1), ghosts_with(0, (6, 21)), ghost_dir=E)
    f = _ghost0_moves(s0, TARGET, n=1000)
    assert f[W] == 0 and f[S] + f[E] + f[N] == 1
    lay = tmp_path / "dead_end.lay"
    lay.write_text("%%%%%%\n%P..G%\n%%%%%%\n")
    env = envs.make("pacman", layout=lay)
    s = env.make_state((1, 1), [(4, 1)], ghost_dir=E)  # dead end: must turn back
    s = env.transition(KEY, s, jnp.int32(N), env.default_params)[1]
    assert env.ghost_positions(s)[0].tolist() == [3.0, 1.0]


def test_source_dynamics_always_scared_half_speed_tolerance():
    s0 = ENV.initial_state()
    s = step(s0, N, SOURCE)[1]  # a stop still counts as a Pacman move
    np.testing.assert_array_equal(s.scared_timer, [79] * 4)
    moved = np.abs(np.asarray(s.ghost_pos2) - np.asarray(s0.ghost_pos2)).sum(-1)
    np.testing.assert_array_equal(moved, [1] * 4)
    # Half a cell apart is not a collision at tolerance 0.4 (it is at 0.7).
    s1 = ENV.make_state((3, 21), ghosts_with(0, (3.5, 21)), ghost_dir=E, scared_timer=80)
    assert float(step(s1, N, SOURCE)[-1]["events"][2]) == 0
    assert float(step(s1, N, TARGET)[-1]["events"][2]) == 1


def test_truncation_at_600_steps():
    s0 = ENV.make_state((14, 1), time=599)
    _, s, _, te, tr, info = step(s0, N)
    assert bool(tr) and not bool(te) and int(info["episode_length"]) == 600
    assert not bool(step(ENV.make_state((14, 1), time=598), N)[4])


# --- features ---------------------------------------------------------------------------
def test_initial_features_by_hand():
    obs, _ = ENV.reset(KEY)
    obs = np.asarray(obs)
    np.testing.assert_array_equal(obs[0:4], [1, 1, 0, 0])  # walls N and S
    np.testing.assert_array_equal(obs[4:8], [0, 0, 0, 0])  # no ghost near
    np.testing.assert_array_equal(obs[12:16], [0, 0, 1, 1])  # food both sides, tied
    np.testing.assert_array_equal(obs[16:20], [0, 0, 0, 0])
    np.testing.assert_array_equal(obs[20:24], [0, 0, 1, 0])  # capsule (26, 6): east


def test_ghost_near_sees_only_whole_cells_and_not_through_pacman():
    # Pacman (3, 21); a ghost two cells east at (5, 21).
    obs = np.asarray(OBS(ENV.make_state((3, 21), ghosts_with(0, (5, 21)))))
    np.testing.assert_array_equal(obs[4:8], [0, 0, 1, 0])
    np.testing.assert_array_equal(obs[8:12], [0, 0, 1, 0])
    # The search goes 2 deep from the neighbour: 3 cells from Pacman is seen, 4 is not;
    # at a half cell a ghost is not seen, though the far-ghost feature (truncated
    # position) still points east.
    obs = np.asarray(OBS(ENV.make_state((3, 21), ghosts_with(0, (6, 21)))))
    assert obs[4:8].tolist() == [0, 0, 1, 0]
    obs = np.asarray(OBS(ENV.make_state((3, 21), ghosts_with(0, (7, 21)))))
    assert obs[4:8].sum() == 0
    obs = np.asarray(OBS(ENV.make_state((3, 21), ghosts_with(0, (4.5, 21)), ghost_dir=E)))
    assert obs[4:8].sum() == 0 and obs[8:12].tolist() == [0, 0, 1, 0]
    # Pacman at (1, 20), ghost at (1, 21): from the south neighbour (1, 19) it is two
    # steps away only through Pacman's cell, so only the north bit is set.
    obs = np.asarray(OBS(ENV.make_state((1, 20), ghosts_with(0, (1, 21)))))
    np.testing.assert_array_equal(obs[4:8], [1, 0, 0, 0])


def test_nearest_ghost_ties_set_several_bits():
    # Two ghosts three cells away on either side of Pacman on the y=21 row.
    g = far_ghosts()
    g[0], g[3] = (8, 21), (14, 21)
    obs = np.asarray(OBS(ENV.make_state((11, 21), g)))
    np.testing.assert_array_equal(obs[8:12], [0, 0, 1, 1])


@pytest.mark.parametrize("bug", [True, False])
def test_timer_feature_and_the_authors_index_bug(bug):
    params = TARGET.replace(authors_timer_bug=jnp.bool_(bug))
    # Nearest ghost is ghost 0 (timer 40), ghost 1 at home has timer 0.
    s = ENV.make_state((3, 21), ghosts_with(0, (5, 21)), scared_timer=[40, 0, 0, 0])
    bits = np.asarray(ENV.observe(s, params))[16:20]
    np.testing.assert_array_equal(bits, [0, 0, 0, 0] if bug else [1, 1, 1, 1])
    # Nearest is ghost 1 (own timer 0); with the bug it reads ghost 0's timer 25.
    s = ENV.make_state((3, 21), ghosts_with(1, (5, 21)), scared_timer=[25, 0, 0, 0])
    bits = np.asarray(ENV.observe(s, params))[16:20]
    np.testing.assert_array_equal(bits, [1, 1, 1, 0] if bug else [0, 0, 0, 0])


def test_food_and_capsule_first_steps():
    # Only food at (6, 24): from the (6, 21) crossing the way is north.
    s = ENV.make_state((6, 21), food=only_food((6, 24)), capsules=[False] * 4)
    obs = np.asarray(OBS(s))
    np.testing.assert_array_equal(obs[12:16], [1, 0, 0, 0])
    assert obs[20:24].sum() == 0  # no capsules left: no bits
    s = ENV.make_state((3, 21), capsules=[False, False, True, False])
    np.testing.assert_array_equal(np.asarray(OBS(s))[20:24], [0, 0, 0, 1])  # (1, 23) via W


def reference_features(state, bug=True):
    """The authors' VectorFeatureExtractor re-done with Python searches on one state."""
    lay = ENV.layout
    walls = lay.walls
    px, py = (int(v) for v in state.pacman_pos)
    ghosts = [tuple(g) for g in (np.asarray(state.ghost_pos2) / 2).tolist()]
    timers = [0, *np.asarray(state.scared_timer).tolist()]  # agentStates order
    dirs = [(0, 1), (0, -1), (1, 0), (-1, 0)]

    def nbrs(x, y):
        return [(x + dx, y + dy) for dx, dy in dirs if not walls[x + dx, y + dy]]

    def search(targets, stop_at_targets):
        fringe = deque([(px, py, 0, None)])
        expanded, best, found = set(), None, []
        while fringe:
            x, y, dist, first = fringe.popleft()
            if (x, y) in expanded:
                continue
            expanded.add((x, y))
            if (x, y) in targets:
                if best is None or dist < best:
                    best, found = dist, [(first, (x, y))]
                elif dist == best:
                    found.append((first, (x, y)))
                if stop_at_targets:
                    continue
            for n in nbrs(x, y):
                if n not in expanded:
                    step = dirs.index((n[0] - x, n[1] - y)) if first is None else first
                    fringe.append((*n, dist + 1, step))
        return found

    wall = [int(walls[px + dx, py + dy]) for dx, dy in dirs]
    near = []
    for dx, dy in dirs:
        seen = False
        if not walls[px + dx, py + dy]:
            fringe, expanded = deque([(px + dx, py + dy, 0)]), {(px, py)}
            while fringe and not seen:
                x, y, dist = fringe.popleft()
                if (x, y) in expanded or dist > 2:
                    continue
                expanded.add((x, y))
                seen = any(g == (x, y) for g in ghosts)
                fringe.extend((*n, dist + 1) for n in nbrs(x, y))
        near.append(int(seen))
    food = {tuple(c) for c in np.argwhere(np.asarray(state.food))}
    food_bits = [0] * 4
    for first, _ in search(food, True):
        food_bits[first] = 1
    int_ghosts = [(int(x), int(y)) for x, y in ghosts]
    ghost_bits, timer_bits = [0] * 4, [0] * 4
    for first, cell in search(set(int_ghosts), False):
        if first is not None:
            ghost_bits[first] = 1
        i = int_ghosts.index(cell)
        t = timers[i] if bug else timers[i + 1]
        for b, th in enumerate((0, 10, 20, 30)):
            timer_bits[b] |= int(t > th)
    present = np.asarray(state.capsules)
    caps = {tuple(c) for c in lay.capsules[present].tolist()}
    cap_bits = [0] * 4
    for first, _ in search(caps, False):
        cap_bits[first] = 1
    return np.array(wall + near + ghost_bits + food_bits + timer_bits + cap_bits)


@pytest.fixture(scope="module")
def rollout():
    """Random play, 32 envs x 200 steps on each task."""
    return {
        name: random_legal_rollout(ENV, ENV.task(name), jax.random.key(3), 32, 200)
        for name in ("target", "source")
    }


def test_features_match_a_reference_search_on_visited_states(rollout):
    rng = np.random.default_rng(0)
    for name, traj in rollout.items():
        states = traj["state"]
        for t, n in zip(rng.integers(0, 200, 150), rng.integers(0, 32, 150), strict=True):
            s = jax.tree.map(lambda a, t=t, n=n: a[t, n], states)
            np.testing.assert_array_equal(traj["obs"][t, n], reference_features(s), err_msg=name)
            no_bug = TARGET.replace(authors_timer_bug=jnp.bool_(False))
            np.testing.assert_array_equal(
                np.asarray(ENV.observe(s, no_bug)), reference_features(s, bug=False)
            )


# --- invariants over random play --------------------------------------------------------
def test_no_agent_is_ever_inside_a_wall(rollout):
    walls = ENV.layout.walls
    for traj in rollout.values():
        s = traj["next_state"]
        p = s.pacman_pos.reshape(-1, 2)
        assert not walls[p[:, 0], p[:, 1]].any()
        g2 = s.ghost_pos2.reshape(-1, 2)
        lo, hi = g2 // 2, (g2 + 1) // 2  # the cells a half-way ghost lies between
        assert not walls[lo[:, 0], lo[:, 1]].any() and not walls[hi[:, 0], hi[:, 1]].any()
        assert set(np.unique(traj["obs"])) <= {0, 1}


def test_rewards_are_events_times_weights(rollout):
    for name, traj in rollout.items():
        w = np.asarray(ENV.task(name).reward_weights)
        np.testing.assert_allclose(traj["reward"], traj["events"] @ w, rtol=1e-6)


@functools.cache
def _play_on(num_steps):
    """Random play of `num_steps` steps from given (batched) states, as the rollout's."""
    def one(params, carry, k):
        state = carry
        k_act, k_env = jax.random.split(k)
        n = state.time.shape[0]
        action = jax.random.randint(k_act, (n,), 0, ENV.num_actions)
        _, nxt, r, te, tr, info = jax.vmap(ENV.step, in_axes=(0, 0, 0, None))(
            jax.random.split(k_env, n), state, action, params)
        return nxt, dict(reward=r, terminated=te, truncated=tr, **info)

    @jax.jit
    def run(key, state, params):
        return jax.lax.scan(functools.partial(one, params), state,
                            jax.random.split(key, num_steps))[1]

    return run


def test_episode_statistics(rollout):
    keys = ("episode_done", "won", "died", "terminated", "food_eaten_fraction", "ghosts_eaten",
            "events")
    for name, traj in rollout.items():
        # Random chasers rarely end an episode in 200 steps: each task's play is continued
        # from its last states put 5 steps before the 600-step clock, so that every env
        # ends an episode there (by the clock, or sooner).
        last = jax.tree.map(lambda a: a[-1], traj["next_state"])
        last = last.replace(time=jnp.full_like(last.time, 595))
        more = _play_on(10)(jax.random.key(11), last, ENV.task(name))
        traj = {k: np.concatenate([traj[k], np.asarray(more[k])]) for k in keys}
        done = traj["episode_done"]
        assert done[200:].any(axis=0).all(), name  # every env ended one in the last 10
        assert done.sum() >= 32, name
        won, died = traj["won"][done], traj["died"][done]
        assert won.size == died.size == done.sum() > 0
        assert ((won + died) <= 1).all()
        np.testing.assert_array_equal(won + died > 0, traj["terminated"][done])
        frac = traj["food_eaten_fraction"][done]
        assert ((frac >= 0) & (frac <= 1)).all()
        ge = traj["ghosts_eaten"][done]
        assert (ge == np.round(ge)).all() and (ge >= 0).all()
        assert (traj["food_eaten_fraction"][~done] == 0).all()  # 0 off episode ends
        # Episode-ending sums of events agree with the statistics.
        np.testing.assert_array_equal(traj["events"][..., 4][done], won)


def test_determinism():
    a = random_legal_rollout(ENV, TARGET, jax.random.key(5), 8, 100)
    b = random_legal_rollout(ENV, TARGET, jax.random.key(5), 8, 100)
    for k in ("obs", "reward", "action"):
        np.testing.assert_array_equal(a[k], b[k])
    np.testing.assert_array_equal(a["state"].ghost_pos2, b["state"].ghost_pos2)
    c = random_legal_rollout(ENV, TARGET, jax.random.key(6), 8, 100)  # another key: other play
    assert not np.array_equal(a["action"], c["action"])
    assert not np.array_equal(a["state"].ghost_pos2, c["state"].ghost_pos2)


def test_vmap_over_the_two_tasks():
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), TARGET, SOURCE)
    s0 = ENV.make_state((3, 21), ghosts_with(0, (4, 21)), scared_timer=[10, 0, 0, 0])
    out = jax.jit(jax.vmap(ENV.step, in_axes=(None, None, None, 0)))(KEY, s0, jnp.int32(E), both)
    one = jax.jit(ENV.step)
    for i, params in enumerate((TARGET, SOURCE)):
        ref = one(KEY, s0, jnp.int32(E), params)
        np.testing.assert_array_equal(out[0][i], ref[0])
        assert float(out[2][i]) == float(ref[2])
    assert out[2].tolist() == [10.0, 5011.0]


def test_step_traces_once():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(key, state, action):
        return ENV.step(key, state, action, TARGET)

    state = ENV.initial_state()
    for i in range(3):
        _, state, *_ = f(jax.random.key(i), state, jnp.int32(i % 4))


def test_gymnasium_check_env_and_render():
    genv = envs.to_gymnasium(ENV, seed=0, render_mode="rgb_array")
    check_env(genv, skip_render_check=True)
    genv.reset(seed=0)
    frame = genv.render()
    assert frame.shape == (27 * 8, 28 * 8, 3) and frame.dtype == np.uint8
    assert frame.reshape(-1, 3).max(0).tolist()[0] == 255  # something is drawn


def test_the_authors_shipped_policies_play_as_measured():
    """Their avoider and chaser behave here as SPEC.md measured them (target task)."""
    from artjax.paper import authors_teachers
    from artjax.run.evaluate import evaluate_policy

    if not authors_teachers.default_dir().is_dir():
        pytest.skip(f"the authors' teachers are not in {authors_teachers.default_dir()}")
    out = {}
    for name in ("pacman_avoider", "pacman_chaser"):
        policy = authors_teachers.make_sampler(name)
        stats = evaluate_policy(ENV, TARGET, policy, jax.random.key(0), 100)
        out[name] = {k: float(np.mean(v)) for k, v in stats.items()}
    # SPEC.md (1000 episodes): avoider 1712 +- 26 return, 72% food; chaser 754 +- 20, 39%.
    avoider, chaser = out["pacman_avoider"], out["pacman_chaser"]
    assert 1400 < avoider["episode_return"] < 2000 and 0.62 < avoider["food_eaten_fraction"] < 0.82
    assert 550 < chaser["episode_return"] < 1000 and 0.3 < chaser["food_eaten_fraction"] < 0.5
    assert chaser["ghosts_eaten"] > avoider["ghosts_eaten"]
