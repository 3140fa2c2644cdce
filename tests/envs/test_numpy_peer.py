"""The NumPy benchmark peer and the JAX USAR agree step for step from the same state."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import envs

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from benchmarks.peers.usar_numpy import NumpyUSAR  # noqa: E402

ENV = envs.make("usar")
STEP = jax.jit(ENV.transition)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**20), actions=st.lists(st.integers(0, 6), min_size=1, max_size=60))
def test_peer_matches_jax_env(seed, actions):
    peer = NumpyUSAR()
    obs, info = peer.reset(seed=seed)
    state = envs.usar.USARState(
        agent_pos=jnp.asarray(peer.agent_pos, jnp.int32), agent_dir=jnp.int32(peer.agent_dir),
        rubble_pos=jnp.asarray(peer.rubble_pos, jnp.int32),
        rubble_present=jnp.asarray(peer.rubble_present),
        victim_pos=jnp.asarray(peer.victim_pos, jnp.int32), time=jnp.int32(0),
        episode_return=jnp.float32(0),
    )
    np.testing.assert_array_equal(ENV.observe(state), obs)
    np.testing.assert_array_equal(ENV.action_mask(state), info["action_mask"].astype(bool))
    key = jax.random.key(0)
    for a in actions:
        obs, r, te, tr, info = peer.step(a)
        jobs, state, jr, jte, jtr, jinfo = STEP(key, state, jnp.int32(a), ENV.default_params)
        np.testing.assert_array_equal(np.asarray(jobs), obs)
        np.testing.assert_allclose(float(jr), r, rtol=1e-6)
        assert bool(jte) == te and bool(jtr) == tr
        np.testing.assert_array_equal(np.asarray(jinfo["action_mask"]), info["action_mask"] == 1)
        if te or tr:
            break
