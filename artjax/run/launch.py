"""Starting and opening runs with their teachers: the one place that ties the teacher
store (`teachers`) to the loop over chunks (`runner`), so neither imports the other's
caller."""

from __future__ import annotations

from pathlib import Path

from artjax import config as C
from artjax.run import parallel, runner, teachers


def train(cfg: C.RunConfig, resume: bool = False, log=print, progress: bool = True):
    """Train (or resume) `cfg` with the teacher its method needs, found in `cfg` or the
    store and trained there first if missing (not in a multi-process run: its processes
    must not race to train one teacher). Returns `(state, run_dir)` as `runner.run`."""
    runner.check_start(cfg, resume, parallel.processes())
    teacher = teachers.resolve(cfg, log=log, train=parallel.processes()[1] == 1)
    return runner.run(cfg, teacher, resume=resume, log=log, progress=progress)


def open_run(run_dir: str | Path, host_state: bool = False):
    """`(cfg, trainer, env, state)` of a finished or stopped run, its teacher loaded from
    the directory its config names, found wherever it moved (`teachers.locate`)."""
    return runner.load_run(run_dir, lambda ref: teachers.load_teacher(
        teachers.locate(ref, run_dir)), host_state=host_state)
