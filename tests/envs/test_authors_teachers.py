"""The authors' shipped policies behave in our envs as they did in theirs.

A policy only performs as trained if it sees the same observation codes, mask and dynamics
it was trained on, so these are end-to-end checks of the encoding against SPEC.md's
measured references (USAR source teacher on the target task: return 0.95-0.97, victim 90%,
rubble 30%; random 0.17; navigation target teacher: 100% success, return 0.86).
"""

import jax
import numpy as np
import pytest

import envs
from artjax.paper import authors_teachers
from artjax.run.evaluate import evaluate_policy, summarise

pytestmark = pytest.mark.slow

if not authors_teachers.default_dir().is_dir():
    pytest.skip(f"the authors' teachers are not in {authors_teachers.default_dir()}",
                allow_module_level=True)


def _evaluate(env_name, policy_name, task, n):
    env = envs.make(env_name)
    policy = authors_teachers.make_sampler(policy_name)
    stats = evaluate_policy(env, env.task(task), policy, jax.random.key(0), n)
    return summarise(stats)


def test_usar_source_teacher_rescues_in_our_usar():
    n = 64
    s = _evaluate("usar", "14room_ignore_rubble", "target", n)
    # References: 0.95-0.97 return, 90% victims, 30% rubble; random legal play 0.17. Each
    # within 4 standard errors of its reference at 64 episodes: the return's as measured
    # (per-episode sd about 0.3, so about 0.04; required below 0.05 for the band to mean
    # something), the fractions' binomial: sqrt(0.9 x 0.1 / 64) = 0.0375 for victims,
    # sqrt(0.3 x 0.7 / 64) = 0.057 for rubble.
    se = s["episode_return_se"]
    assert 0 < se < 0.05, s
    assert 0.95 - 4 * se < s["episode_return"] < 0.97 + 4 * se, s
    assert abs(s["victim_found"] - 0.9) < 4 * np.sqrt(0.9 * 0.1 / n), s
    assert abs(s["rubble_removed"] - 0.3) < 4 * np.sqrt(0.3 * 0.7 / n), s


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
