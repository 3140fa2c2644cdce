"""The teacher store: trained teachers kept as ordinary run directories, keyed by env,
task and config, trained once and loaded by every method that needs them.

A teacher is a one-seed `artjax train` run (config.json, metrics.jsonl, orbax checkpoints)
under `ROOT/<env>-<task>-<hash>/`, where ROOT is `$ARTJAX_TEACHERS` (default `teachers/`)
and the hash covers the config fields its training depends on (`TRAINING_FIELDS`), so a
changed network or budget is a different teacher rather than a silently reused one.
`artjax teacher --env usar --task source` trains (or finishes) one; advising methods find
theirs here, or use `--teacher DIR`.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import replace
from pathlib import Path

import jax

import envs
from artjax import authors_files, presets
from artjax import config as C
from artjax.methods import Teacher
from artjax.nn.authors import authors_policy
from artjax.run import runner
from artjax.run.checkpoints import Checkpoints
from artjax.run.errors import RunError
from artjax.run.runner import RunFiles

TEACHER_SEED = 1000  # teachers' seeds, apart from the students' 0, 1, 2, ...


def store_root() -> Path:
    return Path(os.environ.get("ARTJAX_TEACHERS", "teachers"))


def teacher_config(env: str, task: str, steps: int = 0, root: Path | None = None,
                   seeds: int = 1):
    """The config of the store's teacher for (env, task): the env preset, `seeds` seeds
    trained together, of which the best on the task teaches (`best_seed`)."""
    cfg = presets.preset(env)
    cfg = replace(cfg, task=task, seeds=seeds, seed=TEACHER_SEED, method="no_advice",
                  total_steps=steps or cfg.total_steps, teacher="")
    digest = teacher_hash(cfg)
    out = (root or store_root()) / f"{env}-{task}-{digest}"
    return C.validate(replace(cfg, out=str(out)))


# The fields a teacher's training depends on; the hash ignores the rest (advice, reward
# models, adaptation, paths), so a new student-side option does not orphan stored teachers.
TRAINING_FIELDS = ("env", "task", "seeds", "seed", "total_steps", "chunk_updates", "ppo")


def teacher_hash(cfg) -> str:
    data = {k: v for k, v in C.to_dict(cfg).items() if k in TRAINING_FIELDS}
    return hashlib.sha1(json.dumps(data, sort_keys=True).encode()).hexdigest()[:10]


def is_complete(run_dir: str | Path) -> bool:
    """A finished run: its latest checkpoint is its last chunk (every process's, for a
    multi-process run, whose metric files are merged)."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    if not cfg_path.exists():
        return False
    cfg = C.load(cfg_path)
    count = RunFiles.process_count(run_dir)
    for index in range(count):
        sub = RunFiles(run_dir, (index, count)).checkpoint_sub
        latest = Checkpoints(run_dir, sub=sub).latest()
        if latest is None or latest.name != f"chunk_{cfg.num_chunks:06d}":
            return False
    return count == 1 or (run_dir / "metrics.jsonl").exists()


def ensure_teacher(env: str, task: str, steps: int = 0, root: Path | None = None,
                   log=print, seeds: int = 1) -> Path:
    """The store's teacher for (env, task), trained first if missing (resumed if a
    previous training stopped part-way)."""
    cfg = teacher_config(env, task, steps, root, seeds)
    run_dir = Path(cfg.out)
    if is_complete(run_dir):
        return run_dir
    started = (run_dir / "config.json").exists()
    log(f"teacher {env}/{task}: {'resuming' if started else 'training'} {run_dir} "
        f"({cfg.total_steps:,} steps" + (f", {seeds} seeds, the best kept)" if seeds > 1
                                         else ")"))
    runner.run(cfg, resume=started, local=True)
    return run_dir


def best_seed(run_dir: str | Path) -> int:
    """The member of a finished run with the highest mean return over its last 10% of
    updates (the first such on a tie; 0 for a one-seed run)."""
    rows = [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().split("\n")
            if line.strip()]
    seeds = sorted({r["seed"] for r in rows})
    if len(seeds) <= 1:
        return 0
    last = max(r["update"] for r in rows)
    since = last - max(1, last // 10)
    score = []
    for s in seeds:
        vals = [r["return_mean"] for r in rows if r["seed"] == s and r["update"] > since
                and r.get("return_mean") is not None]
        score.append(sum(vals) / len(vals) if vals else float("-inf"))
    return max(range(len(seeds)), key=lambda i: (score[i], -i))


def load_teacher(run_dir: str | Path) -> Teacher:
    """The policy of a finished run (its best seed, `best_seed`) as a Teacher, or the
    authors' shipped policy `authors:NAME` (its network and weights as shipped,
    fine-tunable)."""
    if str(run_dir).startswith(authors_files.PREFIX):
        return load_authors_teacher(str(run_dir)[len(authors_files.PREFIX):])
    run_dir = Path(run_dir)
    if not is_complete(run_dir):
        raise RunError(
            f"teacher {run_dir} is not a finished run; finish it with "
            f"`artjax train --resume {run_dir}` or train one with `artjax teacher`"
        )
    cfg, trainer, _, state = runner.load_run(run_dir)  # a teacher has no teacher
    member = best_seed(run_dir)
    params = jax.tree.map(lambda x: x[member], state.params)
    return Teacher(network=trainer.network, params=params, task=cfg.task, run_dir=str(run_dir))


def load_authors_teacher(name: str) -> Teacher:
    """The authors' shipped policy `name` as a Teacher trained on its task
    (`authors_files.TEACHER_TASKS`); RunError when its files are missing."""
    try:
        spec = authors_files.spec(name, authors_files.TEACHERS)
    except FileNotFoundError as e:
        raise RunError(str(e)) from None
    env = envs.make(spec["env"])
    network, params, _ = authors_policy(name, len(env.observation_shape))
    return Teacher(network=network, params=params, task=authors_files.TEACHER_TASKS.get(name, ""),
                   run_dir=authors_files.PREFIX + name)


def locate(ref: str, run_dir: str | Path | None = None) -> str:
    """The teacher directory that `ref` (a run's `teacher` or `ideal_teacher` field) names,
    wherever the run and its teacher have moved: `ref` itself (from the current folder),
    then `ref` below the run's folder or any folder above it (a project moved whole), then
    the store's folder of that name (`$ARTJAX_TEACHERS`). `authors:NAME` is returned as it
    is. RunError naming the places looked in and the fix when none holds it."""
    if not ref or ref.startswith(authors_files.PREFIX):
        return ref
    path = Path(ref)
    tried = [path]
    if not path.is_absolute() and run_dir is not None:
        here = Path(run_dir).absolute()
        tried += [parent / path for parent in (here, *here.parents)]
    tried.append(store_root() / path.name)
    for cand in tried:
        if (cand / "config.json").exists():
            return str(cand)
    where = ", ".join(dict.fromkeys(str(c) for c in (tried[0], tried[-1])))
    raise RunError(
        f"teacher {ref!r}" + (f" (named in {Path(run_dir) / 'config.json'})" if run_dir else "")
        + f" is not there (looked in {where} and the run's folders): set ARTJAX_TEACHERS to "
        f"the teacher store that holds {path.name}/, or move that folder back to {ref}"
    )


def resolve(cfg, log=print, train: bool = True) -> Teacher | None:
    """The teacher `cfg.method` needs (None for methods without one): `cfg.teacher` (for
    `ideal`: `cfg.ideal_teacher`) if given, else the store's, trained first if missing
    (unless `train` is False: the processes of a multi-process run must not race to train
    one teacher, so it must exist before they start)."""
    if cfg.method not in C.TEACHER_METHODS:
        return None
    task = C.teacher_task(cfg)
    given = C.teacher_dir_of(cfg)
    if given:
        teacher = load_teacher(locate(given, cfg.out))
        if teacher.task != task:
            flag = "--ideal-teacher" if cfg.method == "ideal" else "--teacher"
            what = ("the ideal teacher must be trained on the student's task" if
                    cfg.method == "ideal" else "the teacher must be trained on teacher_task")
            raise RunError(
                f"{flag} {given}: {what} {task!r}; this one was trained on {teacher.task!r}"
            )
        return teacher
    seeds = cfg.ideal_teacher_seeds if cfg.method == "ideal" else 1
    if not train:
        store = teacher_config(cfg.env, task, cfg.teacher_steps, seeds=seeds)
        if not is_complete(store.out):
            raise RunError(
                f"teacher {cfg.env}/{task} is not in the store ({store.out}) and the "
                "processes of a multi-process run do not train it; train it first with "
                f"`artjax teacher --env {cfg.env} --task {task}"
                + (f" --total-steps {cfg.teacher_steps}`" if cfg.teacher_steps else "`")
                + ", or give --teacher")
        return load_teacher(store.out)
    return load_teacher(ensure_teacher(cfg.env, task, cfg.teacher_steps, log=log, seeds=seeds))
