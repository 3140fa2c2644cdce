"""Action advising: the advice probability schedule p(t) and the per-step mix of actions.

With probability p(t) the student executes the teacher's action (sampled from the teacher's
policy, as the authors' RLlib policies sampled with `explore=True`). What PPO then stores as
the behaviour log-probability is a choice (SPEC.md "ART (Algorithm 1)" step 5): the
student's own log-probability of the executed action, the log-probability of the action the
student had sampled (the authors' bias, kept to reproduce them), the exact log-probability
of the mixture behaviour (1 - p) pi_S + p pi_T (the default), or the teacher's
log-probability on advised steps (the ratio pi_S / pi_T: IAA's importance weight). A per-env
`gate` (IAA) closes advice in some states: there the behaviour is the student's alone.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from artjax.config import AdviceConfig


def advice_prob(cfg: AdviceConfig, t: jax.Array) -> jax.Array:
    """p(t) at student env step `t` (SPEC.md step 4). float32; `t` may be an array.

    ADR is applied as exp((t - BI) log ADR) with log ADR taken in double precision on the
    host: in float32, 0.9999985 itself is only good to about 4% of its distance from 1."""
    t = jnp.asarray(t, jnp.float32)
    since = jnp.maximum(t - cfg.burn_in, 0.0)
    if cfg.decay == "adr":
        p = cfg.iftp * jnp.exp(since * jnp.float32(math.log(cfg.adr)))
    else:
        p = jnp.maximum(0.0, cfg.iftp - cfg.ads * since)
    p = jnp.where(t < cfg.burn_in, cfg.initial_rate, p)
    return jnp.where(t >= cfg.cutoff, 0.0, p).astype(jnp.float32)


class Advice(NamedTuple):
    action: jax.Array  # executed action (N,)
    log_prob: jax.Array  # behaviour log-probability stored for PPO (N,)
    advised: jax.Array  # bool (N,): the teacher's action was executed


def mix_actions(
    key: jax.Array,
    p: jax.Array,
    student_logits: jax.Array,
    student_action: jax.Array,
    teacher_logits: jax.Array,
    cfg: AdviceConfig,
    gate: jax.Array | None = None,
    log_prob: str | None = None,
) -> Advice:
    """The executed actions of one step for a batch of N envs.

    `student_action` is the student's own sample; the teacher's action is sampled from
    `teacher_logits` (already masked). One coin per env (`coin` "env") or one for the whole
    batch ("batch"). `gate` (bool (N,), optional) allows advice only where True: the
    advice probability is p where open and 0 where closed. `log_prob` overrides
    `cfg.log_prob`."""
    k_coin, k_teacher = jax.random.split(key)
    n = student_action.shape[0]
    log_prob_mode = cfg.log_prob if log_prob is None else log_prob
    if gate is not None:
        p = jnp.where(gate, p, 0.0)
    p = jnp.broadcast_to(p, (n,))
    if cfg.coin == "env":
        advised = jax.random.uniform(k_coin, (n,)) < p
    else:
        advised = jax.random.uniform(k_coin, ()) < p  # one coin, each env its own p
    teacher_action = jax.random.categorical(k_teacher, teacher_logits)
    action = jnp.where(advised, teacher_action, student_action)
    logp_s = jax.nn.log_softmax(student_logits)

    def logp_of(logp, a):
        return jnp.take_along_axis(logp, a[:, None], axis=1)[:, 0]

    if log_prob_mode == "student":
        log_prob = logp_of(logp_s, action)
    elif log_prob_mode == "sampled":
        log_prob = logp_of(logp_s, student_action)
    elif log_prob_mode == "teacher":
        logp_t = jax.nn.log_softmax(teacher_logits)
        log_prob = jnp.where(advised, logp_of(logp_t, action), logp_of(logp_s, action))
    else:
        # log((1 - p) pi_S(a) + p pi_T(a)); with a batch coin the behaviour is the same
        # mixture in expectation.
        logp_t = jax.nn.log_softmax(teacher_logits)
        log_prob = jnp.logaddexp(
            jnp.log1p(-jnp.minimum(p, 1.0 - 1e-7)) + logp_of(logp_s, action),
            jnp.log(jnp.maximum(p, 1e-30)) + logp_of(logp_t, action),
        )
    return Advice(action=action, log_prob=log_prob, advised=advised)
