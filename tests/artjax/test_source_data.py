"""D_T as the authors built it: random coverage, rewarded teacher steps, near misses."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from artjax import config as C
from artjax import methods, presets, source_data
from envs import facing_grid as fg
from tests.artjax.methods.test_methods import _fake_teacher

pytestmark = pytest.mark.timeout(300)


def _facing_the_goal(env, params):
    """Navigation's source task with the agent at (2, 1) facing -x: the goal (1, 1) ahead."""
    _, state = env.reset(jax.random.PRNGKey(0), params)
    return state.replace(agent_pos=jnp.array([2, 1], jnp.int32), agent_dir=jnp.int32(2))


def test_near_misses_of_a_rewarded_step_are_the_turned_agent_or_another_action():
    env = envs.make("navigation")
    params = env.task("source")
    state = _facing_the_goal(env, params)
    obs = env.observe(state)
    forward = jnp.int32(fg.FORWARD)
    assert float(env.transition(jax.random.PRNGKey(0), state, forward, params)[2]) > 0
    keys = jax.random.split(jax.random.PRNGKey(1), 400)
    m_obs, m_state, m_action = jax.vmap(env.near_miss, in_axes=(0, None, None, None, None))(
        keys, obs, state, forward, params)
    m_dir, m_action = np.asarray(m_state.agent_dir), np.asarray(m_action)
    turned = m_dir != 2
    # turned: a new direction, the same action, the turned state's own observation
    assert set(m_dir[turned]) == {0, 1, 3} and (m_action[turned] == fg.FORWARD).all()
    for i in np.flatnonzero(turned)[:5]:
        expected = env.observe(state.replace(agent_dir=jnp.int32(m_dir[i])))
        np.testing.assert_array_equal(m_obs[i], expected)
    # not turned: the same state and observation, another legal action
    legal = np.flatnonzero(np.asarray(env.action_mask(state, params)))
    assert set(m_action[~turned]) == set(legal) - {fg.FORWARD}
    np.testing.assert_array_equal(m_obs[~turned], np.broadcast_to(obs, m_obs[~turned].shape))
    assert 0.65 < turned.mean() < 0.85  # 3/4; 4 standard errors of 400 draws: +-0.087
    # every near miss of this step pays nothing
    rewards = jax.vmap(env.transition, in_axes=(0, 0, 0, None))(keys, m_state,
                                                                jnp.asarray(m_action), params)[2]
    np.testing.assert_array_equal(rewards, 0.0)


def test_collect_keeps_the_rewarded_teacher_steps_and_one_near_miss_each():
    env = envs.make("navigation")
    params = env.task("source")
    goal_seeker = lambda obs, mask: jnp.zeros(mask.shape)  # noqa: E731  (random teacher)
    samples, valid = jax.jit(lambda k: source_data.collect(
        env, params, goal_seeker, k, 16, teacher_steps=4000, random_steps=1600,
        rewarded_only=True, near_miss_prob=1.0))(jax.random.PRNGKey(0))
    reward, valid = np.asarray(samples.reward), np.asarray(valid)
    n_random, n_teacher = 1600, 4000
    assert reward.shape == (2 * (n_random + n_teacher),)
    assert valid[:n_random].all()  # all of the random policy's steps
    teacher = slice(n_random, n_random + n_teacher)
    np.testing.assert_array_equal(valid[teacher], reward[teacher] != 0)
    assert (reward[teacher] != 0).sum() >= 3  # a random walk finds the corner now and then
    misses = slice(n_random + n_teacher, None)
    np.testing.assert_array_equal(valid[misses], reward[: n_random + n_teacher] != 0)
    np.testing.assert_array_equal(reward[misses][valid[misses]], 0.0)


def _authors_d_t_config(**rm):
    cfg = replace(presets.preset("navigation"), method="art", seeds=1)
    small = C.RewardModelConfig(teacher_steps=1024, epochs=2, minibatch_size=256, hidden=(16,),
                                random_steps=2048, teacher_samples="rewarded",
                                near_misses=0.5, **rm)
    return C.validate(replace(cfg, reward_model=small))


def test_art_fits_m_on_the_authors_d_t_and_keeps_its_valid_slots_for_the_refit():
    env = envs.make("navigation")
    cfg = _authors_d_t_config(refit_m=True)
    art = methods.ART(env, cfg, _fake_teacher(env, cfg), env.task("source"))
    mstate = jax.jit(art.init)(jax.random.PRNGKey(0), env.task("target"))
    n = 2048 + 1024 // 4  # D_T's slots: random_steps + teacher_steps // 4 ("rewarded")
    assert mstate.d_t.reward.shape == (n,) and mstate.d_t_valid.shape == (n,)
    valid = np.asarray(mstate.d_t_valid)
    assert valid[:2048].all() and not valid.all()  # packed: the valid samples first
    assert valid[: valid.sum()].all()
    assert float(mstate.m_metrics["d_t_samples"]) == valid.sum()
    assert float(mstate.m_metrics["d_t_dropped"]) == 0
    assert np.isfinite(float(mstate.m_metrics["m_train_loss"]))
    joint, joint_valid = art.joint_samples(mstate)
    np.testing.assert_array_equal(joint_valid[:n], mstate.d_t_valid)


def test_pack_puts_the_valid_samples_first_in_order_and_cuts_to_size():
    valid = jnp.array([False, True, False, True, True, False])
    samples = source_data.Samples(obs=jnp.arange(6)[:, None], action=jnp.arange(6),
                                  reward=jnp.arange(6.0))
    packed, packed_valid = source_data.pack(samples, valid, 4)
    np.testing.assert_array_equal(packed.action, [1, 3, 4, 0])
    np.testing.assert_array_equal(packed_valid, [True, True, True, False])
    np.testing.assert_array_equal(packed.obs[:, 0], packed.action)
    cut, cut_valid = source_data.pack(samples, valid, 2)  # more valid than slots
    np.testing.assert_array_equal(cut.action, [1, 3])
    assert bool(cut_valid.all())


def test_the_authors_d_t_options_are_validated():
    base = _authors_d_t_config()
    for change, message in (({"near_misses": 1.5}, "reward_model.near_misses"),
                            ({"random_steps": -1}, "reward_model.random_steps"),
                            ({"random_steps": 0}, "random_steps > 0"),
                            ({"teacher_samples": "some"}, "reward_model.teacher_samples")):
        with pytest.raises(C.ConfigError, match=message):
            C.validate(replace(base, reward_model=replace(base.reward_model, **change)))
