"""Teaching methods behind one small interface, so the run loop has no `if method == ...`.

Each method has the hooks the student's update calls (the defaults, `NoAdvice`'s, do
nothing):

- `init(key, env_params) -> method_state`: per-seed state (a pytree; `{}` when stateless).
- `init_student(params) -> params`: the student's initial parameters (finetune: the teacher's).
- `teacher_logits(method_state, obs, mask)`: the advising policy's masked logits (only
  called by methods with `advises`); `advice_gate(method_state, obs)`: None, or a bool per
  env where advice may be given (IAA); `log_prob` (None: `advice.log_prob`) overrides the
  behaviour log-probability PPO stores for advised steps.
- `student_reward_fn(method_state)`: None, or the rollout's reward transform for the
  student (distillation reward); `extra_loss(method_state, env_steps)`: None, or a term
  added to the student's PPO loss (kickstarting).
- `record(method_state, traj, last_obs)`: use the student's batch: keep its (s, a, r) (D_S,
  ART) or fit on it (IAA's V_tgt), on the updates `record_window` names ("adaptation": up to
  the last adaptation; "advice": while advising).
- `adapt(method_state, key, env_params) -> (method_state, metrics)`: the teacher's
  adaptation (only called on the updates of the static adaptation schedule).

The interface is `base.Method`; ART and `art_joint` (appendix D) are in `art.py`, the
transfer baselines (finetune, kickstarting, distill_reward, iaa) in `baselines.py`.

`no_advice` (alias `random`): a randomly initialised student, no teacher. `non_adaptive`:
decaying advice from the source-task teacher. `ideal`: the same from a teacher trained on the
student's own task. `art`: the source teacher fits the reward model M on its own data D_T at
init (paper eq. 2), and in the adaptation window fits the error model E on D_S (eq. 3) and
runs PPO in the real environment dynamics with the reward M + E (eq. 4), then advises from the
adapted policy (Algorithm 1).
"""

from __future__ import annotations

from artjax.config import RunConfig
from artjax.methods.art import ADAPT_METRICS, ART, DIAGNOSTICS, M_METRICS, ARTJoint, ARTState
from artjax.methods.base import FixedTeacher, Method, NoAdvice, Teacher
from artjax.methods.baselines import BASELINES

__all__ = ["ADAPT_METRICS", "ART", "ARTJoint", "ARTState", "BASELINES", "DIAGNOSTICS",
           "FixedTeacher",
           "M_METRICS", "Method", "NoAdvice", "Teacher", "make_method"]


def make_method(env, config: RunConfig, teacher: Teacher | None, source_params=None):
    """The method of `config.method`; advising methods need their `teacher`."""
    name = config.method
    if name in ("no_advice", "random"):
        m = NoAdvice()
        m.name = name
        return m
    if teacher is None:
        raise ValueError(f"method {name!r} needs a teacher (see artjax.run.teachers)")
    if name in ("non_adaptive", "ideal"):
        return FixedTeacher(name, teacher)
    if name == "art":
        return ART(env, config, teacher, source_params)
    if name == "art_joint":
        return ARTJoint(env, config, teacher, source_params)
    if name in BASELINES:
        return BASELINES[name](env, config, teacher)
    raise ValueError(f"unknown method {name!r}")
