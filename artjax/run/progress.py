"""One progress line for a job of many runs (`artjax reproduce`): which part and run is
training, how many runs are done, and the job's ETA.

The job is planned before it starts: every run it will train, with its env and its size
in member steps (seeds x tasks x env steps). Each run's progress bar (`runner.Progress`)
reports here; the ETA sums each unfinished run's remaining member steps over the speed last
measured on that env (envs differ by orders of magnitude: Skiing's emulators against
Pacman), or over the mean speed for an env not measured yet. It is rough, and says so: a
teacher's adaptation runs slower than its student's steps, and teachers trained on the way
are not in the plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class PlannedRun:
    label: str  # e.g. "fig5 usar/iaa"
    env: str
    member_steps: int
    done_steps: int = 0


@dataclass
class Job:
    runs: dict[str, PlannedRun] = field(default_factory=dict)  # resolved run dir -> run
    rates: dict[str, float] = field(default_factory=dict)  # env -> member steps/s

    def add(self, run_dir, label: str, env: str, member_steps: int, finished: bool) -> None:
        key = str(Path(run_dir).resolve())
        if key not in self.runs:  # a run shared by two parts is trained once
            self.runs[key] = PlannedRun(label, env, member_steps,
                                        member_steps if finished else 0)

    def update(self, run_dir, done_member_steps: int, member_rate: float) -> str:
        """Record a run's progress; the job's status line (empty for a run not planned)."""
        run = self.runs.get(str(Path(run_dir).resolve()))
        if run is None:
            return ""
        run.done_steps = min(done_member_steps, run.member_steps)
        if member_rate > 0:
            self.rates[run.env] = member_rate
        finished = sum(r.done_steps >= r.member_steps for r in self.runs.values())
        return f"| {run.label}, {finished}/{len(self.runs)} runs done, job ETA {self.eta()}"

    def eta(self) -> str:
        if not self.rates:
            return "?"
        mean = sum(self.rates.values()) / len(self.rates)
        seconds = sum((r.member_steps - r.done_steps) / self.rates.get(r.env, mean)
                      for r in self.runs.values())
        return format_seconds(seconds)


def format_seconds(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    if seconds < 90:
        return f"~{seconds:.0f} s"
    if seconds < 5400:
        return f"~{seconds / 60:.0f} min"
    return f"~{seconds / 3600:.1f} h"


_current: Job | None = None


def start(job: Job | None) -> None:
    """Make `job` the one run progress bars report to (None: none)."""
    global _current
    _current = job


def current() -> Job | None:
    return _current
