"""XLA flags an env asks for, set in `XLA_FLAGS` before JAX starts its backends.

Some XLA settings are read once per process, when JAX creates its backends, and cannot be
given to one program: `jax.jit(..., compiler_options=...)` accepts
`xla_cpu_enable_concurrency_optimized_scheduler` but the CPU compiler does not use it there
(the compiled schedule is the default's; only `XLA_FLAGS` changes it). An env whose
programs need such a setting asks for it when it is constructed:
`request` adds the flag where JAX has not started yet, leaves a value the user set in
`XLA_FLAGS` alone, and otherwise warns once with the fix.
"""

from __future__ import annotations

import os
import warnings

_warned: set[str] = set()


def _backends_started() -> bool | None:
    """Whether JAX has created its backends (None where this JAX cannot say)."""
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - a JAX without the module
        return None
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return None if started is None else bool(started())


def _value(flags: str, name: str) -> str | None:
    """The value `flags` (an XLA_FLAGS string) gives flag `name`, the last one wins."""
    value = None
    for part in flags.split():
        key, _, val = part.lstrip("-").partition("=")
        if key == name:
            value = val
    return value


def request(name: str, value: str, why: str) -> bool:
    """Ask for `--name=value` in this process; True where JAX's backends will use it.

    The user's own setting of `name` in `XLA_FLAGS` is kept (True only if it is `value`).
    Too late (JAX already started) gives a `RuntimeWarning` once per flag, saying `why`
    and how to set it.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    current = _value(flags, name)
    if current is not None:
        return current == value
    started = _backends_started()
    if started:
        if name not in _warned:
            _warned.add(name)
            warnings.warn(
                f"JAX started before this env was made, so XLA runs without "
                f"--{name}={value} ({why}); make the env before any other JAX work, or "
                f"start Python with XLA_FLAGS=--{name}={value}",
                RuntimeWarning, stacklevel=3,
            )
        return False
    os.environ["XLA_FLAGS"] = f"{flags} --{name}={value}".strip()
    return started is not None
