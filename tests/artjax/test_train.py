"""The jitted-function API: determinism, tracing once, vmaps over seeds and tasks, learning."""

import subprocess
import sys
from dataclasses import replace

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from artjax import config as C
from artjax import presets
from artjax.train import METRIC_NAMES, make_train
from tests.artjax.helpers import child_env, tiny_config


def test_train_is_a_pure_function_of_the_key():
    env = envs.make("navigation")
    train = make_train(env, tiny_config())
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1)])
    run = jax.jit(jax.vmap(train))
    s1, m1 = run(keys)
    s2, m2 = run(keys)
    for k in METRIC_NAMES:
        np.testing.assert_array_equal(m1[k], m2[k])  # bit-identical, NaNs included
    assert m1["env_steps"].shape == (2, train.total_updates)
    np.testing.assert_array_equal(m1["env_steps"][0], 128 * np.arange(1, 9))
    chex.assert_trees_all_equal(s1.params, s2.params)
    # Different seeds differ.
    assert not np.array_equal(m1["total_loss"][0], m1["total_loss"][1])


@pytest.mark.timeout(300)
def test_xla_defaults_users_get_are_deterministic_too():
    """The suite compiles with cheaper XLA:CPU flags (tests/conftest.py, for speed); the
    determinism test above once more in a fresh process with XLA's own defaults, what
    users run."""
    env = {**child_env(), "ARTJAX_TEST_XLA_DEFAULTS": "1"}  # conftest drops the test flags
    test = f"{__file__}::test_train_is_a_pure_function_of_the_key"
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", test],
                         env=env, capture_output=True, text=True, timeout=280)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "1 passed" in res.stdout


def test_run_chunk_traces_once():
    env = envs.make("navigation")
    trainer = make_train(env, tiny_config())

    @jax.jit
    @chex.assert_max_traces(n=1)
    def chunk(state):
        return trainer.run_chunk(state)

    state = trainer.init(jax.random.PRNGKey(0))
    for _ in range(3):
        state, metrics = chunk(state)
    assert int(state.update) == 6


def test_vmap_over_task_params_is_a_reward_sweep():
    env = envs.make("navigation")
    train = make_train(env, tiny_config())
    params = jax.tree.map(lambda a, b: jnp.stack([a, b]), env.task("source"), env.task("target"))
    keys = jnp.stack([jax.random.PRNGKey(0)] * 2)
    state, metrics = jax.jit(jax.vmap(train))(keys, params)
    np.testing.assert_array_equal(state.env_state.goal_pos[0, 0], [1, 1])
    np.testing.assert_array_equal(state.env_state.goal_pos[1, 0], [10, 10])


@pytest.fixture(scope="module")
def navigation_run():
    """PPO with the navigation preset, 2 seeds x 150k steps (about a minute on 2 cores)."""
    env = envs.make("navigation")
    cfg = replace(presets.preset("navigation"), seeds=2, total_steps=150_000, chunk_updates=10)
    train = make_train(env, C.validate(cfg))
    _, metrics = jax.jit(jax.vmap(train))(jnp.stack([jax.random.PRNGKey(s) for s in (0, 1)]))
    return np.nanmean(np.asarray(metrics["return_mean"])[:, -20:], axis=1)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ppo_learns_navigation(navigation_run):
    """Mean return >= 0.8 on the target task (random legal play about 0.17; optimal play
    about 0.90; the authors' target teacher 0.864)."""
    assert (navigation_run >= 0.8).all(), navigation_run
