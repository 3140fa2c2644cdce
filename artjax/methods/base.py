"""The method interface (`Method`) and the pieces every method shares: the loaded
`Teacher`, `NoAdvice` (every hook a no-op) and `FixedTeacher` (advice from a fixed policy)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from artjax.config import RunConfig
from artjax.nn.networks import ActorCritic


class Method(Protocol):
    """What the student's update calls; `NoAdvice` implements every hook as a no-op.

    Flags: `advises` (calls `teacher_logits`), `adapts` (calls `adapt` on the adaptation
    schedule), `records` (calls `record` on the updates `record_window` names), `log_prob`
    (None: `advice.log_prob`), `metric_names` (the extra metrics `adapt` returns)."""

    name: str
    advises: bool
    adapts: bool
    records: bool
    record_window: str
    log_prob: str | None
    metric_names: tuple[str, ...]

    def init(self, key, env_params) -> Any: ...
    def init_student(self, params) -> Any: ...
    def teacher_logits(self, mstate, obs, mask): ...
    def advice_gate(self, mstate, obs): ...
    def student_reward_fn(self, mstate): ...
    def extra_loss(self, mstate, env_steps): ...
    def empty_extra_metrics(self) -> dict: ...
    def teaching_steps(self, config: RunConfig) -> int: ...
    def record(self, mstate, traj, last_obs): ...
    def adapt(self, mstate, key, env_params) -> tuple[Any, dict]: ...
    def empty_adapt_metrics(self) -> dict: ...
    def state_metrics(self, mstate) -> dict: ...


@dataclass(frozen=True)
class Teacher:
    """A trained policy loaded on the host: its network, one seed's params, its task."""

    network: ActorCritic
    params: Any
    task: str
    run_dir: str = ""


class NoAdvice:
    name = "no_advice"
    advises = False
    adapts = False
    records = False
    record_window = "adaptation"
    log_prob: str | None = None
    metric_names: tuple[str, ...] = ()

    def init(self, key, env_params):
        return {}

    def init_student(self, params):
        return params

    def teacher_logits(self, mstate, obs, mask):  # pragma: no cover - never called
        raise NotImplementedError

    def advice_gate(self, mstate, obs):
        return None

    def student_reward_fn(self, mstate):
        return None

    def extra_loss(self, mstate, env_steps):
        return None

    def empty_extra_metrics(self):
        """The extra loss's metrics on updates without it (e.g. after kickstarting ends)."""
        return {}

    def teaching_steps(self, config: RunConfig) -> int:
        """Student steps during which the teacher acts on the updates (advice, an extra
        loss): the updates starting before this many steps get the `advise` flag."""
        return config.advice.cutoff if self.advises else 0

    def record(self, mstate, traj, last_obs):
        return mstate

    def adapt(self, mstate, key, env_params):
        return mstate, {}

    def empty_adapt_metrics(self):
        return {}

    def state_metrics(self, mstate):
        """Metrics read off the state on every update (e.g. the teacher's env steps)."""
        return {}


class FixedTeacher(NoAdvice):
    """Decaying advice from a fixed teacher (`non_adaptive`: the source teacher; `ideal`: a
    teacher trained on the student's task). The teacher's params are a constant of the
    compiled program, shared by the seeds."""

    advises = True

    def __init__(self, name: str, teacher: Teacher):
        self.name = name
        self.teacher = teacher

    def teacher_logits(self, mstate, obs, mask):
        logits, _ = self.teacher.network.apply(self.teacher.params, obs, mask)
        return logits
