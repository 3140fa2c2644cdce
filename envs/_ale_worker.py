"""One emulator worker process of `envs.ale_pool`: owns some ALE Skiing emulators.

Run as a script (`python _ale_worker.py FD_IN FD_OUT SHM_NAME CAPACITY INDEX WORKERS`),
never imported through the `envs` package, so a worker starts with numpy and ale-py only
(no JAX: a second copy of XLA's thread pool per worker would fight the trainer for the
cores). `envs.ale_pool` imports this file only for `shm_layout`, which both sides share.

The worker owns the slots `s` with `s % WORKERS == INDEX`. Inputs and outputs of a step
live in shared memory rows indexed by slot; the pipe carries only small commands and the
replies ("ok", payload) / ("error", traceback). When the parent goes away the command pipe
reaches EOF and the worker exits, so a killed trainer leaves no emulators behind.
"""

from __future__ import annotations

import os
import sys
import time
import traceback

import numpy as np

MAX_FRAMES = 16  # frames one agent step may emulate (frame_actions row width)
RAM_SIZE = 128


def shm_layout(capacity: int) -> tuple[dict[str, tuple[int, tuple[int, ...], str]], int]:
    """Byte offset, shape and dtype of every per-slot array in the shared block, and its size."""
    fields = (
        ("ram", (capacity, RAM_SIZE), "uint8"),
        ("frame_actions", (capacity, MAX_FRAMES), "int8"),  # -1 ends a row
        ("reset", (capacity,), "uint8"),  # restore the start state before the frames
        ("active", (capacity,), "uint8"),  # group of the step command the slot is in (0: none)
        ("reward", (capacity,), "float32"),  # native ALE reward of the step
        ("steps", (capacity,), "int64"),  # agent steps this slot's emulator has taken
    )
    layout, offset = {}, 0
    for name, shape, dtype in fields:
        layout[name] = (offset, shape, dtype)
        size = int(np.prod(shape)) * np.dtype(dtype).itemsize
        offset += (size + 63) // 64 * 64
    return layout, offset


def views(buf, capacity: int) -> dict[str, np.ndarray]:
    """Numpy views of the shared block `buf` (a memoryview / mmap) per `shm_layout`."""
    layout, _ = shm_layout(capacity)
    return {
        name: np.ndarray(shape, dtype=dtype, buffer=buf, offset=offset)
        for name, (offset, shape, dtype) in layout.items()
    }


def _attach(name: str):
    """Attach to the parent's shared block without letting this process's resource
    tracker unlink it at exit (the parent owns and unlinks it)."""
    from multiprocessing import resource_tracker, shared_memory

    try:
        return shared_memory.SharedMemory(name=name, track=False)  # Python >= 3.13
    except TypeError:
        shm = shared_memory.SharedMemory(name=name)
        try:
            resource_tracker.unregister(shm._name, "shared_memory")
        except Exception:  # pragma: no cover - tracker details vary by version
            pass
        return shm


def _new_emulator():
    from ale_py import ALEInterface, LoggerMode, roms

    ALEInterface.setLoggerMode(LoggerMode.Error)
    ale = ALEInterface()
    # Deterministic emulator: sticky actions and frame skipping are drawn in JAX from the
    # run's key and arrive here as explicit per-frame actions, so ALE's own RNG is unused.
    ale.setInt("random_seed", 0)
    ale.setFloat("repeat_action_probability", 0.0)
    ale.setInt("frame_skip", 1)
    ale.setInt("max_num_frames_per_episode", 0)
    ale.loadROM(roms.get_rom_path("skiing"))
    return ale


class Worker:
    """The emulators of slots `s % num_workers == index`. `buf` (the pool's own mapping)
    makes an in-process worker, for a pool whose main process emulates a share itself."""

    def __init__(self, shm_name: str, capacity: int, index: int, num_workers: int, buf=None):
        self.shm = _attach(shm_name) if buf is None else None
        self.v = views(self.shm.buf if buf is None else buf, capacity)
        self.index, self.num_workers = index, num_workers
        self.emulators: dict[int, object] = {}
        self.start_state = None
        self.faults: dict[int, str] = {}
        self.actions = None

    def _mine(self, group: int | None = None) -> np.ndarray:
        """This worker's slots taking part in a command: those of step group `group`, or
        any marked active (allocation)."""
        active = self.v["active"][self.index :: self.num_workers]
        mask = active != 0 if group is None else active == group
        return np.flatnonzero(mask) * self.num_workers + self.index

    def _emulator(self, slot: int):
        ale = self.emulators.get(slot)
        if ale is None:
            ale = _new_emulator()
            if self.start_state is None:  # the course start, right after loading the ROM
                self.start_state = ale.cloneState(include_rng=True)
                self.actions = list(ale.getMinimalActionSet())
            self.emulators[slot] = ale
        return ale

    # --- commands ----------------------------------------------------------------------
    def allocate(self) -> None:
        """Create (or recycle) the active slots' emulators at the start of the course."""
        for slot in self._mine():
            ale = self._emulator(int(slot))
            ale.restoreState(self.start_state)
            self.faults.pop(int(slot), None)
            ale.getRAM(self.v["ram"][slot])
            self.v["reward"][slot] = 0.0

    def step(self, group: int) -> None:
        """Step the slots of step group `group` (two groups may be in flight: the pool's
        pipelined half-batches; commands run in the order they arrive). The rows are read
        into Python lists once (iterating numpy scalars per frame costs about 5% of the
        emulation)."""
        v = self.v
        actions = self.actions or []
        num_actions = len(actions)
        mine = self._mine(group)
        rows = v["frame_actions"][mine].tolist()
        resets = v["reset"][mine].tolist()
        ram, reward, steps = v["ram"], v["reward"], v["steps"]
        for s, row, reset in zip(mine.tolist(), rows, resets, strict=True):
            ale = self.emulators.get(s)
            if ale is None:
                raise RuntimeError(f"emulator slot {s} was never allocated on this worker")
            if self.faults:
                fault = self.faults.get(s)
                if fault is not None:
                    self._fault(s, fault)
            if reset:
                ale.restoreState(self.start_state)
            total = 0
            for a in row:
                if a < 0:
                    break
                if a >= num_actions:
                    raise ValueError(
                        f"emulator slot {s}: action {a} out of range (Skiing has "
                        f"{num_actions} actions: NOOP, RIGHT, LEFT)"
                    )
                total += ale.act(actions[a])
            ale.getRAM(ram[s])
            reward[s] = total
            steps[s] += 1

    def _fault(self, slot: int, kind: str) -> None:
        """Test hook: fail the way a broken emulator would."""
        if kind == "raise":
            raise RuntimeError(f"injected emulator fault in slot {slot}")
        if kind == "hang":
            time.sleep(3600)
        if kind == "exit":
            os._exit(3)

    def get_states(self, slots) -> list[bytes]:
        return [self._emulator(int(s)).cloneState(include_rng=True).serialize() for s in slots]

    def set_states(self, slots, blobs) -> None:
        from ale_py import ALEState

        for s, blob in zip(slots, blobs, strict=True):
            ale = self._emulator(int(s))
            ale.restoreState(ALEState(blob))
            ale.getRAM(self.v["ram"][int(s)])


def handle(worker: Worker, msg) -> object:
    """Run one command (not "close") on `worker`; returns the reply's payload."""
    cmd = msg[0]
    if cmd == "step":
        worker.step(msg[1])
        return None
    if cmd == "allocate":
        worker.allocate()
        return None
    if cmd == "get":
        return worker.get_states(msg[1])
    if cmd == "set":
        worker.set_states(msg[1], msg[2])
        return None
    if cmd == "fault":
        worker.faults[int(msg[1])] = msg[2]
        return None
    raise ValueError(f"unknown command {cmd!r}")


def main(fd_in: int, fd_out: int, shm_name: str, capacity: int, index: int, workers: int):
    import signal
    from multiprocessing.connection import Connection

    # Ctrl-C in a terminal reaches the whole process group: the trainer handles it (it
    # saves a checkpoint, which reads these emulators), and a worker ends when its pipe
    # closes, so it ignores SIGINT rather than die under the trainer mid-step.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cin = Connection(fd_in, writable=False)
    cout = Connection(fd_out, readable=False)
    try:
        worker = Worker(shm_name, capacity, index, workers)
        cout.send(("ok", os.getpid()))
    except Exception:
        cout.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            msg = cin.recv()
        except (EOFError, OSError):
            break  # the parent is gone
        try:
            if msg[0] == "close":
                cout.send(("ok", None))
                break
            cout.send(("ok", handle(worker, msg)))
        except Exception:
            try:
                cout.send(("error", traceback.format_exc()))
            except OSError:
                break
    worker.v = None
    worker.shm.close()


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]), sys.argv[3], *(int(a) for a in sys.argv[4:7]))
