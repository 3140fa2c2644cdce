"""A host pool of ALE Skiing emulators, stepped from inside jitted JAX code.

Why this shape
--------------
Skiing is the one env that is not pure JAX: its dynamics live in a C++ Atari emulator on
the host. `pool_step` is a host callback with `vmap_method="broadcast_all"`, so under
`vmap` over seeds and envs the callback sees the whole (seeds, envs) batch at once: every
emulator advances in ONE host call per agent step, inside the same `lax.scan` as the
policy. The callback is `jax.experimental.buffer_callback` by default (`callback="buffer"`:
the host function reads XLA's input buffer and writes its result in place) or
`jax.pure_callback` (`callback="pure"`: it `device_put`s its operand and converts its
result on every call, which costs about 0.1 ms a call, most of the JAX side of a Skiing
step; benchmarks/RESULTS.md, "Skiing's host bridge"). ALE holds the GIL while it
emulates, so threads would not run in parallel; the emulators live in worker processes
(`envs/_ale_worker.py`, started without JAX), and a step's inputs and outputs travel
through one shared-memory block (rows indexed by slot), the pipes carrying only a few
bytes of command per worker and step. With `inline=True` worker 0 is the calling process
itself: it emulates its share inside the step call while the worker processes emulate
theirs (where the workers take every core, the caller would otherwise only wait).

Handles and slots
-----------------
A pool is addressed by an int32 `handle` (a key of a module-level weak registry) and each
emulator by a `slot` in `[0, max_emulators)`; slot `s` lives on worker `s % num_workers`.
The env state carries `(handle, slot, seq)`.

Slot allocation: `pool_allocate` is the reset callback. Under `vmap` it too is called once
with the whole batch and hands out that many slots at once: never-used slots first (so a
batch spreads evenly over the workers), then the least recently stepped ones. Each
`reset` (of a training batch, of an evaluation batch) therefore gets its own emulators, and
a pool bounded by `max_emulators` recycles the emulators of batches that are no longer
stepped (old evaluation batches) instead of growing without end. The auto-reset inside
`step` keeps the slot: it restarts the same emulator (see `envs/skiing.py`).

Ordering and staleness
----------------------
`seq` counts the host steps of a slot; the host checks that the state's `seq` is the
emulator's own before stepping and both advance by one. The callback's outputs (RAM, seq)
feed the next step's inputs, so XLA can neither drop a step (its result is used) nor
reorder two steps of one emulator (data dependence); a state that is stepped twice (a
"branch", which a host emulator cannot do), a stale copy from before a checkpoint restore,
or a state whose slot was recycled fails with an error naming the slot instead of silently
mixing trajectories. Allocation bumps `seq`, so a recycled slot's old owner is stale too.

Pipelining
----------
`pool_step` is synchronous: the policy waits for the emulators, and they for it. A step can
also go in two halves, `pool_submit` (write the inputs, send the command, return a ticket
at once) and `pool_collect` (wait for that ticket's replies). `artjax.ppo.rollout` uses them
to step a batch as two half-batches in turn, so one half emulates while the policy runs for
the other (`Skiing.step_begin` / `step_finish`). At most MAX_IN_FLIGHT steps of disjoint
slot sets are in flight; each command names its slot group (the `active` mark in shared
memory) and the workers run commands in arrival order, so each collect reads its own
replies. XLA orders callbacks by data alone; `pool_collect` therefore takes a token of the
other half's submit. A step submitted and never collected (the execution failed between
the two) is finished by the pool's next command, and its state is then stale.

Determinism
-----------
The emulators are deterministic (ALE's sticky actions off, frame skip 1): sticky actions
and random frame skips are drawn in JAX from the step key and arrive as explicit per-frame
actions, and every episode starts from the same saved course-start state. The same run key
therefore gives the same trajectories, whichever slots or workers serve them.

Checkpoints and faults
----------------------
`get_states` / `set_states` save and restore whole emulator states (ALE `cloneState`
including its RNG, as bytes); `Skiing.host_state` / `Skiing.restore_host_state` wrap them
for a checkpoint of the env state. A worker that raises, dies or does not answer within
`timeout_s` turns into a Python error naming the env, the command and the host step (never
a hang); the pool is then closed. `close()`, garbage collection of the pool, interpreter
exit (weakref finalizer) and the parent's death (EOF on the command pipe) all end the
workers.
"""

from __future__ import annotations

import collections
import functools
import itertools
import os
import pickle
import select
import subprocess
import sys
import threading
import time
import traceback
import weakref
from multiprocessing import connection, shared_memory
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import _ale_worker as W

RAM_SIZE = W.RAM_SIZE
MAX_FRAMES = W.MAX_FRAMES
ATARI_EXTRA_HINT = "pip install 'artjax[atari]'"  # the extra that ships ale-py and the ROM

_POOLS: weakref.WeakValueDictionary[int, AlePool] = weakref.WeakValueDictionary()
_HANDLES = itertools.count(1)
MAX_IN_FLIGHT = 2  # host steps of disjoint slot sets a pool lets run at once
_STEP_MSGS = {g: pickle.dumps(("step", g)) for g in range(1, MAX_IN_FLIGHT + 2)}


def _step_msg(group: int) -> bytes:
    """The command of a host step of slot group `group`, pickled once."""
    return _STEP_MSGS[group]


class _InFlight(NamedTuple):
    """A host step submitted to the workers and not yet collected."""

    ticket: int
    group: int  # the slots' mark in the shared `active` row; the workers step that group
    workers: tuple[int, ...]
    idx: np.ndarray | slice  # the slots as an index into the shared rows
    slots: np.ndarray
    call: int  # host call number (error messages)


class AlePoolError(RuntimeError):
    """An emulator worker failed (raised, died or timed out); the pool is closed."""


class InvalidActionError(ValueError):
    """A step asked for an action outside the game's action set; nothing was emulated and
    the pool stays usable."""


INVALID_ACTION = -2  # the frame value of an agent action out of range (envs.skiing)


class StaleStateError(RuntimeError):
    """A host-backed env state was stepped out of sequence (branched, stale or recycled)."""


def require_ale(env_name: str = "skiing"):
    """Import ale_py, or say which extra installs it (imported lazily: `import envs` never
    needs it)."""
    try:
        import ale_py
    except ImportError as e:  # also the `sys.modules['ale_py'] = None` of the tests
        raise ModuleNotFoundError(
            f"env {env_name!r} needs the Arcade Learning Environment (ale-py, which ships "
            f"the Skiing ROM): {ATARI_EXTRA_HINT}"
        ) from e
    return ale_py


def _shutdown(procs, conns, shm, grace_s: float = 2.0) -> None:
    """End the workers and free the shared block (also the finalizer at exit)."""
    conns = [c for c in conns if c is not None]  # (None: the in-process worker's places)
    for c in conns:
        try:
            c.send(("close",))
        except (OSError, ValueError):
            pass
    deadline = time.monotonic() + grace_s
    for p in procs:
        if p is None:
            continue
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    for c in conns:
        c.close()
    if shm is not None:
        try:
            shm.close()
        except BufferError:  # numpy views still alive; the mapping goes with them
            pass
        try:
            shm.unlink()
        except FileNotFoundError:
            pass


class AlePool:
    """Skiing emulators in `num_workers` processes, `max_emulators` slots at most.

    Workers start on the first allocation, emulators on their slot's first allocation.
    All methods are thread-safe (XLA may run independent callbacks on different threads).

    `inline=True` (with 2 or more workers) makes worker 0 the calling process itself: it
    emulates its share inside the step call, while the worker processes emulate theirs,
    instead of waiting for them. Where the workers take every core this saves a process
    and its wake-ups; the price is that worker 0 cannot time out or be killed apart (its
    exceptions still surface as AlePoolError).
    """

    def __init__(
        self,
        num_workers: int = 2,
        max_emulators: int = 512,
        timeout_s: float = 60.0,
        name: str = "skiing",
        inline: bool = False,
        num_actions: int | None = None,
    ):
        if int(num_workers) < 1:
            raise ValueError(f"num_workers must be >= 1, got {num_workers}")
        if int(max_emulators) < 1:
            raise ValueError(f"max_emulators must be >= 1, got {max_emulators}")
        if not float(timeout_s) > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        require_ale(name)
        self.name = name
        # The game's action count (its minimal set), if known: frame actions are checked
        # against it before any emulator runs, so a bad action never closes the pool.
        self.num_actions = None if num_actions is None else int(num_actions)
        self.num_workers = int(num_workers)
        self.capacity = int(max_emulators)
        self.timeout_s = float(timeout_s)
        self.handle = next(_HANDLES)
        self.host_calls = 0  # steps submitted (one per agent step of a batch; per half-batch
        # when pipelined)
        self.host_steps = 0  # emulator steps served (batch sizes summed)
        self.allocate_calls = 0  # reset callbacks served (one per reset of a batch)
        self.host_seconds = 0.0  # wall time inside step calls (the host side of a step)
        self.trace: list | None = None  # set to a list to record ("submit"/"collect", ticket)
        self._seq = np.zeros(self.capacity, np.int64)
        self._last_used = np.full(self.capacity, -1, np.int64)
        self._next_fresh = 0
        self._lock = threading.RLock()
        self._procs: list[subprocess.Popen] = []
        self._conns: list[connection.Connection] = []
        self._shm = None
        self._v: dict[str, np.ndarray] | None = None
        self._closed_because: str | None = None
        self._finalizer = None
        self._pollers: dict[tuple[int, ...], select.poll] = {}
        self._checked: dict = {}  # slot-set key -> (workers, index) of recent sets validated
        self._in_flight: collections.deque[_InFlight] = collections.deque()  # submit order
        self._tickets = itertools.count(1)
        self.inline = bool(inline) and self.num_workers > 1
        self._inline: W.Worker | None = None  # worker 0 when inline
        self._inline_queue: collections.deque = collections.deque()  # its commands, unrun
        _POOLS[self.handle] = self

    # --- life cycle --------------------------------------------------------------------
    @property
    def started(self) -> bool:
        return self._v is not None

    @property
    def closed(self) -> bool:
        return self._closed_because is not None

    @property
    def worker_pids(self) -> list[int]:
        """The worker processes (not the calling process where worker 0 is inline)."""
        return [p.pid for p in self._procs if p is not None]

    def _start(self) -> None:
        _, size = W.shm_layout(self.capacity)
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        self._v = W.views(self._shm.buf, self.capacity)
        self._v["frame_actions"][:] = -1
        # Registered before any worker exists, over the lists the workers join, so that a
        # failed start-up cleans up too.
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._conns, self._shm)
        script = str(Path(W.__file__).resolve())
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        for i in range(self.num_workers):
            if self.inline and i == 0:
                self._inline = W.Worker(self._shm.name, self.capacity, 0, self.num_workers,
                                        buf=self._shm.buf)
                self._procs.append(None)
                self._conns += [None, None]
                continue
            down_r, down_w = os.pipe()  # parent -> worker
            up_r, up_w = os.pipe()  # worker -> parent
            args = [down_r, up_w, self._shm.name, self.capacity, i, self.num_workers]
            proc = subprocess.Popen(
                [sys.executable, script, *map(str, args)],
                pass_fds=(down_r, up_w), close_fds=True, env=env,
            )
            os.close(down_r)
            os.close(up_w)
            self._procs.append(proc)
            self._conns.append(connection.Connection(down_w, readable=False))
            self._conns.append(connection.Connection(up_r, writable=False))
        self._wait(range(1 if self.inline else 0, self.num_workers), "worker start-up",
                   start_timeout=True)

    def close(self) -> None:
        """End the workers and free the shared memory; later calls raise."""
        with self._lock:
            self._close("the pool was closed")

    def _close(self, because: str) -> None:
        if self._closed_because is None:
            self._closed_because = because
        if self._finalizer is not None:
            self._v = None
            self._inline = None  # its views of the shared block
            self._finalizer()  # idempotent

    def _check_open(self) -> None:
        if self._closed_because is not None:
            raise AlePoolError(
                f"env {self.name!r}: emulator pool {self.handle} is closed "
                f"({self._closed_because}); make a new env with envs.make({self.name!r})"
            )
        if not self.started:
            self._start()

    # --- worker protocol ---------------------------------------------------------------
    def _send(self, worker: int, msg) -> None:
        if worker == 0 and self.inline:  # runs when its reply is waited for (`_wait`)
            self._inline_queue.append(pickle.loads(msg) if isinstance(msg, bytes) else msg)
            return
        try:
            if isinstance(msg, bytes):  # a step command, pickled once
                self._conns[2 * worker].send_bytes(msg)
            else:
                self._conns[2 * worker].send(msg)
        except OSError as e:
            name = "step" if isinstance(msg, bytes) else msg[0]
            self._fail(worker, name, f"its command pipe is broken ({e})")

    def _fail(self, worker: int, what: str, why: str):
        proc = self._procs[worker]
        if proc is None:
            where = "in this process"
        else:
            where = f"pid {proc.pid}"
            if proc.poll() is None:
                proc.kill()  # a failed (e.g. hung) worker gets no grace period at shutdown
        text = f"env {self.name!r}: emulator worker {worker} ({where}) failed during {what}: {why}"
        self._close(text)
        raise AlePoolError(text)

    def _poller(self, workers: tuple[int, ...]) -> select.poll:  # (process workers only)
        poller = self._pollers.get(workers)
        if poller is None:
            poller = select.poll()
            for w in workers:
                poller.register(self._conns[2 * w + 1].fileno(), select.POLLIN)
            self._pollers[workers] = poller
        return poller

    def _wait(self, workers, what: str, start_timeout: bool = False) -> list:
        """Collect one reply per worker; a death, an error or a timeout raises.

        Blocks in one `poll` over the workers' reply pipes (a dead worker's pipe reads as
        EOF); every 0.25 s without a reply it also checks that the processes still live.
        """
        workers_waited = tuple(workers)
        replies: dict[int, object] = {}
        if self.inline and 0 in workers_waited:  # worker 0's share while the others run
            msg = self._inline_queue.popleft()
            try:
                replies[0] = W.handle(self._inline, msg)
            except Exception:
                self._fail(0, what, f"the emulator raised:\n{traceback.format_exc()}")
        workers = tuple(w for w in workers_waited if w not in replies)
        pending = {self._conns[2 * w + 1].fileno(): w for w in workers}
        timeout = max(self.timeout_s, 30.0) if start_timeout else self.timeout_s
        deadline = time.monotonic() + timeout
        poller = self._poller(workers)
        while pending:
            events = poller.poll(1000 * min(0.25, timeout))
            for fd, _ in events:
                w = pending.pop(fd, None)
                if w is None:  # answered already (poll reports EOF until unregistered)
                    continue
                conn = self._conns[2 * w + 1]
                try:
                    status, payload = conn.recv()
                except (EOFError, OSError):
                    try:
                        code = self._procs[w].wait(timeout=5)
                    except subprocess.TimeoutExpired:
                        code = "unknown: it closed its pipe but still runs"
                    self._fail(w, what, f"the worker exited (exit code {code})")
                if status != "ok":
                    self._fail(w, what, f"the emulator raised:\n{payload}")
                replies[w] = payload
            if not pending:
                break
            if not events:
                for w in list(pending.values()):
                    code = self._procs[w].poll()
                    if code is not None and not self._conns[2 * w + 1].poll():
                        self._fail(w, what, f"the worker exited (exit code {code})")
            if time.monotonic() > deadline:
                w = next(iter(pending.values()))
                self._fail(w, what, f"no reply within timeout_s={timeout:g} s")
        return [replies[w] for w in workers_waited]

    def _command(self, slots: np.ndarray, msg_for, what: str) -> list:
        """Send a command to the workers owning `slots`; `msg_for(worker, their_slots)`."""
        self._drain()  # replies arrive in command order: no step may be in flight
        owner = slots % self.num_workers
        workers = [int(w) for w in np.unique(owner)]
        for w in workers:
            self._send(w, msg_for(w, slots[owner == w]))
        return self._wait(workers, what)

    # --- slots -------------------------------------------------------------------------
    def allocate(self, n: int, workers=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`n` emulators at the course start: `(slots, seq, ram)`, shapes (n,), (n,), (n, 128).

        `workers` (n,) optionally names the worker each emulator should live on (a fresh
        slot `s` lives on worker `s % num_workers`; the slots skipped on the way stay
        never-used, the first to be recycled). Recycled slots keep their worker.
        """
        with self._lock:
            self._check_open()
            if n > self.capacity:
                raise ValueError(
                    f"env {self.name!r}: a reset of {n} envs needs {n} emulators but "
                    f"max_emulators={self.capacity}; pass a larger max_emulators to "
                    f"envs.make({self.name!r}, max_emulators=...)"
                )
            if workers is None:
                fresh = min(n, self.capacity - self._next_fresh)
                slots = np.arange(self._next_fresh, self._next_fresh + fresh, dtype=np.int64)
            else:
                slots = self._fresh_on(np.asarray(workers, np.int64).reshape(-1))
                fresh = slots.size
            if fresh:
                self._next_fresh = max(self._next_fresh, int(slots.max()) + 1)
            if fresh < n:  # recycle the least recently stepped emulators
                used = np.setdiff1d(np.arange(self._next_fresh), slots)
                order = np.argsort(self._last_used[used], kind="stable")
                slots = np.concatenate([slots, used[order[: n - fresh]]])
            v = self._v
            v["active"][slots] = 1
            try:
                self._command(slots, lambda w, s: ("allocate",), f"reset of {n} envs")
            finally:
                if self._v is not None:
                    v["active"][slots] = 0
            self.allocate_calls += 1
            self._seq[slots] += 1  # a recycled slot's previous owner is now stale
            self._last_used[slots] = self.host_calls
            return slots, self._seq[slots].copy(), v["ram"][slots].copy()

    def _fresh_on(self, workers: np.ndarray) -> np.ndarray:
        """Never-used slots for emulators wanted on `workers` (in order), as many as fit
        below the capacity (a prefix of `workers`)."""
        w_count = self.num_workers
        base = self._next_fresh
        nxt = {w: base + (w - base) % w_count for w in range(w_count)}
        slots = []
        for w in workers.tolist():
            s = nxt[w % w_count]
            if s >= self.capacity:
                break
            slots.append(s)
            nxt[w % w_count] = s + w_count
        return np.asarray(slots, np.int64)

    def step(self, slots, seq, reset, frame_actions) -> tuple[np.ndarray, np.ndarray]:
        """Advance emulators `slots` (n,) by their rows of `frame_actions` (n, F) (-1 ends a
        row), restarting first those with `reset`. Returns `(ram (n, 128), reward (n,))`."""
        slots = np.asarray(slots, np.int64).reshape(-1)
        out = np.empty((slots.size, RAM_SIZE + 4), np.uint8)
        self._step(slots, seq, reset, frame_actions, out)
        return out[:, :RAM_SIZE], out[:, RAM_SIZE:].copy().view(np.float32).reshape(-1)

    def _step(self, slots, seq, reset, frame_actions, out: np.ndarray) -> None:
        """`step`, writing each emulator's RAM and its float32 reward's 4 bytes into the
        rows of `out` (n, RAM_SIZE + 4) uint8 (the callback's packed result)."""
        with self._lock:
            self._collect(self._submit(slots, seq, reset, frame_actions), slots, out)

    def _submit(self, slots, seq, reset, frame_actions) -> int:
        """Start a step of `slots` and return at once with its ticket; `_collect(ticket)`
        waits for it. Up to MAX_IN_FLIGHT steps of disjoint slot sets may be in flight (a
        pipelined rollout emulates one half-batch while the policy acts on the other)."""
        with self._lock:
            start = time.perf_counter()
            self._check_open()
            slots = np.asarray(slots).reshape(-1)
            n = slots.size
            seq = np.asarray(seq).reshape(-1)
            frame_actions = np.asarray(frame_actions).reshape(n, -1)
            self._check_actions(frame_actions)
            v = self._v
            call = self.host_calls + 1
            workers, idx = self._validate(slots, seq, call)
            if self._in_flight and (v["active"][idx] != 0).any():
                # A slot already in flight: its step was submitted and never collected (an
                # execution that failed between the two). Finish those steps; the state
                # stepped again is then stale and says so.
                self._drain()
                workers, idx = self._validate(slots, seq, call)
            while len(self._in_flight) >= MAX_IN_FLIGHT:  # orphans of a failed execution
                self._finish(self._in_flight.popleft())
            f = frame_actions.shape[1]
            if f > MAX_FRAMES:
                raise ValueError(f"at most {MAX_FRAMES} frames per step, got {f}")
            rows = v["frame_actions"]
            rows[idx, :f] = frame_actions
            if f < MAX_FRAMES:
                rows[idx, f:] = -1  # a wider row written earlier must not run on
            v["reset"][idx] = np.asarray(reset).reshape(-1) != 0
            busy = {g.group for g in self._in_flight}
            group = next(g for g in range(1, MAX_IN_FLIGHT + 2) if g not in busy)
            v["active"][idx] = group
            ticket = next(self._tickets)
            self._in_flight.append(_InFlight(ticket, group, tuple(workers), idx, slots, call))
            self.host_calls = call
            if self.trace is not None:
                self.trace.append(("submit", ticket))
            for w in workers:
                self._send(w, _step_msg(group))
            self.host_seconds += time.perf_counter() - start
            return ticket

    def _check_actions(self, frame_actions: np.ndarray) -> None:
        """InvalidActionError, before anything is sent, for a frame action out of range
        (-1 ends a row; `INVALID_ACTION` marks an agent action the env found out of range)."""
        top = self.num_actions if self.num_actions is not None else 128  # the int8 row
        bad = (frame_actions < -1) | (frame_actions >= top)
        if not bad.any():
            return
        value = int(frame_actions[bad][0])
        known = (f"0..{self.num_actions - 1}" if self.num_actions is not None else "0..127")
        what = ("an agent action outside the action set" if value == INVALID_ACTION
                else f"frame action {value}")
        raise InvalidActionError(
            f"env {self.name!r}: {what} (valid actions: {known}); the step was refused, "
            "nothing was emulated and the pool is still usable"
        )

    def _collect(self, ticket: int, slots, out: np.ndarray | None) -> None:
        """Wait for the step `ticket` of `slots` (as submitted) and write its RAM and
        reward bytes into `out` (n, RAM_SIZE + 4); steps submitted before it finish first."""
        with self._lock:
            start = time.perf_counter()
            self._check_open()
            if not any(g.ticket == ticket for g in self._in_flight):
                raise StaleStateError(
                    f"env {self.name!r}: host step ticket {ticket} is not in flight (it was "
                    f"collected already, or the pool was restarted since it was submitted)"
                )
            while self._in_flight[0].ticket != ticket:
                self._finish(self._in_flight.popleft())  # orphans of a failed execution
            g = self._in_flight[0]
            if not np.array_equal(np.asarray(slots).reshape(-1), g.slots):
                raise StaleStateError(
                    f"env {self.name!r}: host step {g.call}: the step collected is not the "
                    f"batch submitted with ticket {ticket} (other slots or another order)"
                )
            self._in_flight.popleft()
            self._finish(g, out)
            if self.trace is not None:
                self.trace.append(("collect", ticket))
            self.host_seconds += time.perf_counter() - start

    def _finish(self, g: _InFlight, out: np.ndarray | None = None) -> None:
        """Wait for the workers of in-flight step `g`, book it, copy its outputs."""
        v = self._v
        try:
            self._wait(g.workers, f"host step {g.call}")
        finally:
            if self._v is not None:
                v["active"][g.idx] = 0
        self.host_steps += g.slots.size
        self._seq[g.idx] += 1
        self._last_used[g.idx] = g.call
        if out is not None:
            n = g.slots.size
            out[:, :RAM_SIZE] = v["ram"][g.idx]
            out[:, RAM_SIZE:] = v["reward"][g.idx].view(np.uint8).reshape(n, 4)

    def _drain(self) -> None:
        """Finish every step in flight (before a command that is not a step)."""
        while self._in_flight:
            self._finish(self._in_flight.popleft())

    def _validate(self, slots: np.ndarray, seq: np.ndarray, call: int):
        """Refuse unknown, repeated or stale slots: `(workers owning slots, index)`, the
        index a slice where the slots are consecutive (cheaper than a fancy index).

        Training steps the same slots every step (two sets in turn when pipelined), so the
        slot-set checks (and the owners) are kept for the last few sets seen; a set stays
        valid since slots are never freed.
        """
        key = (slots.dtype.char, slots.tobytes())
        checked = self._checked.get(key)
        if checked is None:
            self._check_slots(slots, call)
            workers = [int(w) for w in np.unique(slots % self.num_workers)]
            idx = slots.astype(np.int64)
            if idx.size and (np.diff(idx) == 1).all():
                idx = slice(int(idx[0]), int(idx[-1]) + 1)
            if len(self._checked) >= 8:
                self._checked.pop(next(iter(self._checked)))
            checked = self._checked[key] = (workers, idx)
        idx = checked[1]
        stale = self._seq[idx] != seq
        if stale.any():
            self._stale(slots, seq, stale, call)
        return checked[0], idx

    def _check_slots(self, slots: np.ndarray, call: int) -> None:
        if slots.size and (slots.min() < 0 or slots.max() >= self._next_fresh):
            bad = slots[(slots < 0) | (slots >= self._next_fresh)][0]
            raise StaleStateError(
                f"env {self.name!r}: host step {call}: emulator slot {bad} was never "
                f"allocated by pool {self.handle} (an env state from another process? "
                f"restore it with env.restore_host_state)"
            )
        if np.unique(slots).size != slots.size:
            raise StaleStateError(
                f"env {self.name!r}: host step {call}: one emulator slot appears twice in "
                f"a batch (two env states share an emulator: was one reset state copied?)"
            )

    def _stale(self, slots, seq, stale, call: int):
        i = int(np.flatnonzero(stale)[0])
        raise StaleStateError(
            f"env {self.name!r}: host step {call}: the env state of emulator slot "
            f"{int(slots[i])} is stale (state at step {int(seq[i])}, emulator at "
            f"{int(self._seq[slots[i]])}). A host-backed state can be stepped once: "
            f"it cannot branch, and its slot is recycled after max_emulators="
            f"{self.capacity} newer resets"
        )

    def emulator_steps(self, slots) -> np.ndarray:
        """Agent steps each emulator has actually emulated (counted in the workers)."""
        with self._lock:
            self._check_open()
            return self._v["steps"][np.asarray(slots, np.int64)].copy()

    # --- checkpoints -------------------------------------------------------------------
    def get_states(self, slots) -> list[bytes]:
        """Full emulator states (ALE cloneState with RNG) of `slots`, in order."""
        with self._lock:
            self._check_open()
            slots = np.asarray(slots, np.int64).reshape(-1)
            out = self._command(slots, lambda w, s: ("get", s.tolist()), "get_states")
            owner = slots % self.num_workers
            workers = [int(w) for w in np.unique(owner)]
            per = {w: iter(out[i]) for i, w in enumerate(workers)}
            return [next(per[int(o)]) for o in owner]

    def set_states(self, blobs: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
        """Restore emulator states into freshly allocated slots: `(slots, seq)`."""
        with self._lock:
            slots, seq, _ = self.allocate(len(blobs))
            owner = slots % self.num_workers

            def msg(w, s):
                return ("set", s.tolist(), [blobs[i] for i in np.flatnonzero(owner == w)])

            self._command(slots, msg, "set_states")
            return slots, seq

    def inject_fault(self, slot: int, kind: str = "raise") -> None:
        """Test hook: the emulator of `slot` fails on its next step (`raise`, `hang`, `exit`)."""
        with self._lock:
            self._check_open()
            self._drain()
            w = int(slot) % self.num_workers
            if w == 0 and self.inline and kind != "raise":
                raise ValueError(
                    f"slot {slot} is emulated in this process (inline worker 0): only a "
                    f"'raise' fault can be injected there, not {kind!r}"
                )
            self._send(w, ("fault", int(slot), kind))
            self._wait([w], "inject_fault")

    def __repr__(self) -> str:
        state = "closed" if self.closed else ("running" if self.started else "not started")
        return (f"AlePool(handle={self.handle}, workers={self.num_workers}"
                f"{' (worker 0 inline)' if self.inline else ''}, "
                f"max_emulators={self.capacity}, {state})")


def get_pool(handle: int) -> AlePool:
    pool = _POOLS.get(int(handle))
    if pool is None:
        raise AlePoolError(
            f"no live emulator pool with handle {int(handle)} (the env that owned it was "
            f"garbage collected, or the state comes from another process: restore it with "
            f"env.restore_host_state)"
        )
    return pool


# --- the JAX side: two batched callbacks ----------------------------------------------------
def _groups(handle: np.ndarray):
    """(pool, index array) per distinct handle of a flattened batch."""
    for h in np.unique(handle):
        yield get_pool(int(h)), np.flatnonzero(handle == h)


def half_workers(batch: tuple[int, ...], num_workers: int, first_half: int) -> np.ndarray:
    """Workers for a batch of emulators whose last axis a pipelined rollout splits at
    `first_half` (`envs.core.first_half`): the first half on the first ceil(W/2) workers,
    the second on the others (round-robin within each), so that collecting one half waits
    for its own workers only while the others emulate the second. One worker serves both."""
    n = batch[-1] if batch else 1
    env = np.broadcast_to(np.arange(n), batch if batch else (1,)).reshape(-1)
    in_a = env < first_half
    group_a = max(1, (num_workers + 1) // 2)
    group_b = max(1, num_workers - group_a)
    offset_b = group_a if num_workers > 1 else 0
    rank_a = np.cumsum(in_a) - 1
    rank_b = np.cumsum(~in_a) - 1
    return np.where(in_a, rank_a % group_a, offset_b + rank_b % group_b)


def _host_allocate(handle, key_data, first_half=None):
    batch = np.shape(handle)
    handle = np.asarray(handle).reshape(-1)
    n = handle.size
    slots = np.zeros(n, np.int32)
    seq = np.zeros(n, np.int32)
    ram = np.zeros((n, RAM_SIZE), np.uint8)
    for pool, idx in _groups(handle):
        workers = None
        if first_half is not None and pool.num_workers > 1:
            workers = half_workers(batch, pool.num_workers, first_half(batch[-1] if batch
                                                                       else 1))[idx]
        s, q, r = pool.allocate(idx.size, workers)
        slots[idx], seq[idx], ram[idx] = s, q, r
    return slots.reshape(batch), seq.reshape(batch), ram.reshape(batch + (RAM_SIZE,))


def _host_step(packed):
    """The step callback on the host: `packed` (..., 4 + F) int32 rows of (handle, slot,
    seq, reset, F frame actions); returns (..., RAM_SIZE + 4) uint8 rows of the RAM and the
    float32 reward's bytes."""
    packed = np.asarray(packed)
    batch = packed.shape[:-1]
    rows = packed.reshape(-1, packed.shape[-1])
    out = np.empty((rows.shape[0], RAM_SIZE + 4), np.uint8)
    handle = rows[:, 0]
    if rows.shape[0] and (handle == handle[0]).all():  # the usual case: one pool
        get_pool(int(handle[0]))._step(rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4:], out)
    else:
        for pool, idx in _groups(handle):
            part = np.empty((idx.size, RAM_SIZE + 4), np.uint8)
            r = rows[idx]
            pool._step(r[:, 1], r[:, 2], r[:, 3], r[:, 4:], part)
            out[idx] = part
    return out.reshape(batch + (RAM_SIZE + 4,))


def _host_submit(packed):
    """The submit callback: `packed` rows as `_host_step`'s; starts the step and returns the
    pool's ticket for every row ((...) int32), without waiting for the emulators."""
    packed = np.asarray(packed)
    batch = packed.shape[:-1]
    rows = packed.reshape(-1, packed.shape[-1])
    tickets = np.empty(rows.shape[0], np.int32)
    for pool, idx in _groups(rows[:, 0]):
        r = rows[idx]
        tickets[idx] = pool._submit(r[:, 1], r[:, 2], r[:, 3], r[:, 4:])
    return tickets.reshape(batch)


def _host_collect(packed):
    """The collect callback: `packed` (..., 4) int32 rows of (handle, slot, ticket, after),
    in the order the rows were submitted; waits for the step and returns `_host_step`'s
    result rows. `after` is only a data dependence (see `pool_collect`)."""
    packed = np.asarray(packed)
    batch = packed.shape[:-1]
    rows = packed.reshape(-1, packed.shape[-1])
    out = np.empty((rows.shape[0], RAM_SIZE + 4), np.uint8)
    for pool, idx in _groups(rows[:, 0]):
        r = rows[idx]
        tickets = np.unique(r[:, 2])
        if tickets.size != 1:
            raise StaleStateError(
                f"env {pool.name!r}: one collect of host steps from several submits "
                f"(tickets {tickets.tolist()}); collect each batch as it was submitted"
            )
        part = np.empty((idx.size, RAM_SIZE + 4), np.uint8)
        pool._collect(int(tickets[0]), r[:, 1], part)
        out[idx] = part
    return out.reshape(batch + (RAM_SIZE + 4,))


CALLBACKS = ("buffer", "pure")  # how the host functions are called from XLA (module doc)


def check_callback(callback: str) -> str:
    """`callback` if it names a known host-call mechanism, else a ValueError naming them."""
    if callback not in CALLBACKS:
        raise ValueError(f"callback must be one of {CALLBACKS}, got {callback!r}")
    if callback == "buffer" and _buffer_callback() is None:
        raise ValueError(
            f"callback='buffer' needs jax.experimental.buffer_callback, which jax "
            f"{jax.__version__} lacks; use callback='pure' or the pinned jax (constraints.txt)"
        )
    return callback


@functools.cache
def _buffer_callback():
    try:
        from jax.experimental.buffer_callback import buffer_callback
    except ImportError:
        return None
    return buffer_callback


@functools.lru_cache(maxsize=64)
def _writer(host):
    """`host(*numpy operands) -> results` as a buffer callback body: the operands are
    copied out of XLA's buffers (which live only during the call, and the pool may keep
    a row, e.g. the slots of a step in flight) and the results written into XLA's."""

    def write(ctx, out, *operands):
        del ctx
        res = host(*(np.asarray(x).copy() for x in operands))
        for buf, value in zip(jax.tree.leaves(out), jax.tree.leaves(res), strict=True):
            np.asarray(buf)[...] = value

    return write


def _host_call(host, result, *operands, callback: str = "buffer"):
    """`host(*operands) -> result` on the host, batched (`vmap_method="broadcast_all"`:
    under any `vmap` it is called once with the whole batch)."""
    if check_callback(callback) == "pure":
        return jax.pure_callback(host, result, *operands, vmap_method="broadcast_all")
    call = _buffer_callback()(_writer(host), result, vmap_method="broadcast_all")
    return call(*operands)


def pool_allocate(handle: jax.Array, key: jax.Array, first_half=None, callback="buffer"):
    """Reset callback: `(slot, seq, ram)` of a fresh emulator at the course start.

    `key` only carries the batch shape (the emulators are deterministic); under `vmap` all
    envs get their slots in one host call. `first_half(n)` (static), where given, is the
    size of the first half-batch a pipelined rollout steps of the batch's last axis: the
    halves then get workers of their own (`half_workers`).
    """
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    out = (
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((RAM_SIZE,), jnp.uint8),
    )
    host = _host_allocate if first_half is None else functools.partial(
        _host_allocate, first_half=first_half)
    return _host_call(host, out, jnp.asarray(handle, jnp.int32), key, callback=callback)


def _pack_step(handle, slot, seq, reset, frame_actions) -> jax.Array:
    """One int32 row (handle, slot, seq, reset, F frame actions): a step's one operand."""
    scalars = jnp.stack([
        jnp.asarray(handle, jnp.int32), jnp.asarray(slot, jnp.int32),
        jnp.asarray(seq, jnp.int32), jnp.asarray(reset, jnp.int32),
    ])
    return jnp.concatenate([scalars, jnp.asarray(frame_actions, jnp.int32)])


def pool_step(handle, slot, seq, reset, frame_actions, callback="buffer"):
    """Step callback: `(ram (128,) uint8, native reward float32)` after `frame_actions`.

    `frame_actions` (F,) int32 holds one minimal-action index per emulated frame, -1 for
    no frame; `reset` restarts the emulator at the course start first.

    The callback takes one operand and returns one result (the inputs packed into an int32
    row, the RAM and the reward's 4 bytes into a uint8 row): `jax.pure_callback` pays a
    `device_put` per operand and a conversion per result on every call, which with five
    operands and two results would cost more than the JAX side of the whole env step.
    `callback`: the host-call mechanism (`CALLBACKS`, module doc).
    """
    packed = _pack_step(handle, slot, seq, reset, frame_actions)
    out = jax.ShapeDtypeStruct((RAM_SIZE + 4,), jnp.uint8)
    res = _host_call(_host_step, out, packed, callback=callback)
    return res[:RAM_SIZE], jax.lax.bitcast_convert_type(res[RAM_SIZE:], jnp.float32)


def pool_submit(handle, slot, seq, reset, frame_actions, callback="buffer") -> jax.Array:
    """First half of `pool_step`: start the step on the workers and return its ticket
    (int32) at once. The emulators run while the caller's JAX code goes on (the policy of
    the other half-batch in a pipelined rollout); `pool_collect` waits for them."""
    packed = _pack_step(handle, slot, seq, reset, frame_actions)
    out = jax.ShapeDtypeStruct((), jnp.int32)
    return _host_call(_host_submit, out, packed, callback=callback)


def pool_collect(handle, slot, ticket, after, callback="buffer"):
    """Second half of `pool_step`: `(ram, native reward)` of the step `ticket`.

    `after` (int32, any value) is a data dependence only: XLA orders callbacks by data
    alone, so passing the ticket of a step submitted later (the other half-batch's) makes
    this wait come after that submit, which is what lets the two overlap.
    """
    packed = jnp.stack([
        jnp.asarray(handle, jnp.int32), jnp.asarray(slot, jnp.int32),
        jnp.asarray(ticket, jnp.int32), jnp.asarray(after, jnp.int32),
    ])
    out = jax.ShapeDtypeStruct((RAM_SIZE + 4,), jnp.uint8)
    res = _host_call(_host_collect, out, packed, callback=callback)
    return res[:RAM_SIZE], jax.lax.bitcast_convert_type(res[RAM_SIZE:], jnp.float32)
