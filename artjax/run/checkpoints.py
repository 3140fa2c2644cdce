"""A run's checkpoints: orbax snapshots of the vmapped train state (and the host state of
envs that keep emulators), written to a temporary folder and renamed when complete, with
`checkpoints/LATEST` replaced atomically after that, so a crash mid-save keeps the previous
good checkpoint."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import jax
import numpy as np

from artjax.run import host_state as host_lib
from artjax.run.errors import RunError


class Checkpoints:
    """Orbax checkpoints of the vmapped train state under `run_dir/checkpoints`."""

    def __init__(self, run_dir: Path, keep: int = 2, sub: str = ""):
        import orbax.checkpoint as ocp

        self.dir = (Path(run_dir) / "checkpoints" / sub).resolve()
        self.keep = keep
        self._ocp = ocp
        # In a multi-process run each process writes its own checkpoints of its own members
        # as a plain `.npz` of host arrays (`save_local`): orbax's multi-host saving writes
        # host arrays from process 0 alone and expects every process in every save.
        self._local = jax.process_count() > 1
        self._ckpt = None if self._local else ocp.StandardCheckpointer()

    def latest(self) -> Path | None:
        pointer = self.dir / "LATEST"
        if not pointer.exists():
            return None
        path = self.dir / pointer.read_text().strip()
        return path if path.exists() else None

    @staticmethod
    def host_path(path: Path) -> Path:
        """The host-state file of checkpoint `path` (envs with host state only)."""
        return path.with_name(path.name + ".host.npz")

    def save(self, state, chunk: int, host: dict | None = None) -> Path:
        """Save `state` (and `host`, the host state captured with it) as chunk `chunk`."""
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.dir / f"chunk_{chunk:06d}"
        if path.exists():
            shutil.rmtree(path)
        if self._local:
            save_local(path, state)
        else:
            self._ckpt.save(path, state)
            self._ckpt.wait_until_finished()
        if host is not None:
            host_lib.save(self.host_path(path), host)
        tmp = self.dir / "LATEST.tmp"
        tmp.write_text(path.name)
        os.replace(tmp, self.dir / "LATEST")
        old = sorted(p for p in self.dir.glob("chunk_*") if p.is_dir() and p != path)
        for p in old[: max(0, len(old) - (self.keep - 1))]:
            shutil.rmtree(p, ignore_errors=True)
        for f in self.dir.glob("chunk_*.host.npz*"):  # host files whose checkpoint is gone
            if not (self.dir / f.name.split(".")[0]).is_dir():
                f.unlink(missing_ok=True)
        return path

    def restore_host(self, host: host_lib.HostState, state, path: Path | None = None):
        """`state` (restored from checkpoint `path`, default the latest) with its env
        states pointed at fresh emulators loaded from the checkpoint's host-state file."""
        path = path or self.latest()
        file = self.host_path(path)
        if not file.exists():
            raise RunError(
                f"checkpoint {path} has no host-state file {file.name}: the env keeps its "
                "emulators on the host and cannot resume without them. Delete the checkpoint "
                "to fall back to an older one, or start a new run."
            )
        try:
            return host.restore(state, host_lib.load(file))
        except (host_lib.HostStateError, ValueError, KeyError, OSError) as e:
            raise RunError(
                f"host state {file} could not be restored ({type(e).__name__}: "
                f"{str(e).splitlines()[0][:200]}); it is corrupt or was written by a "
                "different config. Delete the checkpoint to fall back to an older one, or "
                "start a new run."
            ) from None

    def restore(self, abstract_state, path: Path | None = None):
        path = path or self.latest()
        if path is None:
            raise RunError(f"no checkpoint in {self.dir}: nothing to resume; start a new run")
        try:
            if (path / LOCAL_FILE).exists():  # written by one process of several
                return restore_local(path, abstract_state)
            return self._ckpt.restore(path, abstract_state)
        except Exception as e:  # orbax raises several types for missing/corrupt/mismatched
            raise RunError(
                f"checkpoint {path} could not be restored ({type(e).__name__}: "
                f"{str(e).splitlines()[0][:200]}); it is corrupt or was written by a different "
                "config. Delete it to fall back to an older one, or start a new run."
            ) from None


LOCAL_FILE = "state.npz"


def save_local(path: Path, state) -> None:
    """`state` as `path/state.npz`, one array per leaf named by its key path (written to a
    temporary folder, then renamed: a crash never leaves half a checkpoint)."""
    leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(state))[0]
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    with open(tmp / LOCAL_FILE, "wb") as f:
        np.savez(f, **{jax.tree_util.keystr(k): np.asarray(v) for k, v in leaves})
    os.replace(tmp, path)


def restore_local(path: Path, abstract_state):
    """The state of `path/state.npz`, checked leaf by leaf against `abstract_state`."""
    with np.load(path / LOCAL_FILE) as data:
        def leaf(key, want):
            name = jax.tree_util.keystr(key)
            got = data[name]
            if got.shape != tuple(want.shape) or got.dtype != want.dtype:
                raise ValueError(f"{name}: {got.dtype}{list(got.shape)} saved, "
                                 f"{want.dtype}{list(want.shape)} expected")
            return got

        return jax.tree_util.tree_map_with_path(leaf, abstract_state)
