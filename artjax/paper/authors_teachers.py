"""The policies the paper's authors shipped, run in JAX from `artjax/data/authors-teachers/`.

Each policy is a `NAME.npz` of float32 arrays in torch layouts plus a `NAME.json` that
lists the layers to run (pad, conv, max-pool, dense). Running them in our environments is a
direct check that our observation encoding, mask and dynamics agree with the authors'
(a policy only behaves as trained if they do), and they can serve as ready-made teachers.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp

from artjax import authors_files
from artjax.nn.authors import FLOAT_MIN, policy_input, run_policy_layers


def default_dir() -> Path:
    """The package's `artjax/data/authors-teachers` (or $ARTJAX_AUTHORS_TEACHERS)."""
    return authors_files.default_dir(authors_files.TEACHERS)


def load(name: str, directory: str | Path | None = None) -> tuple[dict, dict]:
    """`(spec, arrays)` of a shipped policy; a clear error when the files are missing."""
    spec, arrays = authors_files.load(name, authors_files.TEACHERS, directory)
    return spec, {k: jnp.asarray(v) for k, v in arrays.items()}


def make_policy(spec: dict, arrays: dict):
    """`apply(obs, mask) -> (logits, value)` for a batch of observations (B, *obs_shape)."""

    def logits_fn(obs, mask=None):
        logits = run_policy_layers(spec["policy"], arrays, policy_input(spec, obs))
        if mask is not None and spec.get("action_masking", False):
            logits = logits + jnp.maximum(jnp.log(mask.astype(jnp.float32)), FLOAT_MIN)
        return logits

    def apply(obs, mask=None):
        value = run_policy_layers(spec["value"], arrays, policy_input(spec, obs))[:, 0]
        return logits_fn(obs, mask), value

    apply.logits = logits_fn
    return apply


def make_sampler(name: str, directory: str | Path | None = None):
    """`policy(key, obs, mask) -> actions`, sampling the shipped policy (its critic unused)."""
    logits_fn = make_policy(*load(name, directory)).logits

    def policy(key, obs, mask):
        return jax.random.categorical(key, logits_fn(obs, mask))

    return policy
