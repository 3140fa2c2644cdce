"""Navigation: goal corners from params, the start-on-goal rule, rewards and step limits."""

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import facing_grid as fg
from envs.navigation import NavigationState
from envs.room_layout import WALL
from tests.envs.rollouts import random_legal_rollout

ENV = envs.make("navigation")


def _state(agent, direction, goal, time=0):
    return NavigationState(
        agent_pos=jnp.array(agent, jnp.int32), agent_dir=jnp.int32(direction),
        goal_pos=jnp.array(goal, jnp.int32), time=jnp.int32(time),
        episode_return=jnp.float32(0),
    )


def test_goal_corners():
    np.testing.assert_array_equal(ENV.task("source").goal_pos, [1, 1])
    np.testing.assert_array_equal(ENV.task("target").goal_pos, [10, 10])
    obs, st = ENV.reset(jax.random.key(3), ENV.task("target"))
    obs = np.asarray(obs)
    assert obs.shape == (12, 12, 3)
    assert (obs[..., 0] == 2).sum() == 44 and (obs[..., 0] == 3).sum() == 0
    if not (np.asarray(st.agent_pos) == [10, 10]).all():
        assert tuple(obs[10, 10]) == fg.CODE_GOAL


def test_random_play_invariants():
    params = ENV.task("target")
    tr = random_legal_rollout(ENV, params, jax.random.key(0), num_envs=64, num_steps=400)
    pos = tr["next_state"].agent_pos
    assert (ENV.layout.cells[pos[..., 0], pos[..., 1]] != WALL).all()
    assert not tr["mask"][..., 3:].any()
    time = tr["state"].time + 1
    np.testing.assert_allclose(
        tr["reward"], tr["events"][..., 0] * (1 - 0.9 * time / 100), rtol=1e-6)
    reached = tr["terminated"]
    assert reached.any() and tr["truncated"].any()
    np.testing.assert_array_equal(tr["truncated"], (time >= 100) & ~reached)
    # Reaching means stepping forward onto the goal corner.
    assert (tr["action"][reached] == fg.FORWARD).all()
    np.testing.assert_array_equal(
        tr["state"].agent_pos[reached] + np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])[
            tr["state"].agent_dir[reached]], np.tile([10, 10], (reached.sum(), 1)))


def test_starting_on_the_goal_does_not_count():
    params = ENV.task("target")
    st = _state((10, 10), 2, (10, 10))
    step = jax.jit(ENV.transition)
    k = jax.random.key(0)
    obs, st, r, te, *_ = step(k, st, fg.LEFT, params)
    assert not bool(te) and float(r) == 0
    assert tuple(np.asarray(obs[10, 10])) == (10, 0, 1)  # the agent hides the goal
    # Leave and come back: +y is blocked, so turn to face -x, step, turn around, step back.
    for a in (fg.RIGHT, fg.FORWARD, fg.LEFT, fg.LEFT):
        obs, st, r, te, *_ = step(k, st, a, params)
        assert not bool(te)
    obs, st, r, te, *_ = step(k, st, fg.FORWARD, params)
    assert bool(te)
    np.testing.assert_allclose(float(r), 1 - 0.9 * 6 / 100, rtol=1e-6)


def test_step_limit_is_a_param():
    st = _state((5, 5), 0, (1, 1), time=89)
    step = jax.jit(ENV.transition)
    _, _, _, te, tr, _ = step(jax.random.key(0), st, fg.LEFT, ENV.task("source_90"))
    assert bool(tr) and not bool(te)
    _, _, _, te, tr, _ = step(jax.random.key(0), st, fg.LEFT, ENV.task("source"))
    assert not bool(tr)


def test_vmap_over_goal_corners():
    params = jax.tree.map(lambda a, b: jnp.stack([a, b]), ENV.task("source"), ENV.task("target"))
    st_tl = _state((2, 1), 2, (1, 1))  # one step east of the top-left corner, facing it
    st_br = _state((9, 10), 0, (10, 10))
    states = jax.tree.map(lambda a, b: jnp.stack([a, b]), st_tl, st_br)
    _, _, r, te, *_ = jax.vmap(ENV.transition, in_axes=(None, 0, None, 0))(
        jax.random.key(0), states, jnp.int32(fg.FORWARD), params)
    assert np.asarray(te).all()
    # Each env starts its episodes with its own task's goal.
    _, st = jax.vmap(ENV.reset, in_axes=(None, 0))(jax.random.key(0), params)
    np.testing.assert_array_equal(st.goal_pos, [[1, 1], [10, 10]])
