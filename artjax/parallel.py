"""Seeds sharded over devices with `jax.sharding`: one `Mesh` axis "seed", the leading
(vmapped) axis of every state leaf split over it. No `pmap` plumbing: the same jitted
`vmap(run_chunk)` runs, XLA partitions it, and since seeds never interact each device runs
its share on its own.

On a CPU the devices are host threads: `configure_host_devices(n)` makes XLA expose `n` CPU
devices (`--xla_force_host_platform_device_count`), which must happen before JAX starts its
backend; on 2 cores, 2 devices let two groups of seeds run at once instead of one XLA
thread doing all of them. A seed count that the devices do not divide is padded with extra
seeds (numbers after the run's last), computed and then dropped: every real seed's
computation is its own, so padding changes none of their results.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

FLAG = "--xla_force_host_platform_device_count"


def configure_host_devices(n: int) -> None:
    """Ask XLA for `n` CPU devices. Call before anything initialises JAX's backend (a
    no-op when the flag is already set; an error if the backend already started with
    fewer devices)."""
    if n <= 1:
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FLAG}={n}".strip()


def check_devices(n: int) -> list:
    """The first `n` devices, or a clear error saying how to get them."""
    have = jax.devices()
    if n > len(have):
        hint = (f"on the CPU start with XLA_FLAGS={FLAG}={n} (the CLI's --devices does it)"
                if have[0].platform == "cpu" else "use fewer devices")
        raise ValueError(f"devices: {n} asked for, {len(have)} available; {hint}")
    return have[:n]


def padded_seeds(seeds: int, devices: int) -> int:
    """The smallest multiple of `devices` holding `seeds`."""
    return -(-seeds // devices) * devices


def seed_sharding(devices: int) -> NamedSharding:
    """Leading axis split over the first `devices` devices."""
    mesh = Mesh(np.array(check_devices(devices)), ("seed",))
    return NamedSharding(mesh, PartitionSpec("seed"))


def shard(tree, devices: int):
    """Place a seed-stacked pytree with its leading axis split over the devices."""
    if devices <= 1:
        return tree
    return jax.device_put(tree, seed_sharding(devices))


def jit_over_seeds(fn, devices: int):
    """`jax.jit(fn)` whose inputs and outputs (seed-stacked pytrees) are split over
    `devices` devices along their leading axis (plain `jax.jit` for one device)."""
    if devices <= 1:
        return jax.jit(fn)
    sh = seed_sharding(devices)
    return jax.jit(fn, in_shardings=sh, out_shardings=sh)


def pad(tree, total: int):
    """Extend every leaf's leading axis to `total` by repeating its last entry."""
    def one(x):
        n = x.shape[0]
        if n >= total:
            return x
        return np.concatenate([np.asarray(x), np.repeat(np.asarray(x)[-1:], total - n, 0)])

    return jax.tree.map(one, tree)


def trim(tree, n: int):
    """The first `n` entries of every leaf's leading axis (the real seeds)."""
    return jax.tree.map(lambda x: x[:n], tree)
