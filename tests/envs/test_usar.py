"""USAR dynamics: invariants under random legal play, the reward formula, hand-worked cases."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import facing_grid as fg
from envs.room_layout import WALL
from tests.envs.rollouts import random_legal_rollout
from tests.envs.stats import assert_uniform

ENV = envs.make("usar")
TARGET = ENV.task("target")
DIRS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])


@pytest.fixture(scope="module")
def traj():
    return random_legal_rollout(ENV, TARGET, jax.random.key(0), num_envs=64, num_steps=700)


def _block_of(pos):
    return (pos[..., 0] // 4) * 4 + pos[..., 1] // 4


def test_reset_placement_rules():
    keys = jax.random.split(jax.random.key(1), 2000)
    obs, st = jax.jit(jax.vmap(ENV.reset, in_axes=(0, None)))(keys, TARGET)
    obs, st = np.asarray(obs), jax.tree.map(np.asarray, st)
    cells = ENV.layout.cells
    ok = np.zeros((17, 17), dtype=bool)
    for b in range(16):
        for k in np.nonzero(ENV.layout.object_ok[b])[0]:
            ok[tuple(ENV.layout.block_cells[b, k])] = True
    agent, rubble, victim = st.agent_pos, st.rubble_pos[:, 0], st.victim_pos
    assert (cells[agent[:, 0], agent[:, 1]] != WALL).all()
    assert ok[rubble[:, 0], rubble[:, 1]].all() and ok[victim[:, 0], victim[:, 1]].all()
    assert not (agent == rubble).all(-1).any() and not (agent == victim).all(-1).any()
    assert not (rubble == victim).all(-1).any()
    assert st.rubble_present.all() and (st.time == 0).all()
    # The authors' reset: every one of the 16 blocks gets the agent, rubble and victim.
    for where in (agent, rubble, victim):
        assert len(np.unique(_block_of(where))) == 16
    # Observation: 126 walls and 19 floor cells, exactly one agent, rubble and victim.
    assert ((obs[..., 0] == 2).sum((1, 2)) == 126).all()
    assert ((obs[..., 0] == 3).sum((1, 2)) == 19).all()
    for code in (6, 8, 10):
        assert ((obs[..., 0] == code).sum((1, 2)) == 1).all()
    i = np.arange(len(obs))
    np.testing.assert_array_equal(obs[i, agent[:, 0], agent[:, 1]], np.stack(
        [np.full(len(i), 10), np.zeros(len(i)), st.agent_dir], -1))
    rubble_codes = obs[i, rubble[:, 0], rubble[:, 1]]
    victim_codes = obs[i, victim[:, 0], victim[:, 1]]
    np.testing.assert_array_equal(rubble_codes, np.tile([6, 0, 0], (len(i), 1)))
    np.testing.assert_array_equal(victim_codes, np.tile([8, 1, 0], (len(i), 1)))


def test_ten_rubble_in_distinct_blocks():
    env = envs.make("usar10")
    keys = jax.random.split(jax.random.key(2), 500)
    obs, st = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, env.default_params)
    blocks = _block_of(np.asarray(st.rubble_pos))
    assert all(len(set(b)) == 10 for b in blocks)
    assert ((np.asarray(obs)[..., 0] == 6).sum((1, 2)) == 10).all()


def test_agent_never_enters_a_wall(traj):
    pos = traj["next_state"].agent_pos
    assert (ENV.layout.cells[pos[..., 0], pos[..., 1]] != WALL).all()


def _front_code(obs, state):
    front = state.agent_pos + DIRS[state.agent_dir]
    t, n = np.indices(front.shape[:2])
    return obs[t, n, front[..., 0], front[..., 1], 0]


def test_mask_rules(traj):
    mask, front = traj["mask"], _front_code(traj["obs"], traj["state"])
    facing_rubble = front == 6
    assert not mask[..., [3, 4, 6]].any()  # pickup, drop, done never legal
    np.testing.assert_array_equal(mask[..., 5], facing_rubble)  # toggle only at rubble
    assert (mask[facing_rubble].sum(-1) == 1).all()  # ... and then nothing else is
    normal = ~facing_rubble
    assert mask[normal][:, :2].all()
    np.testing.assert_array_equal(mask[normal][:, 2], front[normal] != 2)
    # The mask in info is the mask of the returned observation, after auto-resets too.
    np.testing.assert_array_equal(
        traj["action_mask"],
        jax.vmap(jax.vmap(ENV.action_mask, in_axes=(0, None)), in_axes=(0, None))(
            traj["next_state"], TARGET),
    )


def test_rubble_never_reappears_within_an_episode(traj):
    before, after = traj["state"].rubble_present, traj["next_state"].rubble_present
    done = traj["episode_done"]
    assert not (~before & after)[~done].any()
    removed = before & ~after
    assert (traj["action"][removed[..., 0]] == fg.TOGGLE).all()
    assert removed.any(), "random play should remove some rubble"


def test_rewards_follow_the_formula(traj):
    t = traj["episode_length"]
    ev = traj["events"]
    time = traj["state"].time + 1
    expect = ev[..., 0] * np.maximum(0, 0.5 - 0.9 * time / 500) + ev[..., 1] * np.maximum(
        0, 1.0 - 0.9 * time / 500)
    np.testing.assert_allclose(traj["reward"], expect, rtol=1e-6, atol=1e-7)
    assert (traj["reward"][ev.sum(-1) == 0] == 0).all()
    assert ev[..., 1].sum() > 0 and ev[..., 0].sum() > 0
    # Episode returns add up the rewards of each completed episode.
    assert (t[traj["episode_done"]] > 0).all()


def test_termination_and_truncation(traj):
    te, tr, time = traj["terminated"], traj["truncated"], traj["state"].time + 1
    np.testing.assert_array_equal(te, traj["events"][..., 1] == 1)
    np.testing.assert_array_equal(tr, (time >= 500) & ~te)
    assert tr.any()
    assert not (te & tr).any()
    np.testing.assert_array_equal(traj["episode_done"], te | tr)
    # After an episode ends the next state is a fresh reset.
    done = traj["episode_done"]
    assert (traj["next_state"].time[done] == 0).all()
    assert (traj["next_state"].time[~done] == time[~done]).all()
    np.testing.assert_array_equal(traj["final_obs"][~done], traj["next_obs"][~done])


def test_episode_statistics(traj):
    done = traj["episode_done"]
    ret = traj["episode_return"]
    # Reconstruct each env's running return and compare at episode ends.
    run = np.zeros(traj["reward"].shape[1])
    for t in range(len(ret)):
        run = run + traj["reward"][t]
        np.testing.assert_allclose(ret[t][done[t]], run[done[t]], rtol=1e-5)
        run[done[t]] = 0
    np.testing.assert_array_equal(traj["victim_found"][done], traj["terminated"][done])
    assert (ret[~done] == 0).all() and (traj["victim_found"][~done] == 0).all()


def test_same_key_same_trajectory():
    a = random_legal_rollout(ENV, TARGET, jax.random.key(5), num_envs=64, num_steps=700)
    b = random_legal_rollout(ENV, TARGET, jax.random.key(5), num_envs=64, num_steps=700)
    for k in ("obs", "action", "reward", "terminated"):
        np.testing.assert_array_equal(a[k], b[k])
    c = random_legal_rollout(ENV, TARGET, jax.random.key(6), num_envs=64, num_steps=700)
    assert not np.array_equal(a["obs"], c["obs"])  # another key, other layouts and play
    assert not np.array_equal(a["action"], c["action"])


def test_vmap_over_tasks_gives_each_its_rewards():
    params = jax.tree.map(lambda a, b: jnp.stack([a, b]), ENV.task("source"), TARGET)
    key = jax.random.key(7)
    src = random_legal_rollout(ENV, ENV.task("source"), key, num_envs=64, num_steps=700)
    tgt = random_legal_rollout(ENV, TARGET, key, num_envs=64, num_steps=700)
    # Same key, same play (the mask does not depend on the task); rewards differ by rubble.
    np.testing.assert_array_equal(src["action"], tgt["action"])
    rubble_steps = src["events"][..., 0] > 0
    assert rubble_steps.any()
    time = src["state"].time[rubble_steps] + 1
    assert (src["reward"][rubble_steps] == 0).all()
    np.testing.assert_allclose(
        tgt["reward"][rubble_steps], np.maximum(0, 0.5 - 0.9 * time / 500), rtol=1e-6)

    def step_both(p, s, a, k):
        return ENV.step(k, s, a, p)

    _, st = ENV.reset(jax.random.key(0), TARGET)
    # Put rubble in front of the agent and toggle, under a vmap over the two tasks.
    front = st.agent_pos + jnp.array(DIRS)[st.agent_dir]
    st = st.replace(rubble_pos=front[None], time=jnp.int32(9))
    _, _, r, *_ = jax.vmap(step_both, in_axes=(0, None, None, None))(
        params, st, jnp.int32(fg.TOGGLE), jax.random.key(1))
    np.testing.assert_allclose(np.asarray(r), [0.0, 0.5 - 0.9 * 10 / 500], rtol=1e-6)


def _state(agent, direction, rubble, victim, time=0):
    return envs.usar.USARState(
        agent_pos=jnp.array(agent, jnp.int32), agent_dir=jnp.int32(direction),
        rubble_pos=jnp.array([rubble], jnp.int32), rubble_present=jnp.array([True]),
        victim_pos=jnp.array(victim, jnp.int32), time=jnp.int32(time),
        episode_return=jnp.float32(0),
    )


def test_scripted_rescue_gives_exact_rewards():
    # Room (0, 0) holds cells x, y in 1..3; its right wall opens at (4, 2).
    # Agent at (1, 2) facing +x, rubble at (2, 2), victim at (3, 1).
    st = _state((1, 2), 0, (2, 2), (3, 1))
    step = jax.jit(ENV.transition)
    key = jax.random.key(0)
    np.testing.assert_array_equal(ENV.action_mask(st, TARGET), [0, 0, 0, 0, 0, 1, 0])
    rewards = []
    script = [fg.TOGGLE, fg.FORWARD, fg.FORWARD, fg.LEFT, fg.FORWARD]
    for a in script:
        obs, st, r, te, tr, info = step(key, st, a, TARGET)
        rewards.append(float(r))
    assert bool(te) and not bool(tr)
    expect = [0.5 - 0.9 * 1 / 500, 0, 0, 0, 1.0 - 0.9 * 5 / 500]
    np.testing.assert_allclose(rewards, expect, rtol=1e-6)
    assert float(info["rubble_removed"]) == 1.0 and float(info["victim_found"]) == 1.0
    np.testing.assert_allclose(float(info["episode_return"]), sum(expect), rtol=1e-6)
    assert tuple(np.asarray(obs[2, 2])) == fg.CODE_FLOOR  # removed rubble becomes floor
    # The source task pays nothing for the rubble.
    st = _state((1, 2), 0, (2, 2), (3, 1))
    _, _, r, *_ = step(key, st, fg.TOGGLE, ENV.task("source"))
    assert float(r) == 0.0


def test_blocked_moves_and_illegal_actions():
    st = _state((1, 1), 2, (3, 3), (2, 3))  # facing the west wall
    step = jax.jit(ENV.transition)
    key = jax.random.key(0)
    np.testing.assert_array_equal(ENV.action_mask(st, TARGET), [1, 1, 0, 0, 0, 0, 0])
    for a in (fg.FORWARD, fg.PICKUP, fg.DROP, fg.TOGGLE, fg.DONE):
        _, nst, r, te, *_ = step(key, st, a, TARGET)
        np.testing.assert_array_equal(nst.agent_pos, st.agent_pos)
        assert int(nst.agent_dir) == 2 and float(r) == 0 and not bool(te)
    _, nst, *_ = step(key, st, fg.RIGHT, TARGET)
    assert int(nst.agent_dir) == 3
    _, nst, *_ = step(key, st, fg.LEFT, TARGET)
    assert int(nst.agent_dir) == 1
    # Forward into rubble does not move and does not remove it.
    st = _state((1, 2), 0, (2, 2), (3, 1))
    _, nst, *_ = step(key, st, fg.FORWARD, TARGET)
    assert tuple(np.asarray(nst.agent_pos)) == (1, 2) and bool(nst.rubble_present[0])


def test_truncation_at_500_steps():
    st = _state((1, 1), 2, (3, 3), (2, 3), time=499)
    _, nst, r, te, tr, info = jax.jit(ENV.step)(jax.random.key(0), st, fg.LEFT, TARGET)
    assert bool(tr) and not bool(te) and int(info["episode_length"]) == 500
    assert int(nst.time) == 0


def test_step_traces_once():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(key, state, action, params):
        return ENV.step(key, state, action, params)

    _, st = ENV.reset(jax.random.key(0), TARGET)
    for i in range(5):
        _, st, *_ = step(jax.random.key(i), st, jnp.int32(i % 3), TARGET)
    _, st, *_ = step(jax.random.key(9), st, jnp.int32(1), ENV.task("source"))


def test_render():
    _, st = ENV.reset(jax.random.key(0), TARGET)
    img = np.asarray(ENV.render(st))
    assert img.shape == (17 * 12, 17 * 12, 3) and img.dtype == np.uint8
    x, y = np.asarray(st.agent_pos)
    agent_tile = img[y * 12:(y + 1) * 12, x * 12:(x + 1) * 12]
    assert (agent_tile == [230, 30, 30]).all(-1).sum() > 10
    rx, ry = np.asarray(st.rubble_pos[0])
    assert (img[ry * 12 + 6, rx * 12 + 6] == [200, 40, 40]).all()


def test_reset_choices_are_uniform_and_independent():
    """Agent block, agent direction and victim block (drawn from packed words) jointly
    uniform; the rubble's block uniform: chi-square over 64,000 resets."""
    n = 64_000
    keys = jax.random.split(jax.random.key(5), n)
    _, st = jax.jit(jax.vmap(ENV.reset, in_axes=(0, None)))(keys, TARGET)
    a_block, v_block = _block_of(np.asarray(st.agent_pos)), _block_of(np.asarray(st.victim_pos))
    r_block = _block_of(np.asarray(st.rubble_pos[:, 0]))
    joint = np.zeros((16, 4, 16))
    np.add.at(joint, (a_block, np.asarray(st.agent_dir), v_block), 1)
    assert_uniform(joint)
    assert_uniform(np.bincount(r_block, minlength=16))
