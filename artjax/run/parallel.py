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
    """The first `n` of this process's devices, or a clear error saying how to get them."""
    have = jax.local_devices()
    if n > len(have):
        hint = (f"on the CPU start with XLA_FLAGS={FLAG}={n} (the CLI's --devices does it)"
                if have[0].platform == "cpu" else "use fewer devices")
        raise ValueError(f"devices: {n} asked for, {len(have)} available; {hint}")
    return have[:n]


def padded_seeds(seeds: int, devices: int) -> int:
    """The smallest multiple of `devices` holding `seeds`."""
    return -(-seeds // devices) * devices


def _seed_mesh(devices: int) -> Mesh:
    return Mesh(np.array(check_devices(devices)), ("seed",))


def seed_sharding(devices: int) -> NamedSharding:
    """Leading axis split over the first `devices` devices."""
    return NamedSharding(_seed_mesh(devices), PartitionSpec("seed"))


def shard(tree, devices: int):
    """Place a seed-stacked pytree with its leading axis split over the devices."""
    if devices <= 1:
        return tree
    return jax.device_put(tree, seed_sharding(devices))


def replicated_sharding(devices: int) -> NamedSharding:
    """A whole copy on each of the first `devices` devices (what every seed shares)."""
    return NamedSharding(_seed_mesh(devices), PartitionSpec())


def jit_over_seeds(fn, devices: int, split: tuple[bool, ...] | None = None):
    """`jax.jit(fn)` whose inputs and outputs (seed-stacked pytrees) are split over
    `devices` devices along their leading axis (plain `jax.jit` for one device). `split`
    says per positional argument whether it is seed-stacked (split) or shared by every
    seed (replicated, e.g. a task's params); None: all of them split."""
    if devices <= 1:
        return jax.jit(fn)
    sh = seed_sharding(devices)
    if split is None:
        return jax.jit(fn, in_shardings=sh, out_shardings=sh)
    rep = replicated_sharding(devices)
    return jax.jit(fn, in_shardings=tuple(sh if s else rep for s in split), out_shardings=sh)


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


# --- several processes (hosts) -------------------------------------------------------------
# Seeds never interact, so hosts need no collectives in the training loop: each process
# trains its own slice of the members on its local devices (sharded as above) and writes its
# own files; `jax.distributed` gives the processes their identity and a barrier, after which
# process 0 merges the metric files. A slow host therefore never stalls a fast one mid-run.
ENV_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def init_distributed(coordinator: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None) -> bool:
    """Join a multi-process run through `jax.distributed.initialize`, configured by the
    arguments or else the environment variables JAX_COORDINATOR_ADDRESS (host:port of
    process 0), JAX_NUM_PROCESSES and JAX_PROCESS_ID. Nothing set (or one process): a
    no-op, returns False. Call before any other JAX work."""
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    if num_processes is None and os.environ.get("JAX_NUM_PROCESSES"):
        num_processes = int(os.environ["JAX_NUM_PROCESSES"])
    if process_id is None and os.environ.get("JAX_PROCESS_ID"):
        process_id = int(os.environ["JAX_PROCESS_ID"])
    if coordinator is None and num_processes in (None, 1):
        return False
    missing = [n for n, v in zip(("--coordinator (JAX_COORDINATOR_ADDRESS)",
                                  "--num-processes (JAX_NUM_PROCESSES)",
                                  "--process-id (JAX_PROCESS_ID)"),
                                 (coordinator, num_processes, process_id), strict=True)
               if v is None]
    if missing:
        raise ValueError(f"a multi-process run needs {', '.join(missing)}; give all three")
    if not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id: {process_id} must be in [0, {num_processes})")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)
    return True


def processes() -> tuple[int, int]:
    """(this process's index, the number of processes)."""
    return jax.process_index(), jax.process_count()


def member_slice(members: int, devices: int, layout: tuple[int, int] | None = None):
    """`(start, size)`: the members (of `members`, padded at the end) that this process
    trains: an equal share per process, a multiple of its `devices`. One process: all of
    them, padded to the devices."""
    index, count = layout or processes()
    size = padded_seeds(-(-members // count), devices)
    return index * size, size


BARRIER_TIMEOUT_S = 7 * 24 * 3600


def barrier(name: str, timeout_s: int = BARRIER_TIMEOUT_S) -> None:
    """Wait until every process gets here (a no-op for one process). Processes finish
    their shares minutes apart, so this waits on the coordination service (no device
    collective, whose set-up times out after 30 s)."""
    if jax.process_count() <= 1:
        return
    from jax._src import distributed

    client = getattr(distributed.global_state, "client", None)
    if client is not None and hasattr(client, "wait_at_barrier"):
        client.wait_at_barrier(name, timeout_in_ms=timeout_s * 1000)
    else:  # another JAX: the public barrier (a device collective)
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
