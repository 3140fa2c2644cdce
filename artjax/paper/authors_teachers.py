"""The policies the paper's authors shipped, run in JAX from `shared/data/authors-teachers/`.

Each policy is a `NAME.npz` of float32 arrays in torch layouts plus a `NAME.json` that
lists the layers to run (pad, conv, max-pool, dense). Running them in our environments is a
direct check that our observation encoding, mask and dynamics agree with the authors'
(a policy only behaves as trained if they do), and they can serve as ready-made teachers.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

FLOAT_MIN = -3.4028235e38


def default_dir() -> Path:
    """`../shared/data/authors-teachers` next to the checkout (or $ARTJAX_AUTHORS_TEACHERS)."""
    import os

    env = os.environ.get("ARTJAX_AUTHORS_TEACHERS")
    if env:
        return Path(env)
    here = Path(__file__).resolve()
    for parent in here.parents:
        cand = parent / "shared" / "data" / "authors-teachers"
        if cand.is_dir():
            return cand
    return here.parents[3] / "shared" / "data" / "authors-teachers"


def load(name: str, directory: str | Path | None = None) -> tuple[dict, dict]:
    """`(spec, arrays)` of a shipped policy; a clear error when the files are missing."""
    directory = Path(directory) if directory is not None else default_dir()
    spec_path, arr_path = directory / f"{name}.json", directory / f"{name}.npz"
    if not spec_path.exists() or not arr_path.exists():
        known = sorted(p.stem for p in directory.glob("*.json")) if directory.is_dir() else []
        raise FileNotFoundError(
            f"authors' policy {name!r} not found in {directory} "
            f"(known: {', '.join(known) or 'none'}); set ARTJAX_AUTHORS_TEACHERS to the "
            "folder holding NAME.json and NAME.npz"
        )
    spec = json.loads(spec_path.read_text())
    with np.load(arr_path) as data:
        arrays = {k: jnp.asarray(v, dtype=jnp.float32) for k, v in data.items()}
    return spec, arrays


def _run_layers(layers: list[dict], arrays: dict, x: jax.Array) -> jax.Array:
    """Run the JSON layer list on a batch of NCHW inputs (torch semantics)."""
    for layer in layers:
        op = layer["op"]
        if op == "pad":
            (a, b), (c, d) = layer["pad"]
            x = jnp.pad(x, ((0, 0), (0, 0), (a, b), (c, d)))
        elif op == "conv2d":
            w, bias = arrays[layer["weight"]], arrays[layer["bias"]]
            s = layer.get("stride", 1)
            x = jax.lax.conv_general_dilated(
                x, w, (s, s), "VALID", dimension_numbers=("NCHW", "OIHW", "NCHW")
            )
            x = x + bias[None, :, None, None]
            if layer.get("activation") == "relu":
                x = jax.nn.relu(x)
        elif op == "maxpool2d":
            k, s = layer["kernel"], layer["stride"]
            x = jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 1, k, k), (1, 1, s, s), "VALID")
        elif op == "flatten":
            x = x.reshape(x.shape[0], -1)
        elif op == "dense":
            x = x @ arrays[layer["weight"]].T + arrays[layer["bias"]]
            if layer.get("activation") == "relu":
                x = jax.nn.relu(x)
        else:
            raise ValueError(f"unknown layer op {op!r} in authors' policy spec")
    return x


def make_policy(spec: dict, arrays: dict):
    """`apply(obs, mask) -> (logits, value)` for a batch of observations (B, *obs_shape)."""

    def to_input(obs):
        x = obs.astype(jnp.float32)
        if "to_nchw" in spec.get("input", {}):
            x = x.reshape((x.shape[0], *spec["input"]["reshape_hwc"]))
            x = jnp.transpose(x, spec["input"]["to_nchw"])
        return x

    def logits_fn(obs, mask=None):
        logits = _run_layers(spec["policy"], arrays, to_input(obs))
        if mask is not None and spec.get("action_masking", False):
            logits = logits + jnp.maximum(jnp.log(mask.astype(jnp.float32)), FLOAT_MIN)
        return logits

    def apply(obs, mask=None):
        value = _run_layers(spec["value"], arrays, to_input(obs))[:, 0]
        return logits_fn(obs, mask), value

    apply.logits = logits_fn
    return apply


def make_sampler(name: str, directory: str | Path | None = None):
    """`policy(key, obs, mask) -> actions`, sampling the shipped policy (its critic unused)."""
    logits_fn = make_policy(*load(name, directory)).logits

    def policy(key, obs, mask):
        return jax.random.categorical(key, logits_fn(obs, mask))

    return policy
