"""Environments by name: `envs.make(name)`, `envs.names()`."""

from __future__ import annotations

from collections.abc import Callable

from envs.core import Environment
from envs.navigation import Navigation
from envs.pacman import Pacman
from envs.usar import USAR

# name -> (class, constructor defaults)
_REGISTRY: dict[str, tuple[Callable[..., Environment], dict]] = {
    "usar": (USAR, {"num_rubble": 1}),
    "usar10": (USAR, {"num_rubble": 10}),
    "navigation": (Navigation, {}),
    "pacman": (Pacman, {}),
}


def _skiing(**kwargs) -> Environment:
    """ALE Skiing, imported on demand: `import envs` never needs ale-py."""
    from envs.skiing import Skiing

    return Skiing(**kwargs)


_REGISTRY["skiing"] = (_skiing, {})


def names() -> tuple[str, ...]:
    """Names accepted by `make`."""
    return tuple(_REGISTRY)


def make(name: str, **kwargs) -> Environment:
    """Build an environment by name; keyword arguments go to its constructor."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown env {name!r}; known envs: {', '.join(names())}")
    cls, defaults = _REGISTRY[name]
    return cls(**{**defaults, "name": name, **kwargs})
