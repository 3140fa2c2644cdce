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


def test_epic_tabular_matches_its_definition():
    rng = np.random.default_rng(3)
    t = rng.normal(size=(20, 4))
    s_idx = rng.integers(0, 20, 300)
    act = rng.integers(0, 4, 300)
    nxt = rng.integers(0, 20, 300)
    assert rs.epic_tabular(t, 5 * t, s_idx, act, nxt, 0.99) == pytest.approx(0, abs=1e-9)
    assert rs.epic_tabular(t, -t, s_idx, act, nxt, 0.99) == pytest.approx(1, abs=1e-9)
    # A state-only shift c(s) cancels for the s term only when shaped by a potential:
    # R + gamma phi(s') - phi(s) is not of (s, a) form, but adding a constant is.
    assert rs.epic_tabular(t, t + 7.0, s_idx, act, nxt, 0.99) == pytest.approx(0, abs=1e-9)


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
    assert all(0.0 <= e <= 1.0 for e in row["epic_adapted_target"] + row["epic_m_source"])
    assert row["D"] >= 0 and 0 <= row["D_norm"] <= 1


def test_skiing_pairs_branch_the_emulators_exactly():
    pytest.importorskip("ale_py")
    env = envs.make("skiing", max_emulators=64)
    try:
        src, tgt = env.task("source"), env.task("target")
        pairs = rs.host_state_action_pairs(env, src, tgt, jax.random.PRNGKey(3), 4, 6)
        again = rs.host_state_action_pairs(env, src, tgt, jax.random.PRNGKey(3), 4, 6)
    finally:
        env.close()
    # Every action tried at 4 x 6 states, the step taken among them (checked inside),
    # the same key giving the same tables.
    assert pairs.reward_a.shape == (24, env.num_actions) == pairs.reward_b.shape
    np.testing.assert_array_equal(pairs.reward_a, again.reward_a)
    d = rs.reward_difference(pairs)
    assert d["pairs"] == 24 * env.num_actions and d["D"] >= 0
