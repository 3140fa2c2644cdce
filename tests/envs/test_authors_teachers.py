"""The authors' shipped policies behave in our envs as they did in theirs.

A policy only performs as trained if it sees the same observation codes, mask and dynamics
it was trained on, so these are end-to-end checks of the encoding against SPEC.md's
measured references (USAR source teacher on the target task: return 0.95-0.97, victim 90%,
rubble 30%; random 0.17; navigation target teacher: 100% success, return 0.86).
"""

import jax
import pytest

import envs
from artjax.paper import authors_teachers
from artjax.run.evaluate import evaluate_policy, summarise

pytestmark = pytest.mark.slow

if not authors_teachers.default_dir().is_dir():
    pytest.skip("shared/data/authors-teachers not found next to the checkout",
                allow_module_level=True)


def _evaluate(env_name, policy_name, task, n):
    env = envs.make(env_name)
    policy = authors_teachers.make_sampler(policy_name)
    stats = evaluate_policy(env, env.task(task), policy, jax.random.key(0), n)
    return summarise(stats)


def test_usar_source_teacher_rescues_in_our_usar():
    s = _evaluate("usar", "14room_ignore_rubble", "target", 64)
    # References: 0.95-0.97 return, 90% victims, 30% rubble; random legal play 0.17.
    assert s["episode_return"] > 0.75, s
    assert s["victim_found"] > 0.75, s
    assert s["rubble_removed"] < 0.6, s


def test_navigation_teachers_go_to_their_corner():
    s = _evaluate("navigation", "bidirection_br", "target", 64)
    assert s["goal_reached"] > 0.95 and s["episode_return"] > 0.75, s
    assert s["episode_length"] < 25, s
    # The top-left teacher in the student's bottom-right task: the paper's 0.14.
    s = _evaluate("navigation", "bidirection_tl", "target", 64)
    assert s["episode_return"] < 0.5, s
    s = _evaluate("navigation", "bidirection_tl", "source", 64)
    assert s["goal_reached"] > 0.95, s


def test_missing_policy_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="ARTJAX_AUTHORS_TEACHERS"):
        authors_teachers.load("nope", tmp_path)
