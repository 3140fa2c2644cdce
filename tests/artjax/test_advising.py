"""The advice schedule p(t) and the per-step mix of teacher and student actions."""

import math
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from artjax import advising, presets
from artjax import config as C


def test_schedule_gives_the_formula_values_usar():
    cfg = presets.preset("usar").advice  # BI 100k, initial 0, IFTP 1.0, ADR 0.9999985, stop 1.2M
    t = jnp.array([0, 50_000, 99_999, 100_000, 200_000, 1_199_999, 1_200_000, 3_000_000])
    p = np.asarray(advising.advice_prob(cfg, t))
    want = [0.0, 0.0, 0.0, 1.0, 0.9999985**100_000, 0.9999985**1_099_999, 0.0, 0.0]
    np.testing.assert_allclose(p, want, rtol=2e-6, atol=1e-7)
    assert abs(p[4] - math.exp(-0.15)) < 1e-4  # 0.86: the decay is not lost to float32


def test_schedule_linear_decay_and_initial_rate():
    cfg = replace(presets.preset("usar10").advice, initial_rate=0.3, burn_in=10_000)
    t = jnp.array([0, 9_999, 10_000, 410_000, 1_010_000, 999_999, 1_000_000])
    p = np.asarray(advising.advice_prob(cfg, t))
    # before BI the initial rate; then 0.5 - 5e-7 (t - BI), floored at 0; 0 from the cut-off
    np.testing.assert_allclose(p, [0.3, 0.3, 0.5, 0.3, 0.0, 0.0050005, 0.0], atol=1e-6)


def _logits(key, n, a=7):
    return jax.random.normal(key, (n, a))


def test_iftp_one_without_decay_executes_only_teacher_actions():
    n = 512
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    student_logits = _logits(k1, n)
    student_action = jax.random.categorical(k2, student_logits)
    teacher_action = jax.random.randint(k3, (n,), 0, 7)
    teacher_logits = jnp.where(jax.nn.one_hot(teacher_action, 7) > 0, 0.0, -1e9)
    cfg = C.AdviceConfig(iftp=1.0, adr=1.0, cutoff=10**9)
    p = advising.advice_prob(cfg, jnp.int32(123_456))
    assert float(p) == 1.0
    adv = advising.mix_actions(jax.random.PRNGKey(1), p, student_logits, student_action,
                               teacher_logits, cfg)
    assert bool(adv.advised.all())
    np.testing.assert_array_equal(adv.action, teacher_action)


def test_no_advice_at_p_zero_keeps_the_student_sample():
    n = 256
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    logits = _logits(k1, n)
    action = jax.random.categorical(k2, logits)
    adv = advising.mix_actions(jax.random.PRNGKey(4), jnp.float32(0.0), logits, action,
                               _logits(k2, n), C.AdviceConfig())
    assert not bool(adv.advised.any())
    np.testing.assert_array_equal(adv.action, action)
    np.testing.assert_allclose(
        adv.log_prob, jax.nn.log_softmax(logits)[jnp.arange(n), action], rtol=1e-6
    )


@pytest.mark.parametrize("mode", ["student", "sampled", "mixture"])
def test_log_prob_options(mode):
    n = 1000
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(5), 3)
    s_logits, t_logits = _logits(k1, n), _logits(k2, n)
    s_action = jax.random.categorical(k3, s_logits)
    p = jnp.float32(0.4)
    adv = advising.mix_actions(jax.random.PRNGKey(6), p, s_logits, s_action, t_logits,
                               C.AdviceConfig(log_prob=mode))
    ls, lt = jax.nn.log_softmax(s_logits), jax.nn.log_softmax(t_logits)
    rows = jnp.arange(n)
    if mode == "student":
        want = ls[rows, adv.action]
    elif mode == "sampled":
        want = ls[rows, s_action]
    else:
        want = jnp.log(0.6 * jnp.exp(ls[rows, adv.action]) + 0.4 * jnp.exp(lt[rows, adv.action]))
    np.testing.assert_allclose(adv.log_prob, want, rtol=1e-5, atol=1e-6)
    # A coin per env with p = 0.4: within 4 standard errors, 4 sqrt(0.4 x 0.6 / 1000) = 0.062.
    assert float(adv.advised.mean()) == pytest.approx(0.4, abs=4 * np.sqrt(0.4 * 0.6 / n))


def test_batch_coin_is_shared_by_all_envs():
    n = 64
    logits = _logits(jax.random.PRNGKey(7), n)
    action = jnp.zeros((n,), jnp.int32)
    cfg = C.AdviceConfig(coin="batch")
    seen = set()
    for i in range(20):
        adv = advising.mix_actions(jax.random.PRNGKey(i), jnp.float32(0.5), logits, action,
                                   logits, cfg)
        assert bool(adv.advised.all()) or not bool(adv.advised.any())
        seen.add(bool(adv.advised[0]))
    assert seen == {True, False}


@pytest.mark.parametrize(
    "field,value,needle",
    [("decay", "exp", "advice.decay"), ("coin", "worker", "advice.coin"),
     ("log_prob", "x", "advice.log_prob"), ("iftp", 1.5, "advice.iftp"),
     ("adr", 0.0, "advice.adr"), ("ads", -1.0, "advice.ads"), ("cutoff", -1, "advice.cutoff")],
)
def test_bad_advice_config_names_the_field(field, value, needle):
    cfg = replace(presets.preset("navigation"), advice=replace(C.AdviceConfig(), **{field: value}))
    with pytest.raises(C.ConfigError, match=needle):
        C.validate(cfg)
