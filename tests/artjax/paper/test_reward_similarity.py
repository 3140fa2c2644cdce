"""D, D_norm (paper section 5.4) and EPIC (Gleave et al. 2021) on hand-computable cases."""

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from artjax.paper import reward_similarity as rs

pytestmark = pytest.mark.timeout(300)


def test_d_and_d_norm_by_hand():
    # 3 states x 2 actions; the second action of state 2 is illegal (not counted).
    a = np.array([[0.0, 1.0], [0.0, 0.0], [2.0, 9.0]])
    b = np.array([[0.0, 0.5], [0.0, 0.0], [0.0, 0.0]])
    legal = np.array([[True, True], [True, True], [True, False]])
    pairs = rs.Pairs(a, b, legal, np.zeros(0, int), np.zeros(0, int), np.zeros(0, int))
    d = rs.reward_difference(pairs)
    # |diffs| over the 5 legal pairs: 0, 0.5, 0, 0, 2 -> D = 2.5 / 5, max 2, D_norm = 0.25
    assert d["D"] == pytest.approx(0.5) and d["max_D"] == 2.0
    assert d["D_norm"] == pytest.approx(0.25) and d["pairs"] == 5
    assert d["differing_fraction"] == pytest.approx(0.4)
    assert rs.reward_difference(pairs, legal_only=False)["max_D"] == 9.0


def test_navigation_d_of_a_doubled_goal_weight():
    env = envs.make("navigation")
    target = env.task("target")
    doubled = replace(target, reward_weights=2.0 * target.reward_weights)
    pairs = rs.state_action_pairs(env, doubled, target, jax.random.PRNGKey(0), num_envs=16,
                                  steps=32)
    d = rs.reward_difference(pairs)
    # The goal pays max(0, w - 0.9 t / max_steps) (never clipped: 0.9 t / max_steps < 1):
    # doubling w = 1 adds exactly 1 at every pair that steps onto the goal, 0 elsewhere.
    goal = pairs.reward_b[pairs.legal] > 0
    assert goal.any()
    assert d["max_D"] == pytest.approx(1.0)
    assert d["D"] == pytest.approx(goal.mean(), rel=1e-5)
    assert d["D_norm"] == pytest.approx(goal.mean(), rel=1e-5)
    same = rs.reward_difference(
        rs.state_action_pairs(env, target, target, jax.random.PRNGKey(0), 16, 32))
    assert same["D"] == 0.0 and same["D_norm"] == 0.0


def _tabular(num_states=6, num_actions=3, seed=0):
    rng = np.random.default_rng(seed)
    table = jnp.asarray(rng.normal(size=(num_states, num_actions, num_states)), jnp.float32)
    phi = jnp.asarray(rng.normal(size=num_states), jnp.float32)
    eye = jnp.eye(num_states)

    def reward(tab):
        def fn(obs, action, next_obs):
            return tab[jnp.argmax(obs, -1), action, jnp.argmax(next_obs, -1)]
        return fn

    # Coverage: random transitions; samples for the expectations: every (S, A) pair.
    s = rng.integers(0, num_states, 500)
    a = rng.integers(0, num_actions, 500)
    s2 = rng.integers(0, num_states, 500)
    grid_s, grid_a = np.meshgrid(np.arange(num_states), np.arange(num_actions), indexing="ij")
    batch = (eye[s], jnp.asarray(a), eye[s2], eye[grid_s.ravel()], jnp.asarray(grid_a.ravel()))
    return table, phi, reward, batch


def test_epic_is_zero_for_rescaled_and_potential_shaped_rewards_and_one_for_negated():
    table, phi, reward, batch = _tabular()
    gamma = 0.9
    shaped = table + gamma * phi[None, None, :] - phi[:, None, None]
    assert rs.epic(reward(table), reward(3.0 * table), *batch, gamma) == pytest.approx(0, abs=1e-3)
    assert rs.epic(reward(table), reward(shaped), *batch, gamma) == pytest.approx(0, abs=1e-3)
    assert rs.epic(reward(table), reward(2.0 * shaped), *batch, gamma) == pytest.approx(
        0, abs=1e-3)
    assert rs.epic(reward(table), reward(-table), *batch, gamma) == pytest.approx(1, abs=1e-3)
    other, _, _, _ = _tabular(seed=1)
    between = rs.epic(reward(table), reward(other), *batch, gamma)
    assert 0.3 < between < 0.9  # unrelated rewards: about sqrt(1/2)


def _one_hot_reward(tab):
    """A table of (s, a) as a batched R(s, a, s') over one-hot states (s' unused)."""
    tab = jnp.asarray(tab, jnp.float32)
    return lambda obs, action, next_obs: tab[jnp.argmax(obs, -1), action]


def _epic_by_definition(table_a, table_b, s, a, s2, gamma):
    """EPIC of two (s, a) tables written out from Gleave et al. (2021), independently of
    `rs`: C(R)(s, a, s') = R(s, a) + gamma E_A R(s', A) - E_A R(s, A) - gamma E_{S,A} R
    (D_S uniform over the tabulated states, D_A uniform), then sqrt((1 - rho) / 2)."""
    def canon(t):
        t = np.asarray(t, np.float64)
        return (t[s, a] + gamma * t[s2].mean(axis=1) - t[s].mean(axis=1)
                - gamma * t.mean())

    rho = np.corrcoef(canon(table_a), canon(table_b))[0, 1]
    return float(np.sqrt(max(1.0 - rho, 0.0) / 2.0))


def test_epic_tabular_matches_its_definition():
    rng = np.random.default_rng(3)
    t = rng.normal(size=(20, 4))
    s_idx = rng.integers(0, 20, 300)
    act = rng.integers(0, 4, 300)
    nxt = rng.integers(0, 20, 300)
    assert rs.epic_tabular(t, 5 * t, s_idx, act, nxt, 0.99) == pytest.approx(0, abs=1e-9)
    assert rs.epic_tabular(t, -t, s_idx, act, nxt, 0.99) == pytest.approx(1, abs=1e-9)
    assert rs.epic_tabular(t, t + 7.0, s_idx, act, nxt, 0.99) == pytest.approx(0, abs=1e-9)
    # The three above hold for the Pearson distance alone; what follows needs the
    # canonicalisation. A 2-state x 2-action table, gamma = 1/2, D_S uniform over {0, 1},
    # D_A uniform over {0, 1}, and four coverage transitions (s, a, s'):
    #   (0, 0, 1), (0, 1, 0), (1, 1, 1), (1, 0, 0).
    gamma = 0.5
    r = np.array([[0.0, 2.0], [4.0, 6.0]])
    s, a, s2 = np.array([0, 0, 1, 1]), np.array([0, 1, 1, 0]), np.array([1, 0, 1, 0])
    # E_A R(0, A) = 1, E_A R(1, A) = 5, E_{S,A} R = 3, so
    # C(R)(s, a, s') = R(s, a) + 0.5 E_A R(s', A) - E_A R(s, A) - 0.5 * 3:
    #   (0, 0, 1): 0 + 2.5 - 1 - 1.5 =  0
    #   (0, 1, 0): 2 + 0.5 - 1 - 1.5 =  0
    #   (1, 1, 1): 6 + 2.5 - 5 - 1.5 =  2
    #   (1, 0, 0): 4 + 0.5 - 5 - 1.5 = -2
    c_r = np.array([0.0, 0.0, 2.0, -2.0])
    # B = R + c(s) with c = (0, 2): C(B) = C(R) + c(s) + 0.5 c(s') - c(s) - 0.5 E c
    #   = C(R) + 0.5 (c(s') - 1) = C(R) + (+0.5, -0.5, +0.5, -0.5) = (0.5, -0.5, 2.5, -2.5).
    b = r + np.array([[0.0], [2.0]])
    c_b = np.array([0.5, -0.5, 2.5, -2.5])
    # Both have mean 0: rho = (0 + 0 + 5 + 5) / (sqrt(8) sqrt(13)) = 10 / sqrt(104).
    hand = np.sqrt((1 - 10 / np.sqrt(104)) / 2)  # 0.0985
    # Without the canonicalisation: R = (0, 2, 6, 4), B = (0, 2, 8, 6) on the coverage,
    # centred (-3, -1, 3, 1) and (-4, -2, 4, 2): rho = 28 / sqrt(800), distance 0.0709.
    raw = np.sqrt((1 - 28 / np.sqrt(800)) / 2)
    assert abs(hand - raw) > 0.02  # the two readings are told apart
    assert rs.epic_tabular(r, b, s, a, s2, gamma) == pytest.approx(hand, abs=1e-12)
    assert _epic_by_definition(r, b, s, a, s2, gamma) == pytest.approx(hand, abs=1e-12)
    # The sample-based route on the same rewards: one-hot states, the expectations over
    # every (S, A) pair once, which makes its averages the tabular ones exactly.
    eye = jnp.eye(2)
    grid_s, grid_a = np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])
    batch = (eye[s], jnp.asarray(a), eye[s2], eye[grid_s], jnp.asarray(grid_a))
    np.testing.assert_allclose(rs.canonicalize(_one_hot_reward(r), *batch, gamma), c_r,
                               atol=1e-6)
    np.testing.assert_allclose(rs.canonicalize(_one_hot_reward(b), *batch, gamma), c_b,
                               atol=1e-6)
    assert rs.epic(_one_hot_reward(r), _one_hot_reward(b), *batch, gamma) == pytest.approx(
        hand, abs=1e-5)
    # A potential-shaped R'(s, a, s') = R(s, a) + 0.5 phi(s') - phi(s), phi = (0, 4), is not
    # of (s, a) form, so only the sample route takes it. On the coverage R' = (0 + 2, 2 + 0,
    # 6 + 2 - 4, 4 + 0 - 4) = (2, 2, 4, 0), whose Pearson distance to R's (0, 2, 6, 4) is
    # far from 0. The sample's (A, S') pairs (S' its states shifted by one: 1, 0, 0, 1) are
    # the four combinations once, so E_{A,S'} R'(x, A, S') = E_A R(x, A) + 0.5 E phi - phi(x)
    #   = 1 + 1 - 0 = 2 (x = 0), 5 + 1 - 4 = 2 (x = 1), and E R'(S, A, S') = 3 + 1 - 2 = 2:
    # C(R') = R' + 0.5 * 2 - 2 - 0.5 * 2 = R' - 2 = (0, 0, 2, -2) = C(R): EPIC 0.
    phi = jnp.array([0.0, 4.0])
    tab = jnp.asarray(r, jnp.float32)

    def shaped(obs, action, next_obs):
        i, j = jnp.argmax(obs, -1), jnp.argmax(next_obs, -1)
        return tab[i, action] + gamma * phi[j] - phi[i]

    assert rs.pearson_distance(np.array([0.0, 2, 6, 4]), np.array([2.0, 2, 4, 0])) > 0.3
    np.testing.assert_allclose(rs.canonicalize(shaped, *batch, gamma), c_r, atol=1e-6)
    assert rs.epic(_one_hot_reward(r), shaped, *batch, gamma) == pytest.approx(0, abs=1e-4)
    # Both routes agree on random tables too (the rewards of the test above).
    u = rng.normal(size=(20, 4))
    eye = jnp.eye(20)
    gs, ga = np.meshgrid(np.arange(20), np.arange(4), indexing="ij")
    batch = (eye[s_idx], jnp.asarray(act), eye[nxt], eye[gs.ravel()], jnp.asarray(ga.ravel()))
    tabular = rs.epic_tabular(t, u, s_idx, act, nxt, 0.99)
    assert tabular == pytest.approx(_epic_by_definition(t, u, s_idx, act, nxt, 0.99),
                                    abs=1e-9)
    assert rs.epic(_one_hot_reward(t), _one_hot_reward(u), *batch, 0.99) == pytest.approx(
        tabular, abs=1e-4)
    assert 0.3 < tabular < 0.9


@pytest.mark.timeout(600)
def test_table_d_reads_an_art_runs_models(tmp_path):
    from artjax import config as C
    from artjax.paper import table_d
    from artjax.run import launch
    from tests.artjax.helpers import tiny_config

    teacher = tiny_config(tmp_path / "teacher", task="source", seeds=1)
    launch.train(teacher, progress=False)
    small = tiny_config().ppo
    art = tiny_config(
        tmp_path / "navigation" / "art", method="art", teacher=str(tmp_path / "teacher"),
        reward_model=C.RewardModelConfig(teacher_steps=512, buffer_size=1024, epochs=2,
                                         minibatch_size=64, hidden=(16,)),
        adapt=C.AdaptConfig(start=200, window=100, every=100, iterations=2, teacher_ppo=small),
    )
    launch.train(art, progress=False)
    path = table_d.run(tmp_path, env_names=("navigation",), log=lambda s: None, num_envs=8,
                       steps=16)
    text = path.read_text()
    assert "| navigation | source vs target |" in text
    row = json.loads((tmp_path / "table_d.json").read_text())[0]
    assert len(row["epic_adapted_target"]) == 2  # one per seed
    # Recomputed here from what it reads: the same pairs (the measuring key, 0, and
    # sizes), D by hand, and EPIC by its definition on the run's own models.
    env = envs.make("navigation")
    pairs = rs.state_action_pairs(env, env.task("source"), env.task("target"),
                                  jax.random.PRNGKey(0), 8, 16)
    diff = np.abs(pairs.reward_a.astype(np.float64) - pairs.reward_b)[pairs.legal]
    assert diff.size == row["pairs"] > 0 and diff.max() > 0
    assert row["D"] == pytest.approx(diff.mean(), rel=1e-9)
    assert row["D_norm"] == pytest.approx(diff.mean() / diff.max(), rel=1e-9)
    cover = (pairs.s_idx, pairs.action, pairs.next_idx, table_d.GAMMA)
    assert pairs.s_idx.size > 0
    assert row["epic_source_target"] == pytest.approx(
        _epic_by_definition(pairs.reward_a, pairs.reward_b, *cover), abs=1e-9)
    _, trainer, _, state = launch.open_run(tmp_path / "navigation" / "art")
    art = trainer.method
    obs = jnp.asarray(pairs.obs)
    for seed in range(2):
        ms = jax.tree.map(lambda x, i=seed: x[i], state.method_state)
        m, me = [], []
        for a in range(env.num_actions):
            act = jnp.full((obs.shape[0],), a, jnp.int32)
            m.append(np.asarray(art.reward_net.apply(ms.m_params, obs, act)))
            me.append(np.asarray(art.adapted_reward(ms, obs, act)))
        m, me = np.stack(m, 1), np.stack(me, 1)
        assert row["epic_adapted_target"][seed] == pytest.approx(
            _epic_by_definition(me, pairs.reward_b, *cover), abs=1e-5)
        assert row["epic_m_source"][seed] == pytest.approx(
            _epic_by_definition(m, pairs.reward_a, *cover), abs=1e-5)


def test_skiing_pairs_branch_the_emulators_exactly():
    pytest.importorskip("ale_py")
    env = envs.make("skiing", max_emulators=64)
    try:
        src, tgt = env.task("source"), env.task("target")
        pairs = rs.host_state_action_pairs(env, src, tgt, jax.random.PRNGKey(3), 4, 6)
        again = rs.host_state_action_pairs(env, src, tgt, jax.random.PRNGKey(3), 4, 6)
        other = rs.host_state_action_pairs(env, src, tgt, jax.random.PRNGKey(4), 4, 3)
        # The branching itself, as host_state_action_pairs uses it: emulators saved at a
        # visited state and restored into copies. Two copies given the same actions play
        # the same steps; copies given different actions part; the saved state is left
        # where it was (a copy restored after the others plays as the first did).
        keys = jax.random.split(jax.random.PRNGKey(5), 4)
        step = jax.jit(jax.vmap(env.transition, in_axes=(0, 0, 0, None)))
        _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, tgt)
        for t in range(6):  # the 4 envs apart: each its own random actions
            act = jax.random.randint(jax.random.PRNGKey(t), (4,), 0, env.num_actions)
            state = step(keys, state, act, tgt)[1]
        saved = env.host_state(state)

        def branch(a, n=4, s=None):
            s = env.restore_host_state(state, saved) if s is None else s
            frames = []
            for _ in range(n):
                obs, s, *_ = step(keys, s, jnp.full((4,), a, jnp.int32), tgt)
                frames.append(np.asarray(obs))
            return np.stack(frames)

        first = branch(1)
        turned = [branch(a) for a in range(env.num_actions) if a != 1]
        twin = branch(1)
        live = branch(1, s=state)  # the saved emulators themselves, untouched until now
    finally:
        env.close()
    assert len({f.tobytes() for f in first[0]}) > 1  # the envs are at different states
    np.testing.assert_array_equal(first, twin)
    np.testing.assert_array_equal(first, live)
    assert all((t != first).any() for t in turned)
    # Every action tried at 4 x 6 states, the step taken among them (checked inside),
    # the same key giving the same tables, another key other states.
    assert pairs.reward_a.shape == (24, env.num_actions) == pairs.reward_b.shape
    np.testing.assert_array_equal(pairs.reward_a, again.reward_a)
    np.testing.assert_array_equal(pairs.obs, again.obs)
    assert not np.array_equal(pairs.obs[:12], other.obs)  # the first 3 steps' states
    d = rs.reward_difference(pairs)
    assert d["pairs"] == 24 * env.num_actions
    # D by hand: mean |R_source - R_target| over the legal pairs.
    diff = np.abs(pairs.reward_a.astype(np.float64) - pairs.reward_b)[pairs.legal]
    assert diff.size > 0 and d["D"] == pytest.approx(diff.mean(), rel=1e-9)
