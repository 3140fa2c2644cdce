"""Evaluation rollouts: the early stop changes nothing, parameters as arguments, the
teacher evaluation kept per teacher."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from artjax.paper import compare
from artjax.run import evaluate, teachers
from tests.artjax.helpers import tiny_config

pytestmark = pytest.mark.timeout(300)


def _full_length(env, params, policy, key, num_episodes):
    """The reference: a scan over the whole step limit, as evaluation was written first."""
    steps = int(params.max_steps)
    names = ("episode_return", "episode_length", *env.stat_names)
    k_reset, k_run = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(k_reset, num_episodes), params)
    mask = jax.vmap(env.action_mask, in_axes=(0, None))(state, params)
    done = jnp.zeros((num_episodes,), dtype=bool)
    stats = {k: jnp.zeros((num_episodes,), jnp.float32) for k in names}

    def body(carry, k):
        obs, state, mask, done, stats = carry
        k_act, k_env = jax.random.split(k)
        action = policy(k_act, obs, mask)
        obs, state, _, te, tr, info = jax.vmap(env.transition, in_axes=(0, 0, 0, None))(
            jax.random.split(k_env, num_episodes), state, action, params)
        ends = (te | tr) & ~done
        stats = {n: jnp.where(ends, info[n].astype(jnp.float32), stats[n]) for n in names}
        return (obs, state, info["action_mask"], done | te | tr, stats), None

    (_, _, _, _, stats), _ = jax.jit(lambda c, ks: jax.lax.scan(body, c, ks))(
        (obs, state, mask, done, stats), jax.random.split(k_run, steps))
    return {k: np.asarray(v) for k, v in stats.items()}


def _random_legal(key, obs, mask):
    """Uniform over the legal actions: Pacman's ghosts end episodes at varied steps."""
    return jax.random.categorical(key, jnp.where(mask, 0.0, -jnp.inf))


def test_stopping_when_every_episode_ended_changes_no_statistic():
    env = envs.make("pacman")
    params = env.task("target")
    key = jax.random.key(3)
    got = evaluate.evaluate_policy(env, params, _random_legal, key, 32)
    want = _full_length(env, params, _random_legal, key, 32)
    lengths = got["episode_length"]
    assert lengths.min() < lengths.max()  # the check means something: episodes differ
    for k, v in want.items():
        np.testing.assert_array_equal(got[k], v, err_msg=k)
    assert got["completed"].all()


def test_policy_parameters_as_arguments_give_the_closure_s_result():
    env = envs.make("navigation")
    params = env.task("source")
    weights = jnp.array([0.1, 2.0, 0.3, 0.5])

    def closure(key, obs, mask):
        return jax.random.categorical(key, jnp.broadcast_to(weights, (obs.shape[0], 4)))

    def with_params(w, key, obs, mask):
        return jax.random.categorical(key, jnp.broadcast_to(w, (obs.shape[0], 4)))

    a = evaluate.evaluate_policy(env, params, closure, jax.random.key(1), 16)
    b = evaluate.evaluate_policy(env, params, with_params, jax.random.key(1), 16,
                                 policy_params=weights)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_a_teacher_is_evaluated_once_for_every_figure_that_shares_it(tmp_path, monkeypatch):
    monkeypatch.setenv("ARTJAX_TEACHERS", str(tmp_path / "teachers"))
    cfg = tiny_config(tmp_path / "run", method="non_adaptive", teacher_steps=8 * 16 * 4)
    first, teacher_dir = compare.teacher_return(cfg, "non_adaptive", episodes=8)
    assert teachers.is_complete(teacher_dir)
    calls = []
    real = evaluate.evaluate_policy

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(evaluate, "evaluate_policy", counting)
    again, _ = compare.teacher_return(cfg, "non_adaptive", episodes=8)
    assert again == first and not calls  # read back, not played again
    other, _ = compare.teacher_return(cfg, "non_adaptive", episodes=9)
    assert len(calls) == 1 and np.isfinite(other)  # another number of episodes is played
