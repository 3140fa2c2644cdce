"""envs.core.Environment.step: its two ways to the returned observation (encoding the
returned state, or selecting between the ended step's and the reset's encodings) agree, for
every pure JAX env, whichever of them the env uses by default."""

import copy

import jax
import numpy as np
import pytest

import envs
from tests.envs.rollouts import random_legal_rollout


def _flipped(env):
    """A copy of `env` whose `step` takes the other way to its observation."""
    other = copy.copy(env)
    other.observe_returned_state = not env.observe_returned_state
    return other


@pytest.mark.parametrize("name", ["usar", "usar10", "navigation", "pacman"])
def test_both_ways_to_the_returned_observation_agree(name):
    env = envs.make(name)
    params = env.default_params
    a = random_legal_rollout(env, params, jax.random.key(0), num_envs=16, num_steps=120)
    b = random_legal_rollout(_flipped(env), params, jax.random.key(0), num_envs=16,
                             num_steps=120)
    assert a["episode_done"].any()  # resets happened inside the compared steps
    for k in ("next_obs", "final_obs", "reward", "action_mask"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    obs0, st0 = env.reset(jax.random.key(1), params)
    np.testing.assert_array_equal(obs0, env.observe(st0, params))
