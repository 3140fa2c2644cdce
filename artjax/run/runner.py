"""The host loop over jitted chunks: progress, metric files, checkpoints and resume.

A run directory holds `config.json`, `metrics.jsonl` (one row per seed per update) and
`checkpoints/` (orbax, the whole vmapped train state: params, optimiser, RNG keys, env
states, counters), each complete once its checksum manifest is written
(`artjax.run.checkpoints`), so a crash mid-save keeps the previous good checkpoint.
Resuming restores the newest complete checkpoint and drops the metric rows past it (and a
last line cut short), saying so, so a resumed run ends with the same parameters and
metrics as one that was never stopped (the chunks are the same pure function of the
state); rows the checkpoint covers are never dropped (`_repair_metrics`). A run stopped
before its first checkpoint resumes by starting afresh. SIGINT and SIGTERM stop at the
end of a chunk with a checkpoint (`Stopped`).

An env with host state (Skiing's emulators, `artjax.run.host_state`) adds one file per
checkpoint, `checkpoints/chunk_NNNNNN.host.npz`: the emulators behind every env state in
the train state (the student's and any a method keeps, e.g. ART's teacher envs), captured
right after each chunk and written (temporary file, rename) before the checkpoint's
manifest, which covers it, so no complete checkpoint lacks its emulators. Resuming loads
them into fresh emulators, and the run continues exactly as if it had never stopped.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs
from artjax import config as C
from artjax.methods import Teacher
from artjax.run import host_state as host_lib
from artjax.run import loggers, parallel
from artjax.run.checkpoints import Checkpoints
from artjax.run.errors import RunError
from artjax.run.progress import current as current_job
from artjax.train import make_train


class NonFiniteLoss(RunError):
    pass


def seed_keys(cfg: C.RunConfig, layout: tuple[int, int] = (0, 1)) -> jax.Array:
    """One raw PRNG key per member (`cfg.members`) that process `layout = (index, count)`
    trains: seed `cfg.seed + i` for i in range(cfg.seeds), once per task of a sweep (a
    sweep member's key is that of the same seed trained alone, so it ends with that run's
    result), then the padding members that make each process's share a multiple of
    `cfg.devices` (computed, never reported; `artjax.run.parallel`)."""
    seeds = [s for _, s in cfg.members]
    start, size = parallel.member_slice(len(seeds), cfg.devices, layout)
    total = size * layout[1]
    seeds += [cfg.seed + cfg.seeds + i for i in range(total - len(seeds))]
    return jnp.stack([jax.random.PRNGKey(s) for s in seeds[start:start + size]])


def member_params(env, cfg: C.RunConfig, layout: tuple[int, int] = (0, 1)):
    """A sweep's env params stacked per member (padded and sliced as `seed_keys`), or None
    for a run of one task (its params are then shared by the members: `over_members`)."""
    if not cfg.sweep_tasks:
        return None
    start, size = parallel.member_slice(len(cfg.members), cfg.devices, layout)
    params = [env.task(t) for t, _ in cfg.members]
    stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *params)
    padded = parallel.pad(stacked, size * layout[1])
    return jax.tree.map(lambda x: x[start:start + size], padded)


def member_loop(cfg: C.RunConfig, env) -> str:
    """`cfg.member_loop` with "auto" resolved (see RunConfig): "vmap" or "map"."""
    if cfg.member_loop == "map" and hasattr(env, "host_state"):
        raise RunError(f"member_loop: {cfg.env} steps host emulators in one batched callback "
                       "per step; use vmap (or auto)")
    return "vmap" if cfg.member_loop == "auto" else cfg.member_loop


@dataclass(frozen=True)
class MemberProgram:
    """A jitted function of the members' keys or states with the task params bound as
    its second argument: call it with the first, or `lower` it (e.g. to read its HLO)."""

    jitted: Any
    params: Any

    def __call__(self, x):
        return self.jitted(x, self.params)

    def lower(self, x):
        return self.jitted.lower(x, self.params)


def over_members(fn, env_params, sweep_params, devices: int, loop: str = "vmap"):
    """`fn(x, env_params)` (x: one member's key or state) over the members, vmapped or
    mapped (`loop`), jitted over the devices. The params are an argument of the compiled
    program, not a constant of it: for a sweep each member's own (`sweep_params`,
    stacked), for a run of one task `env_params`, shared by every member. So runs that
    differ only in their task (a source and a target teacher, the tasks of a sweep run
    one by one) lower to one program, which the persistent compilation cache then
    compiles once."""
    if loop not in ("vmap", "map"):
        raise ValueError(f"member loop {loop!r}: use vmap or map")
    if sweep_params is not None:
        over = jax.vmap(fn) if loop == "vmap" else (
            lambda x, p: jax.lax.map(lambda a: fn(*a), (x, p)))
        return MemberProgram(parallel.jit_over_seeds(over, devices), sweep_params)
    over = jax.vmap(fn, in_axes=(0, None)) if loop == "vmap" else (
        lambda x, p: jax.lax.map(lambda a: fn(a, p), x))
    shared = (jax.device_put(env_params, parallel.replicated_sharding(devices))
              if devices > 1 else env_params)
    return MemberProgram(parallel.jit_over_seeds(over, devices, split=(True, False)), shared)


class Progress:
    """One updating line: env steps, steps/s, mean return, ETA."""

    def __init__(self, total_steps: int, stream=None, run_dir: Path | None = None,
                 members: int = 1):
        self.total = total_steps
        self.run_dir = run_dir  # reported to a job's progress (`artjax.run.progress`), if any
        self.members = members
        self.stream = sys.stderr if stream is None else stream  # the current one, not import's
        self.t0 = time.perf_counter()
        self.tty = self.stream.isatty()

    def show(self, steps: int, done_at_start: int, ret: float | None, final: bool = False):
        elapsed = time.perf_counter() - self.t0
        rate = (steps - done_at_start) / elapsed if elapsed > 0 else 0.0
        eta = (self.total - steps) / rate if rate > 0 else float("inf")
        pct = 100 * steps / max(self.total, 1)
        ret_s = "n/a" if ret is None or math.isnan(ret) else f"{ret:.3f}"
        eta_s = f"{eta:.0f}s" if math.isfinite(eta) else "?"
        line = (f"[{pct:5.1f}%] {steps:,}/{self.total:,} steps/seed  {rate:,.0f} steps/s/seed  "
                f"return {ret_s}  ETA {eta_s}")
        job = current_job()
        if job is not None and self.run_dir is not None:
            status = job.update(self.run_dir, steps * self.members, rate * self.members)
            line += f"  {status}" if status else ""
        end = "\n" if (final or not self.tty) else "\r"
        print(line, end=end, file=self.stream, flush=True)


def _labels(cfg: C.RunConfig, layout: tuple[int, int] = (0, 1)) -> list[dict]:
    """The identity in the metric rows of each real member that process `layout` trains:
    `{"seed": s}`, in a sweep also `{"task": t}`."""
    start, size = parallel.member_slice(len(cfg.members), cfg.devices, layout)
    mine = cfg.members[start:start + size]
    if not cfg.sweep_tasks:
        return [{"seed": s} for _, s in mine]
    return [{"seed": s, "task": t} for t, s in mine]


class RunFiles:
    """Where process `index` of `count` keeps its part of a run: one process uses
    `metrics.jsonl`, `timing.json` and `checkpoints/`; with several, process P writes
    `metrics.process-P.jsonl`, `timing.process-P.json` and `checkpoints/process-P/`, and
    process 0 merges the metric files into `metrics.jsonl` when all have finished
    (`processes.json` records the count)."""

    def __init__(self, run_dir: Path, layout: tuple[int, int] = (0, 1)):
        self.run_dir = Path(run_dir)
        self.index, self.count = layout
        tag = f".process-{self.index}" if self.count > 1 else ""
        self.metrics = self.run_dir / f"metrics{tag}.jsonl"
        self.timing = self.run_dir / f"timing{tag}.json"
        self.checkpoint_sub = f"process-{self.index}" if self.count > 1 else ""

    @staticmethod
    def process_count(run_dir: Path) -> int:
        """The number of processes that trained `run_dir` (1 unless it says otherwise)."""
        path = Path(run_dir) / "processes.json"
        return int(json.loads(path.read_text())["count"]) if path.exists() else 1

    def merge_metrics(self) -> Path:
        """Process 0: the processes' metric files as one `metrics.jsonl`, rows in the
        order a single process writes them (per update, the members in order)."""
        by_update: dict[int, list[str]] = {}
        for p in range(self.count):
            with open(self.run_dir / f"metrics.process-{p}.jsonl") as f:
                for line in f:
                    if line.strip():
                        by_update.setdefault(json.loads(line)["update"], []).append(line)
        out = self.run_dir / "metrics.jsonl"
        tmp = out.with_suffix(".tmp")
        tmp.write_text("".join(line if line.endswith("\n") else line + "\n"
                               for u in sorted(by_update) for line in by_update[u]))
        os.replace(tmp, out)
        return out


def _name(label: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in label.items())


def _rows(metrics: dict, labels: list[dict], first_update: int, names) -> list[dict]:
    """(M, U) metric arrays -> one JSON row per member per update (NaN -> null)."""
    arrays = {k: np.asarray(v) for k, v in metrics.items()}
    num_updates = next(iter(arrays.values())).shape[1]
    rows = []
    for u in range(num_updates):
        for s, label in enumerate(labels):
            row = {**label, "update": first_update + u + 1}
            for k in names:
                v = arrays[k][s, u].item()
                row[k] = None if isinstance(v, float) and not math.isfinite(v) else v
            rows.append(row)
    return rows


def _check_finite(metrics: dict, labels: list[dict], first_update: int) -> None:
    loss = np.asarray(metrics["total_loss"])
    bad = ~np.isfinite(loss)
    if bad.any():
        s, u = map(int, np.argwhere(bad)[0])
        raise NonFiniteLoss(
            f"non-finite loss ({_name(labels[s])}, update {first_update + u + 1}); the run stops "
            "here and keeps its last good checkpoint. Lower ppo.lr or check the reward scale."
        )


class Stopped(KeyboardInterrupt):
    """The run was stopped by SIGINT or SIGTERM; `exit_code` is 128 + the signal's number
    (130, 143), as a shell reports a process a signal ended. `at_once`: a second signal
    stopped it without saving the chunk it was in (its previous checkpoint stands)."""

    def __init__(self, signum: int, at_once: bool = False):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.exit_code, self.at_once = signum, 128 + signum, at_once


class _StopRequests:
    """What the signal handler has seen: the first signal asks to stop at the chunk's end,
    a second to stop at once, deferred while a checkpoint is being written (so a save is
    never cut short, and orbax's threads never see the interrupt)."""

    def __init__(self, log):
        self.log, self.first, self.second, self.saving = log, None, None, False

    def __call__(self) -> bool:
        return self.first is not None

    def handler(self, signum, frame):
        name = signal.Signals(signum).name
        if self.first is None:
            self.first = signum
            self.log(f"\n{name}: stopping when this chunk ends, with a checkpoint ({name} "
                     "again to stop at once, keeping the previous checkpoint)")
            return
        if self.saving:
            self.second = signum
            self.log(f"\n{name} again: stopping as soon as the checkpoint being written is "
                     "complete")
            return
        raise Stopped(self.first, at_once=True)

    @contextlib.contextmanager
    def saving_checkpoint(self):
        self.saving = True
        try:
            yield
        finally:
            self.saving = False

    def stop_if_asked_twice(self) -> None:
        if self.second is not None:
            raise Stopped(self.first, at_once=True)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def _interrupts_between_chunks(log):
    """SIGINT (Ctrl-C) or SIGTERM during a chunk stops the run when that chunk ends (the
    caller then saves and raises `Stopped`); a second one stops at once, after the
    checkpoint being written if one is.

    Why: a KeyboardInterrupt raised inside a host callback (Skiing's emulators; callbacks
    can run on the main thread) reaches the caller as a JaxRuntimeError, which skips the
    checkpoint, and one raised while the main thread waits for a chunk throws that chunk's
    work away (a Skiing chunk is seconds to minutes of emulation). Yields a `_StopRequests`
    (call it: was a stop asked?). Outside the main thread (where signals cannot be
    handled) it changes nothing; a signal that is ignored (a background job's SIGINT)
    stays ignored.
    """
    stop = _StopRequests(log)
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {}
    for sig in STOP_SIGNALS:
        if signal.getsignal(sig) is not signal.SIG_IGN:
            previous[sig] = signal.signal(sig, stop.handler)
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def check_start(cfg: C.RunConfig, resume: bool,
                layout: tuple[int, int] = (0, 1)) -> None:
    """Validate `cfg` and raise RunError if its run directory cannot start (it already
    holds a run) or resume (it holds none); checked before any teacher is trained."""
    C.validate(cfg)
    run_dir = Path(cfg.out)
    if layout[1] > len(cfg.members):
        raise RunError(f"{layout[1]} processes for {len(cfg.members)} members (seeds x "
                       "tasks): give every process at least one, or use fewer processes")
    metrics_path = RunFiles(run_dir, layout).metrics
    if resume:
        if not (run_dir / "config.json").exists():
            raise RunError(f"--resume {run_dir}: no config.json there; is it a run directory?")
    elif metrics_path.exists() and metrics_path.stat().st_size > 0:
        started = ("; it stopped before its first checkpoint, and --resume starts it afresh"
                   if not Checkpoints(run_dir, sub=RunFiles(run_dir, layout).checkpoint_sub)
                   .chunks() else "")
        raise RunError(
            f"{run_dir} already holds a run (metrics.jsonl); resume it with --resume {run_dir} "
            f"or choose another --out{started}"
        )


def run(cfg: C.RunConfig, teacher: Teacher | None = None, resume: bool = False,
        log=print, progress: bool = True, local: bool = False):
    """Train `cfg` (validated first) in its run directory with `teacher` (resolved by the
    caller: `artjax.run.launch.train` finds or trains it); resume if asked.

    In a multi-process run (`artjax.run.parallel.init_distributed`) every process calls this
    with the same `cfg` and trains its slice of the members (`RunFiles`); the state returned
    is that slice's. `local=True` trains all members here whatever the processes (a teacher
    trained on the way). Returns `(state, run_dir)`. Raises RunError for bad run
    directories and checkpoints.
    """

    layout = (0, 1) if local else parallel.processes()
    check_start(cfg, resume, layout)
    run_dir = Path(cfg.out)
    files = RunFiles(run_dir, layout)
    cfg_path = run_dir / "config.json"
    metrics_path = files.metrics
    if (teacher is None) != (cfg.method not in C.TEACHER_METHODS):
        raise RunError(f"method {cfg.method}: " + (
            "needs a teacher; resolve it first (artjax.run.launch.train does)"
            if teacher is None else "takes no teacher"))
    if teacher is not None and not C.teacher_dir_of(cfg):
        # config.json names the teacher used
        field = "ideal_teacher" if cfg.method == "ideal" else "teacher"
        cfg = replace(cfg, **{field: teacher.run_dir})
    env = envs.make(cfg.env)
    env_params = env.task(cfg.task)
    try:  # the method checks its teacher (e.g. finetune: the same network) before any file
        trainer = make_train(env, cfg, teacher)
    except C.ConfigError as e:
        raise RunError(f"method {cfg.method}: {e}") from None
    run_dir.mkdir(parents=True, exist_ok=True)
    if not resume and layout[0] == 0:
        C.save(cfg, cfg_path)
        if layout[1] > 1:
            (run_dir / "processes.json").write_text(json.dumps({"count": layout[1]}) + "\n")

    labels = _labels(cfg, layout)
    devices = cfg.devices
    try:
        parallel.check_devices(devices)
    except ValueError as e:
        raise RunError(str(e)) from None
    if (devices > 1 or layout[1] > 1) and hasattr(env, "host_state"):
        raise RunError(f"devices: {cfg.env} steps host emulators; run it on one device "
                       "in one process")
    sweep_params = parallel.shard(member_params(env, cfg, layout), devices)
    loop = member_loop(cfg, env)
    init = over_members(trainer.init, env_params, sweep_params, devices, loop)
    # One compiled chunk per distinct plan (a plain method has one; a teaching schedule a
    # few: advising, adapting, after the cut-off). No buffer donation: on Ctrl-C the last
    # completed state must still be there to save.
    compiled: dict = {}

    def note(text):  # what the progress line would otherwise leave unexplained
        if progress:
            print(text, file=sys.stderr, flush=True)

    def chunk_fn(state, plan):
        if plan not in compiled:
            note(f"compiling a chunk of {sum(c for _, c in plan)} update(s) "
                f"({len(compiled) + 1} of the run's chunk programs so far) ...")
            compiled[plan] = over_members(
                lambda s, p: trainer.run_chunk(s, p, plan), env_params, sweep_params, devices,
                loop)
        return compiled[plan](state)

    ckpts = Checkpoints(run_dir, sub=files.checkpoint_sub)
    timing = Timing(files.timing, resume)
    with _interrupts_between_chunks(log) as interrupted:

        keys = parallel.shard(seed_keys(cfg, layout), devices)
        if resume and not ckpts.chunks():  # stopped before its first checkpoint: start afresh
            log(f"{run_dir} has no checkpoint yet (it stopped before its first): starting it "
                "afresh from its config.json")
            _repair_metrics(metrics_path, 0, len(labels), log)
            resume = False
        if resume:
            abstract = jax.eval_shape(init, keys)
            host = host_lib.HostState.of(env, abstract)
            state = parallel.shard(ckpts.restore(abstract), devices)
            if host is not None:
                state = ckpts.restore_host(host, state)
            start_chunk = int(np.asarray(state.update)[0]) // cfg.chunk_updates
            _repair_metrics(metrics_path, int(np.asarray(state.update)[0]), len(labels), log)
            log(f"resuming {run_dir} at update {int(np.asarray(state.update)[0])} "
                f"(chunk {start_chunk}/{trainer.num_chunks})"
                + (", emulators restored from the checkpoint" if host is not None else ""))
        else:
            t0 = time.perf_counter()
            note(f"compiling and running the initial state of {len(labels)} member(s) ...")
            state = jax.block_until_ready(init(keys))
            timing.add("init", time.perf_counter() - t0)
            host = host_lib.HostState.of(env, state)
            start_chunk = 0
        # The host state that goes with `state`, captured after every chunk (the emulators run
        # ahead of `state` while the next chunk is in flight, e.g. when Ctrl-C stops it).
        # `current` pairs them in one variable, so a Ctrl-C between two assignments can never
        # save a state with another chunk's emulators.
        current = (state, host.capture(state) if host is not None else None)

        steps_per_chunk = cfg.chunk_updates * cfg.ppo.batch_size
        bar = (Progress(cfg.run_steps, run_dir=run_dir,
                        members=len(labels)) if progress else None)
        done_at_start = start_chunk * steps_per_chunk
        last_saved = start_chunk
        saved_at = time.monotonic()

        def save_current():
            """The last completed chunk's state (a chunk in flight is discarded), unless saved."""
            nonlocal last_saved, saved_at
            state, host_snapshot = current
            chunks_done = int(np.asarray(state.update)[0]) // cfg.chunk_updates
            with interrupted.saving_checkpoint():
                if chunks_done > last_saved:
                    ckpts.save(state, chunks_done, host_snapshot)
                    last_saved, saved_at = chunks_done, time.monotonic()
                timing.write()
            return chunks_done

        try:
            with open(metrics_path, "a") as mf:
                for chunk in range(start_chunk, trainer.num_chunks):
                    plan = trainer.chunk_plan(chunk)
                    t0 = time.perf_counter()
                    new_state, metrics = chunk_fn(state, plan)
                    metrics = parallel.trim(jax.device_get(metrics), len(labels))
                    timing.add_chunk(plan, time.perf_counter() - t0)
                    try:
                        _check_finite(metrics, labels, chunk * cfg.chunk_updates)
                    except RunError:
                        save_current()  # the last good state, for a look or a changed config
                        raise
                    current = (new_state, host.capture(new_state) if host is not None else None)
                    state = new_state
                    rows = _rows(metrics, labels, chunk * cfg.chunk_updates,
                                 trainer.metric_names)
                    for row in rows:
                        mf.write(json.dumps(row) + "\n")
                    mf.flush()
                    loggers.write(run_dir, rows)
                    done = chunk + 1
                    due = (done % cfg.checkpoint_every == 0 and time.monotonic() - saved_at
                           >= cfg.checkpoint_min_interval_s)
                    if due or done == trainer.num_chunks:
                        save_current()
                        interrupted.stop_if_asked_twice()
                    if bar:
                        ret = np.nanmean(np.asarray(metrics["return_mean"])[:, -1]) if np.isfinite(
                            np.asarray(metrics["return_mean"])[:, -1]).any() else None
                        bar.show(done * steps_per_chunk, done_at_start, ret,
                                 final=done == trainer.num_chunks)
                    if interrupted() and done < trainer.num_chunks:
                        raise Stopped(interrupted.first)
        except KeyboardInterrupt as e:
            if getattr(e, "at_once", False):
                log(f"\nstopped at once: the chunk in flight is discarded, checkpoint "
                    f"{last_saved} stands; continue with --resume {run_dir}")
            else:
                chunks_done = save_current()
                log(f"\ninterrupted after {chunks_done} chunks: checkpoint saved; continue with "
                    f"--resume {run_dir}")
            raise
        finally:
            loggers.close(run_dir)
    if layout[1] > 1:  # every process has written its rows; process 0 merges them
        parallel.barrier(f"artjax-run-{run_dir}-done")
        if layout[0] == 0:
            files.merge_metrics()
        parallel.barrier(f"artjax-run-{run_dir}-merged")
    return state, run_dir


class Timing:
    """Wall time by kind of work, written to `timing.json`: `init` (for ART: collecting
    D_T and fitting M), `student` (chunks of student updates only, advice included) and
    `adapt_chunks` (chunks holding a teacher adaptation: fitting E, teacher PPO, and their
    student updates). The first chunk of each kind includes its compilation."""

    def __init__(self, path: Path, resume: bool):
        self.path = path
        self.data = {"init_s": 0.0, "student_s": 0.0, "student_updates": 0,
                     "adapt_chunks_s": 0.0, "adapt_chunk_updates": 0, "adaptations": 0}
        if resume and path.exists():
            try:
                self.data.update(json.loads(path.read_text()))
            except json.JSONDecodeError:
                pass

    def add(self, kind: str, seconds: float) -> None:
        self.data[f"{kind}_s"] += seconds

    def add_chunk(self, plan, seconds: float) -> None:
        updates = sum(c for _, c in plan)
        adapts = sum(c for f, c in plan if f.adapt)
        kind = "adapt_chunks" if adapts else "student"
        self.data[f"{kind}_s"] += seconds
        self.data["adapt_chunk_updates" if adapts else "student_updates"] += updates
        self.data["adaptations"] += adapts

    def write(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1) + "\n")
        os.replace(tmp, self.path)


def _repair_metrics(path: Path, updates: int, members: int, log=print) -> None:
    """Make the metric file hold exactly the rows of the first `updates` updates (those the
    checkpoint covers; `members` rows each), before a resume appends the rest.

    Rows past the checkpoint and a last line cut short by a crash are dropped (the resumed
    run writes them again), and the log says so. A damaged line elsewhere, or a row the
    checkpoint covers that is missing, is a RunError and the file is left as it is: those
    rows cannot be written again, so they are never dropped behind the user's back."""
    if not path.exists():
        if updates:
            raise RunError(f"{path} is missing: it held the rows of updates 1-{updates} that "
                           "the checkpoint covers; put it back (or start a new run)")
        return
    text = path.read_text(errors="replace")
    lines = text.split("\n")
    cut = ""
    if lines and lines[-1] == "":
        lines.pop()  # the newline that ends the last row
    elif lines:
        try:
            json.loads(lines[-1])
        except json.JSONDecodeError:
            cut = lines.pop()  # a row cut short while it was written
    keep, dropped, counts = [], 0, {}
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            update = int(row["update"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise RunError(
                f"{path}: line {number} is not a metric row ({line[:60]!r}); nothing was "
                f"changed. Repair or delete that line, then resume again") from None
        if update <= updates:
            keep.append(line + "\n")
            counts[update] = counts.get(update, 0) + 1
        else:
            dropped += 1
    short = [u for u in range(1, updates + 1) if counts.get(u, 0) != members]
    if short:
        span = f"{short[0]}" if len(short) == 1 else f"{short[0]}-{short[-1]} ({len(short)})"
        raise RunError(
            f"{path} lacks rows the checkpoint covers (update(s) {span}: {members} row(s) "
            "each expected) and a resume cannot write them again; nothing was changed. "
            "Restore the file, or start a new run")
    if not dropped and not cut:
        return
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(keep))
    os.replace(tmp, path)
    log(f"{path.name}: kept the {len(keep)} rows up to update {updates} (the checkpoint); "
        + ", ".join(x for x in (f"dropped {dropped} row(s) past it" if dropped else "",
                                f"a last line cut short ({len(cut)} characters)" if cut
                                else "") if x)
        + ", which the resumed run writes again")


def load_run(run_dir: str | Path, load_teacher=None, host_state: bool = False):
    """`(cfg, trainer, env, state)` of a finished or stopped run (its latest checkpoint);
    `load_teacher(run_dir) -> Teacher` loads the teacher its config names, for methods
    that have one (`artjax.run.launch.open_run` passes the store's loader).

    For an env with host state (Skiing) the state's env states point at no live emulator
    unless `host_state=True` loads the checkpoint's emulators (not needed for the policy
    alone: evaluation and teachers start their own episodes)."""

    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    if not cfg_path.exists():
        raise RunError(f"{run_dir}: no config.json; is it a run directory?")
    cfg = C.validate(C.load(cfg_path))
    env = envs.make(cfg.env)
    env_params = env.task(cfg.task)
    teacher = None
    if cfg.method in C.TEACHER_METHODS:
        if load_teacher is None:
            raise RunError(f"{run_dir}: method {cfg.method} has a teacher; open the run with "
                           "artjax.run.launch.open_run")
        teacher = load_teacher(C.teacher_dir_of(cfg))
    trainer = make_train(env, cfg, teacher)
    count = RunFiles.process_count(run_dir)
    first_device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    parts = []
    for index in range(count):  # a multi-process run: every process's slice, in order
        layout = (index, count)
        init = over_members(trainer.init, env_params, member_params(env, cfg, layout), 1)
        # Onto this process's first device whatever the devices the run was sharded over:
        # a reader (evaluate, a teacher, the tables) may have fewer, and a state left
        # sharded over host devices makes every later computation on it a cross-device
        # program, whose collectives abort the process when one device waits > 40 s.
        abstract = jax.tree.map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=first_device),
            jax.eval_shape(init, seed_keys(cfg, layout)))
        ckpts = Checkpoints(run_dir, sub=RunFiles(run_dir, layout).checkpoint_sub)
        state = ckpts.restore(abstract)
        host = host_lib.HostState.of(env, abstract) if host_state else None
        if host is not None:
            state = ckpts.restore_host(host, state)
        parts.append(state)
    if count > 1:
        state = jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *parts)
    return cfg, trainer, env, state
