"""gymnasium adapters: check_env, invalid actions, the vector env's auto-reset."""

import subprocess
import sys

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from tests.artjax.helpers import child_env


@pytest.mark.parametrize("name", ["usar", "navigation"])
def test_check_env(name):
    env = envs.to_gymnasium(envs.make(name), seed=0)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=1)
    assert obs.shape == env.observation_space.shape and obs.dtype == np.uint8
    assert info["action_mask"].shape == (7,)
    frame = envs.to_gymnasium(envs.make(name), render_mode="rgb_array")
    frame.reset(seed=0)
    assert frame.render().ndim == 3


def test_same_seed_same_episode():
    a = envs.to_gymnasium(envs.make("usar"))
    b = envs.to_gymnasium(envs.make("usar"))
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    np.testing.assert_array_equal(oa, ob)
    for _ in range(20):
        ra = a.step(1)
        rb = b.step(1)
        np.testing.assert_array_equal(ra[0], rb[0])
    other = [envs.to_gymnasium(envs.make("usar")).reset(seed=s)[0] for s in (4, 5)]
    assert any(not np.array_equal(oa, o) for o in other)  # other seeds, other episodes


@pytest.mark.parametrize("bad", [7, -1, 2.5, "left"])
def test_invalid_action_is_a_clear_error(bad):
    env = envs.to_gymnasium(envs.make("usar"), seed=0)
    env.reset()
    with pytest.raises(ValueError, match=r"invalid action .*\[0, 7\)"):
        env.step(bad)


def test_step_before_reset():
    with pytest.raises(RuntimeError, match="reset"):
        envs.to_gymnasium(envs.make("usar")).step(0)


def test_vector_env_autoresets_in_the_same_step():
    venv = envs.to_gymnasium_vector(envs.make("navigation"), num_envs=16, seed=0)
    obs, info = venv.reset(seed=0)
    assert obs.shape == (16, 12, 12, 3) and info["action_mask"].shape == (16, 7)
    rng = np.random.default_rng(0)
    ended = reached = 0
    length = np.zeros(16, int)  # each env's steps into its current episode
    for _ in range(250):
        mask = info["action_mask"].astype(bool)
        actions = np.array([rng.choice(np.nonzero(m)[0]) for m in mask])
        obs, rew, term, trunc, info = venv.step(actions)
        length += 1
        done = term | trunc
        ended += done.sum()
        # The episode that ended is reported whole; the next one starts in the same step.
        np.testing.assert_array_equal(info["episode_length"][done], length[done])
        assert (info["episode_length"][~done] == 0).all()
        length[done] = 0
        assert (info["final_obs"][~done] == obs[~done]).all()
        # final_obs is the ending observation (the agent on the goal where it reached it),
        # obs the fresh episode's: they differ wherever an episode ended on the goal.
        for e in np.flatnonzero(term):
            reached += 1
            assert (info["final_obs"][e] != obs[e]).any(), e
    assert ended >= 16 and reached > 0
    with pytest.raises(ValueError, match="invalid actions"):
        venv.step(np.full(16, 9))


def test_envs_and_the_trainer_import_without_gymnasium():
    """The environments are pure JAX: only the adapters need gymnasium (imported on first
    use), so a GPU image without it can still step and train (benchmarks/gpu_check.sh)."""
    code = (
        "import sys; sys.modules['gymnasium'] = None\n"
        "import jax, envs, artjax.train, artjax.cli\n"
        "env = envs.make('usar')\n"
        "obs, state = env.reset(jax.random.PRNGKey(0), env.default_params)\n"
        "env.step(jax.random.PRNGKey(1), state, 0, env.default_params)\n"
        "try:\n"
        "    envs.to_gymnasium\n"
        "except ModuleNotFoundError as e:\n"
        "    print('refused:', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=child_env(), capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "refused: envs.to_gymnasium needs gymnasium" in out.stdout
    assert "pip install 'gymnasium>=1.2'" in out.stdout
    with pytest.raises(AttributeError, match="no attribute 'to_gym'"):
        envs.to_gym  # noqa: B018
