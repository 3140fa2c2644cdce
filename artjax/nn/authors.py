"""The authors' shipped networks as flax modules with exactly their forward passes: their
actor-critic policies (`AuthorsActorCritic`, a trainable teacher) and their reward models
(`AuthorsRewardNet`, ART's M), each built from the layer list of its JSON spec
(`artjax.authors_files`) and loaded from its arrays (`policy_params`, `reward_params`).

Their tensors are in torch layouts (conv OIHW on NCHW inputs, dense (out, in)); the
modules keep those layouts so the shipped arrays are the parameters as they are."""

from __future__ import annotations

import json
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from artjax import authors_files
from artjax.config import NetworkConfig
from artjax.nn.networks import ActorCritic

FLOAT_MIN = -3.4028235e38  # the authors' floor of log(mask) for masked actions


def _conv(x: jax.Array, w: jax.Array, b: jax.Array, stride: int = 1) -> jax.Array:
    y = jax.lax.conv_general_dilated(x, w, (stride, stride), "VALID",
                                     dimension_numbers=("NCHW", "OIHW", "NCHW"))
    return y + b[None, :, None, None]


def _maxpool(x: jax.Array, k: int, s: int) -> jax.Array:
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 1, k, k), (1, 1, s, s), "VALID")


def _dense(layer: dict, arrays: dict, x: jax.Array) -> jax.Array:
    x = x @ arrays[layer["weight"]].T + arrays[layer["bias"]]
    return jax.nn.relu(x) if layer.get("activation") == "relu" else x


def run_policy_layers(layers: list[dict], arrays: dict, x: jax.Array) -> jax.Array:
    """A policy spec's layer list (pad, conv2d, maxpool2d, flatten, dense) on NCHW inputs."""
    for layer in layers:
        op = layer["op"]
        if op == "pad":
            (a, b), (c, d) = layer["pad"]
            x = jnp.pad(x, ((0, 0), (0, 0), (a, b), (c, d)))
        elif op == "conv2d":
            x = _conv(x, arrays[layer["weight"]], arrays[layer["bias"]], layer.get("stride", 1))
            if layer.get("activation") == "relu":
                x = jax.nn.relu(x)
        elif op == "maxpool2d":
            x = _maxpool(x, layer["kernel"], layer["stride"])
        elif op == "flatten":
            x = x.reshape(x.shape[0], -1)
        elif op == "dense":
            x = _dense(layer, arrays, x)
        else:
            raise ValueError(f"unknown layer op {op!r} in an authors' policy spec")
    return x


def _conv_nhwc(x: jax.Array, w: jax.Array, b: jax.Array) -> jax.Array:
    """A k x k, stride-1, VALID convolution of NHWC `x` with an OIHW kernel as one 2-D
    product of the k^2 shifted views (im2col): XLA:CPU runs small convolutions far below
    its matrix-product speed (the same reason as `cpu_kernels.Conv2x2`)."""
    k = w.shape[-1]
    *lead, h, wd, c = x.shape
    views = [x[..., i:h - k + 1 + i, j:wd - k + 1 + j, :] for i in range(k) for j in range(k)]
    patches = jnp.concatenate(views, axis=-1) if len(views) > 1 else views[0]
    kernel = jnp.transpose(w, (2, 3, 1, 0)).reshape(k * k * c, w.shape[0])
    out = patches.reshape(-1, k * k * c) @ kernel
    return out.reshape((*patches.shape[:-1], w.shape[0])) + b


def run_policy_layers_nhwc(layers: list[dict], arrays: dict, x: jax.Array) -> jax.Array:
    """`run_policy_layers` on NHWC inputs (the policy's NCHW input transposed back), with
    the convolutions as im2col products and the flatten in torch's CHW order: the same
    function up to float32 rounding, at matrix-product speed on the CPU."""
    for layer in layers:
        op = layer["op"]
        if op == "pad":
            (a, b), (c, d) = layer["pad"]
            x = jnp.pad(x, ((0, 0), (a, b), (c, d), (0, 0)))
        elif op == "conv2d":
            if layer.get("stride", 1) != 1:
                raise ValueError("the NHWC path runs stride-1 convolutions only")
            x = _conv_nhwc(x, arrays[layer["weight"]], arrays[layer["bias"]])
            if layer.get("activation") == "relu":
                x = jax.nn.relu(x)
        elif op == "maxpool2d":
            k, s = layer["kernel"], layer["stride"]
            if k != s:
                raise ValueError("the NHWC path pools non-overlapping windows only")
            n, h, w, c = x.shape
            x = x[:, : h // k * k, : w // k * k, :].reshape(n, h // k, k, w // k, k, c)
            x = x.max(axis=(2, 4))
        elif op == "flatten":
            x = jnp.transpose(x, (0, 3, 1, 2)).reshape(x.shape[0], -1)  # torch's CHW order
        elif op == "dense":
            x = _dense(layer, arrays, x)
        else:
            raise ValueError(f"unknown layer op {op!r} in an authors' policy spec")
    return x


def policy_input(spec: dict, obs: jax.Array) -> jax.Array:
    """A batch of our observations (B, *obs_shape) as the policy's NCHW float input."""
    x = obs.astype(jnp.float32)
    if "to_nchw" in spec.get("input", {}):
        x = x.reshape((x.shape[0], *spec["input"]["reshape_hwc"]))
        x = jnp.transpose(x, spec["input"]["to_nchw"])
    return x


def _declare(module: nn.Module, shapes: dict[str, tuple[int, ...]]) -> dict:
    return {k: module.param(k, nn.initializers.zeros_init(), shape)
            for k, shape in sorted(shapes.items())}


class _PolicyTower(nn.Module):
    """One of the authors' towers (`layers`, reading arrays of `prefix`) on observations
    with `obs_rank` trailing dims."""

    spec_json: str
    tower: str  # "policy" or "value"
    obs_rank: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        spec = json.loads(self.spec_json)
        prefix = "pi_" if self.tower == "policy" else "vf_"
        shapes = {k: tuple(v["shape"]) for k, v in spec["arrays"].items() if k.startswith(prefix)}
        arrays = _declare(self, shapes)
        lead = x.shape[: x.ndim - self.obs_rank]
        flat = x.reshape((-1, *x.shape[x.ndim - self.obs_rank:]))
        nchw = policy_input(spec, flat)
        y = run_policy_layers_nhwc(spec[self.tower], arrays, jnp.transpose(nchw, (0, 2, 3, 1)))
        return y.reshape((*lead, y.shape[-1]))


class AuthorsActorCritic(ActorCritic):
    """An authors' shipped policy as an `ActorCritic`: `(logits, value)` with their exact
    forward, parameters `{"actor": pi_*, "critic": vf_*}` (fine-tunable like ours). Masked
    actions get the -1e9 logit of our networks where the spec masks (the same
    probabilities as their log-mask floor); a spec without masking ignores the mask, as
    the authors' env turned an illegal move into a stop."""

    spec_json: str = "{}"

    def setup(self):
        self.actor = _PolicyTower(self.spec_json, "policy", self.obs_rank)
        self.critic = _PolicyTower(self.spec_json, "value", self.obs_rank)

    def from_features(self, x: jax.Array, mask: jax.Array | None = None):
        if not json.loads(self.spec_json).get("action_masking", False):
            mask = None
        return super().from_features(x, mask)


def authors_policy(name: str, obs_rank: int,
                   directory=None) -> tuple[AuthorsActorCritic, Any, dict]:
    """`(network, params, spec)` of a shipped policy, ready to act and to be fine-tuned."""
    spec, arrays = authors_files.load(name, authors_files.TEACHERS, directory)
    net = AuthorsActorCritic(NetworkConfig(kind="mlp", one_hot=False),
                             int(spec["arrays"][_head(spec)]["shape"][0]), obs_rank,
                             spec_json=json.dumps(spec, sort_keys=True))
    params = {"params": {
        "actor": {k: jnp.asarray(v) for k, v in arrays.items() if k.startswith("pi_")},
        "critic": {k: jnp.asarray(v) for k, v in arrays.items() if k.startswith("vf_")},
    }}
    return net, params, spec


def _head(spec: dict) -> str:
    """The policy's output layer's weight (its first dimension is the number of actions)."""
    return [layer["weight"] for layer in spec["policy"] if layer["op"] == "dense"][-1]


# --- reward models -------------------------------------------------------------------------
def _param_name(torch_name: str) -> str:
    return torch_name.replace(".", "_")


def run_reward_layers(layers: list[dict], arrays: dict, obs: jax.Array,
                      action: jax.Array) -> jax.Array:
    """A reward-model spec's layer list on a batch: the grid models read NCHW inputs (the
    env's [x, y, c] observation transposed to (c, x, y)), the feature models the flat
    features; `concat` joins relu(action_embed[action])."""
    x = obs.astype(jnp.float32)
    for layer in layers:
        op = layer["op"]
        w = arrays.get(_param_name(layer.get("weight", "")))
        b = arrays.get(_param_name(layer.get("bias", "")))
        if op == "input":
            x = jnp.transpose(x, (0, 3, 1, 2)) if x.ndim == 4 else x.reshape(x.shape[0], -1)
        elif op == "conv2d":
            x = _conv(x, w, b, layer.get("stride", 1))
        elif op == "relu":
            x = jax.nn.relu(x)
        elif op == "maxpool2d":
            x = _maxpool(x, layer["kernel"], layer["stride"])
        elif op == "sum_over_positions":
            x = x.sum(axis=(2, 3))
        elif op == "concat":
            embed = arrays[_param_name(layer["with"].split("[")[0].split("(")[-1])]
            x = jnp.concatenate([x, jax.nn.relu(embed[action])], axis=-1)
        elif op == "dense":
            x = x @ w.T + b
        else:
            raise ValueError(f"unknown layer op {op!r} in an authors' reward-model spec")
    return x[..., 0]


class AuthorsRewardNet(nn.Module):
    """An authors' shipped reward model M(s, a) with their exact forward; called as our
    `RewardNet` is, `(obs, action) -> reward` over any leading batch dims."""

    spec_json: str
    obs_rank: int

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        spec = json.loads(self.spec_json)
        arrays = _declare(self, {_param_name(k): tuple(v) for k, v in spec["arrays"].items()})
        lead = obs.shape[: obs.ndim - self.obs_rank]
        flat_obs = obs.reshape((-1, *obs.shape[obs.ndim - self.obs_rank:]))
        out = run_reward_layers(spec["layers"], arrays, flat_obs, action.reshape(-1))
        return out.reshape(lead)


def authors_reward_model(name: str, obs_rank: int,
                         directory=None) -> tuple[AuthorsRewardNet, Any, dict]:
    """`(network, params, spec)` of a shipped reward model."""
    spec, arrays = authors_files.load(name, authors_files.REWARD_MODELS, directory)
    net = AuthorsRewardNet(json.dumps(spec, sort_keys=True), obs_rank)
    params = {"params": {_param_name(k): jnp.asarray(np.asarray(v)) for k, v in arrays.items()}}
    return net, params, spec
