"""Env state that lives on the host (Skiing's emulators), saved next to orbax checkpoints.

Orbax saves the train state's arrays; for an env whose dynamics run on the host (an env
with `host_state` / `restore_host_state`, i.e. Skiing) those arrays only point at
emulators (`handle, slot, seq`), which a checkpoint must carry as well. `HostState` finds
every env-state pytree in a train state (the student's `env_state`, and any a method keeps
in its state, such as ART's teacher envs), captures their emulators as numpy arrays, and
on resume loads them into fresh emulators and points the restored state at them, so a
resumed run continues exactly where the saved one was. Envs without host state have no
`HostState` (`HostState.of` returns None) and their checkpoints are orbax's alone.

The file format is one `.npz` per checkpoint: `paths` (the env states' pytree paths, as
`jax.tree_util.keystr` writes them) and, for the i-th, `i.<name>` for each array of its
`host_state` dict. It is written to a temporary name and renamed.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np


def has_host_state(env) -> bool:
    """Whether `env` keeps state on the host that checkpoints must save."""
    return hasattr(env, "host_state") and hasattr(env, "restore_host_state")


class HostStateError(RuntimeError):
    """Saved host state that does not fit the train state it should be restored into."""


class HostState:
    """The host-side part of train states whose env states are of class `state_cls`."""

    def __init__(self, env, state_cls: type):
        self.env = env
        self.state_cls = state_cls

    @classmethod
    def of(cls, env, state) -> HostState | None:
        """For `env` (None when it has no host state); `state` is a train state (concrete or
        abstract) whose `env_state` gives the env-state class."""
        if not has_host_state(env):
            return None
        return cls(env, type(state.env_state))

    def _is_env_state(self, x) -> bool:
        return isinstance(x, self.state_cls)

    def env_states(self, state) -> list[tuple[str, object]]:
        """`(path, env_state)` of every env-state pytree inside `state`, in tree order."""
        leaves, _ = jax.tree_util.tree_flatten_with_path(state, is_leaf=self._is_env_state)
        return [(jax.tree_util.keystr(p), x) for p, x in leaves if self._is_env_state(x)]

    def capture(self, state) -> dict[str, np.ndarray]:
        """The emulators behind `state`'s env states, as one flat dict of numpy arrays.

        Take it right after the chunk that produced `state`: the emulators move on with the
        next chunk, so a capture later (e.g. after Ctrl-C mid-chunk) would not match."""
        found = self.env_states(state)
        out: dict[str, np.ndarray] = {"paths": np.array([p for p, _ in found], dtype=str)}
        for i, (_, env_state) in enumerate(found):
            for name, arr in self.env.host_state(env_state).items():
                out[f"{i}.{name}"] = np.asarray(arr)
        return out

    def restore(self, state, saved: dict[str, np.ndarray]):
        """`state` with each env state re-pointed at fresh emulators loaded from `saved`."""
        leaves, treedef = jax.tree_util.tree_flatten_with_path(state, is_leaf=self._is_env_state)
        paths = [jax.tree_util.keystr(p) for p, x in leaves if self._is_env_state(x)]
        saved_paths = [str(p) for p in np.asarray(saved["paths"]).reshape(-1)]
        if saved_paths != paths:
            raise HostStateError(
                f"the saved host state holds env states at {saved_paths}, the train state at "
                f"{paths}"
            )
        new_leaves, i = [], 0
        for _, x in leaves:
            if self._is_env_state(x):
                prefix = f"{i}."
                part = {k[len(prefix):]: v for k, v in saved.items() if k.startswith(prefix)}
                x = self.env.restore_host_state(x, part)
                i += 1
            new_leaves.append(x)
        return jax.tree_util.tree_unflatten(treedef, new_leaves)


def save(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write `arrays` to `path` (.npz) atomically: a temporary file, then a rename."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}
