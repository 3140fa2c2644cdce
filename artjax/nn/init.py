"""Initialisers of the dense layers: scaled normal (variance scaling), not flax's orthogonal
one, whose QR decomposition under `vmap` can deadlock XLA's CPU thread pool (DESIGN.md)."""

from __future__ import annotations

import flax.linen as nn


def dense_init(scale: float):
    return nn.initializers.variance_scaling(scale, "fan_avg", "truncated_normal")


def dense(features: int, scale: float = 1.0, name: str | None = None) -> nn.Dense:
    """A dense layer with `dense_init(scale)` weights and zero bias."""
    return nn.Dense(features, name=name, kernel_init=dense_init(scale))
