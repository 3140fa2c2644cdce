"""A run's checkpoints: orbax snapshots of the vmapped train state (and the host state of
envs that keep emulators) as `checkpoints/chunk_NNNNNN/`, each with a manifest of its
files' SHA-256 (`manifests/chunk_NNNNNN.sha256.json`) written last. A checkpoint is
complete when its manifest exists; resuming takes the newest complete one and checks every
file against the manifest first, so a crash mid-save falls back to the previous checkpoint
and a corrupted file is reported as corruption instead of restoring as garbage weights.
`LATEST` names the newest saved (its mtime dates the run's last save for the caches of
`artjax.paper`); which checkpoint to restore never depends on it."""

from __future__ import annotations

import hashlib
import json
import os
import re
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

    def chunks(self) -> list[Path]:
        """Every checkpoint folder here, complete or not, newest first."""
        if not self.dir.is_dir():
            return []
        return sorted((p for p in self.dir.iterdir() if CHUNK.fullmatch(p.name) and p.is_dir()),
                      reverse=True)

    @staticmethod
    def manifest_path(path: Path) -> Path:
        """The checksum manifest of checkpoint `path` (`manifests/chunk_NNNNNN.sha256.json`)."""
        return path.parent / "manifests" / (path.name + MANIFEST)

    def is_complete(self, path: Path) -> bool:
        """Its manifest was written (the last step of a save). A checkpoint written before
        manifests existed counts if `LATEST` names it."""
        if self.manifest_path(path).exists():
            return True
        pointer = self.dir / "LATEST"
        legacy = not any(self.dir.glob("manifests/chunk_*" + MANIFEST))
        return legacy and pointer.exists() and pointer.read_text().strip() == path.name

    def latest(self) -> Path | None:
        """The newest complete checkpoint (None if there is none)."""
        return next((p for p in self.chunks() if self.is_complete(p)), None)

    def verify(self, path: Path) -> str:
        """Empty if every file of checkpoint `path` matches its manifest, else what does not."""
        manifest = self.manifest_path(path)
        if not manifest.exists():
            return ""  # a checkpoint from before manifests: nothing to check against
        try:
            files = json.loads(manifest.read_text())["files"]
        except (json.JSONDecodeError, KeyError, TypeError):
            return f"its manifest {manifest.name} is unreadable"
        for name, digest in files.items():
            file = self.dir / name
            if not file.is_file():
                if file == self.host_path(path):
                    return (f"no host-state file {name} (the env keeps its emulators on the "
                            "host and cannot resume without them)")
                return f"{name} is missing"
            if _sha256(file) != digest:
                return f"{name} does not match its checksum"
        return ""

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
        self.manifest_path(path).unlink(missing_ok=True)
        if host is not None:
            host_lib.save(self.host_path(path), host)
        previous = self.latest()
        if previous is not None and not self.manifest_path(previous).exists():
            self._write_manifest(previous)  # a checkpoint from before manifests: adopt it
        self._write_manifest(path)  # now the checkpoint is complete
        tmp = self.dir / "LATEST.tmp"
        tmp.write_text(path.name)
        os.replace(tmp, self.dir / "LATEST")
        older = [p for p in self.chunks() if p != path and p.name < path.name]
        complete = [p for p in older if self.is_complete(p)]
        for p in complete[self.keep - 1:] + [p for p in older if p not in complete]:
            shutil.rmtree(p, ignore_errors=True)
        for f in [*self.dir.glob("chunk_*.*"), *self.dir.glob("manifests/chunk_*")]:
            if f.is_file() and not (self.dir / f.name.split(".")[0]).is_dir():
                f.unlink(missing_ok=True)  # a host file or manifest whose checkpoint is gone
        return path

    def _write_manifest(self, path: Path) -> None:
        """The SHA-256 of every file of checkpoint `path` (its host file included), written
        to a temporary file and renamed."""
        files = sorted(f for f in path.rglob("*") if f.is_file())
        if self.host_path(path).exists():
            files.append(self.host_path(path))
        manifest = {"chunk": int(path.name.split("_")[1]), "files": {
            str(f.relative_to(self.dir)): _sha256(f) for f in files}}
        tmp = self.manifest_path(path).with_suffix(".tmp")
        tmp.parent.mkdir(exist_ok=True)
        tmp.write_text(json.dumps(manifest, indent=1) + "\n")
        os.replace(tmp, self.manifest_path(path))

    def restore_host(self, host: host_lib.HostState, state, path: Path | None = None):
        """`state` (restored from checkpoint `path`, default the latest) with its env
        states pointed at fresh emulators loaded from the checkpoint's host-state file."""
        path = path or self._checked_latest()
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

    def _checked_latest(self) -> Path:
        """The newest complete checkpoint, its files checked against their manifest;
        RunError naming the corruption (and the older checkpoint to fall back to) or the
        absence of any checkpoint."""
        path = self.latest()
        if path is None:
            cut = self.chunks()
            if cut:
                raise RunError(
                    f"no complete checkpoint in {self.dir}: {', '.join(p.name for p in cut)} "
                    "never finished saving (no manifest); delete them and start the run "
                    "again (`artjax train --resume` restarts a run that has no checkpoint)")
            raise RunError(f"no checkpoint in {self.dir}: nothing to resume; start a new run")
        problem = self.verify(path)
        if problem:
            older = next((p for p in self.chunks() if p.name < path.name
                          and self.is_complete(p)), None)
            fix = (f"delete {path} to resume from the "
                   f"older complete checkpoint {older.name}" if older is not None else
                   f"delete {path} and start the run again")
            raise RunError(f"checkpoint {path} is corrupt: {problem}; {fix}")
        return path

    def restore(self, abstract_state, path: Path | None = None):
        path = path or self._checked_latest()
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
CHUNK = re.compile(r"chunk_\d{6}")  # a checkpoint's folder (orbax's temporary ones differ)
MANIFEST = ".sha256.json"


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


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
