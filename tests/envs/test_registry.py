"""envs.make / names / tasks: the public face and its errors."""

import jax
import pytest

import envs


def test_names_and_make():
    assert set(envs.names()) >= {"usar", "usar10", "navigation", "pacman"}
    # MiniGrid's 7; N/S/E/W; Skiing's NOOP/RIGHT/LEFT
    actions = {"usar": 7, "usar10": 7, "navigation": 7, "pacman": 4, "skiing": 3}
    for name in envs.names():
        env = envs.make(name)
        assert env.name == name
        assert env.num_actions == actions[name]
        assert env.default_params is not None
        assert len(env.event_names) >= 1


def test_unknown_env_lists_known_names():
    with pytest.raises(ValueError, match="known envs: usar, usar10, navigation"):
        envs.make("usr")


def test_tasks():
    assert envs.make("usar").task_names() == ("source", "target")
    assert set(envs.make("usar10").task_names()) == {
        "teacher", "rubble_0.5", "rubble_0.25", "rubble_0.125", "rubble_0.0625",
    }
    assert {"source", "target"} <= set(envs.make("navigation").task_names())
    with pytest.raises(ValueError, match="known tasks: source, target"):
        envs.make("usar").task("sauce")


def test_params_are_pytrees_that_stack():
    env = envs.make("usar")
    src, tgt = env.task("source"), env.task("target")
    both = jax.tree.map(lambda a, b: jax.numpy.stack([a, b]), src, tgt)
    assert both.reward_weights.shape == (2, 2)
    assert float(env.task("target").reward_weights[0]) == 0.5
    assert float(env.task("source").reward_weights[0]) == 0.0


def test_constructor_arguments_are_checked():
    with pytest.raises(ValueError, match="num_rubble"):
        envs.make("usar", num_rubble=17)
    with pytest.raises(ValueError, match="four of 'w', 'o', 'f'"):
        envs.make("usar", rooms=(("wwxw",),))
