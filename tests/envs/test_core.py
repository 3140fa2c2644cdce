"""envs.core.Environment.step: the observe-after-select path equals choosing between the
two encoded observations, for every pure JAX env that defines `observe`."""

import copy

import jax
import numpy as np
import pytest

import envs
from tests.envs.rollouts import random_legal_rollout


def _select_obs(env):
    """A copy of `env` whose `step` takes the select path (the hook hidden from it)."""
    cls = type(f"Select{type(env).__name__}", (type(env),), {"_observes_state": lambda self: False})
    other = copy.copy(env)
    other.__class__ = cls
    return other


@pytest.mark.parametrize("name", ["usar", "usar10", "navigation", "pacman"])
def test_step_observes_the_state_it_returns(name):
    env = envs.make(name)
    assert env._observes_state()
    params = env.default_params
    a = random_legal_rollout(env, params, jax.random.key(0), num_envs=16, num_steps=120)
    b = random_legal_rollout(_select_obs(env), params, jax.random.key(0), num_envs=16,
                             num_steps=120)
    assert a["episode_done"].any()  # resets happened inside the compared steps
    for k in ("next_obs", "final_obs", "reward", "action_mask"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    obs0, st0 = env.reset(jax.random.key(1), params)
    np.testing.assert_array_equal(obs0, env.observe(st0, params))
