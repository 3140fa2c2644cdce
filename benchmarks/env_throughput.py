"""Environment steps per second: the JAX envs vs their peers, side by side.

Peers: a plain NumPy + gymnasium USAR for `usar`, and Jumanji's PacMan-v1 (the nearest JAX
Pac-Man; `benchmarks/peers/jumanji_pacman.py`, the `bench` extra) for `pacman`.

Each env runs `--steps` steps of uniformly random legal actions at each batch size, inside
one jitted `lax.scan` over a `vmap` of `env.step` (auto-reset included). Compile time is
reported separately; throughput is the median of `--repeats` timed runs. The peer is
`benchmarks/peers/usar_numpy.py` in gymnasium's SyncVectorEnv, timed the same way, side by
side in the same process.

    python benchmarks/env_throughput.py                 # all envs, 64..4096
    python benchmarks/env_throughput.py --envs pacman   # ours vs Jumanji's PacMan
    python benchmarks/env_throughput.py --envs usar --sizes 1024 --markdown
    python benchmarks/env_throughput.py --devices 2     # also the env axis over both cores

With `--devices N` every JAX row is timed twice: on one device, and with the env axis
sharded over N host devices (`jax.sharding`; the step then runs on N cores). The NumPy
peer and Jumanji run as they are (one core; a NumPy vector env has no second core to use).

One device is not one core: XLA's CPU thread pool has a thread per usable core and splits
a step's large loops over them (on this 2-core machine USAR at 4096 envs ran 1.4x faster on
one device with both cores usable than pinned to one; at 1024 envs about the same).
`--pin-core` pins the process to one core before JAX starts (XLA sizes its pool from the
affinity mask), so every row is a one-core measurement, as the NumPy peer's is.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path


def _devices_in(argv) -> int:
    """`--devices N` from the command line, read before JAX starts (host devices are
    fixed when its CPU backend starts)."""
    for i, a in enumerate(argv):
        if a == "--devices" and i + 1 < len(argv):
            return int(argv[i + 1])
        if a.startswith("--devices="):
            return int(a.split("=", 1)[1])
    return 1


PINNED = False
if __name__ == "__main__" and "--pin-core" in sys.argv:
    if _devices_in(sys.argv) > 1:
        raise SystemExit("--pin-core runs on one core: it cannot shard over --devices")
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # before JAX sizes its pool
    PINNED = True

if __name__ == "__main__" and _devices_in(sys.argv) > 1:
    _flag = "--xla_force_host_platform_device_count"  # artjax.run.parallel.FLAG
    os.environ["XLA_FLAGS"] = (f"{os.environ.get('XLA_FLAGS', '')} "
                               f"{_flag}={_devices_in(sys.argv)}").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402
from benchmarks.machine_info import cpu_model  # noqa: E402
from benchmarks.peers import jumanji_pacman  # noqa: E402


def _checksum(x: jax.Array) -> jax.Array:
    """A reduction of every element, so XLA must compute them all (a float32 sum: about
    0.05 ms per 1024 USAR observations here, an int32 one three times that)."""
    return x.astype(jnp.float32).sum()


def jax_runner(env, params, num_envs: int, num_steps: int, devices: int = 1):
    """A jitted `key -> total reward` playing random legal actions for num_steps; with
    `devices` > 1 the env axis is sharded over that many (host) devices, so the step runs
    on as many cores."""
    shard = None
    if devices > 1:
        mesh = Mesh(np.array(jax.devices()[:devices]), ("envs",))
        sharding = NamedSharding(mesh, PartitionSpec("envs"))

        def shard(tree):
            return jax.lax.with_sharding_constraint(tree, sharding)

    def body(carry, key):
        state, mask, total = carry
        k_act, k_env = jax.random.split(key)
        action = jax.random.categorical(k_act, jnp.where(mask, 0.0, -jnp.inf))
        obs, state, reward, _, _, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(k_env, num_envs), state, action, params
        )
        # The observations and final_obs are read (a learner would), so XLA cannot drop
        # the work of computing them; the peers compute theirs too.
        seen = _checksum(obs) + _checksum(info["final_obs"])
        return (state, info["action_mask"], total + reward.sum() + 0.0 * seen), None

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, num_envs), params)
        mask = jax.vmap(env.action_mask, in_axes=(0, None))(state, params)
        if shard is not None:
            state, mask = shard((state, mask))
        (_, _, total), _ = jax.lax.scan(
            body, (state, mask, jnp.float32(0)), jax.random.split(k1, num_steps)
        )
        return total

    return run


def time_jax(env_name: str, num_envs: int, num_steps: int, repeats: int,
             devices: int = 1) -> dict:
    env = envs.make(env_name)
    run = jax_runner(env, env.default_params, num_envs, num_steps, devices)
    return {"impl": "jax", "env": env_name, "devices": devices,
            **_time_jitted(run, num_envs, num_steps, repeats)}


def time_jumanji(num_envs: int, num_steps: int, repeats: int) -> dict:
    run = jumanji_pacman.runner(num_envs, num_steps)
    return {
        "impl": "jumanji",
        "env": "PacMan-v1",
        **_time_jitted(run, num_envs, num_steps, repeats),
    }


def _time_jitted(run, num_envs: int, num_steps: int, repeats: int) -> dict:
    """Compile once (timed), then the median of `repeats` runs with fresh keys."""
    t0 = time.perf_counter()
    run(jax.random.key(0)).block_until_ready()
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        run(jax.random.key(i + 1)).block_until_ready()
        times.append(time.perf_counter() - t0)
    return {
        "num_envs": num_envs,
        "steps_per_s": num_envs * num_steps / statistics.median(times),
        "compile_s": compile_s,
    }


def time_numpy(num_envs: int, num_steps: int, repeats: int) -> dict:
    # imported here: the peer is a gymnasium VectorEnv, and `jax_runner` (which
    # scale_throughput.py borrows on GPU images without gymnasium) needs none of it
    from benchmarks.peers.usar_numpy import make_vector

    venv = make_vector(num_envs, seed=0)
    rng = np.random.default_rng(0)
    _, info = venv.reset(seed=0)
    mask = info["action_mask"]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(num_steps):
            actions = np.argmax(rng.random(mask.shape) * mask, axis=1)
            _, _, _, _, info = venv.step(actions)
            mask = info["action_mask"]
        times.append(time.perf_counter() - t0)
    venv.close()
    return {
        "impl": "numpy+gymnasium",
        "env": "usar",
        "num_envs": num_envs,
        "steps_per_s": num_envs * num_steps / statistics.median(times),
        "compile_s": 0.0,
    }


def machine() -> str:
    cpu = cpu_model()
    return (
        f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"jax {jax.__version__}, numpy {np.__version__}, backend {jax.default_backend()}"
    )


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", default="usar,usar10,navigation,pacman")
    ap.add_argument("--sizes", default="64,256,1024,4096")
    ap.add_argument("--steps", type=int, default=200, help="steps per timed run (JAX)")
    ap.add_argument("--peer-steps", type=int, default=20, help="steps per timed run (NumPy)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, help="also write the rows here")
    ap.add_argument("--devices", type=int, default=1,
                    help="also time every JAX env with its env axis sharded over this many "
                         "host devices (one per core; the peers use one core)")
    ap.add_argument("--pin-core", action="store_true",
                    help="run on one core (the process pinned before JAX starts): every row "
                         "a one-core measurement, as the peers' are")
    args = ap.parse_args(argv)
    if args.pin_core and not PINNED:
        raise SystemExit("--pin-core must be given on the command line (the pinning happens "
                         "before JAX starts)")
    cores = len(os.sched_getaffinity(0))
    sizes = [int(s) for s in args.sizes.split(",")]
    if args.devices > len(jax.devices()):
        raise SystemExit(f"--devices {args.devices}: JAX sees {len(jax.devices())} device(s); "
                         "pass --devices on the command line (it sets the host device count "
                         "before JAX starts)")
    rows = []
    print(f"machine: {machine()}")
    print(f"{'impl':>16} {'env':>11} {'envs':>6} {'steps/s':>12} {'compile s':>10} {'ratio':>9}")
    for n in sizes:
        peer = None
        if "usar" in args.envs.split(","):
            peer = time_numpy(n, args.peer_steps, args.repeats)
            rows.append(peer)
            print(f"{peer['impl']:>16} {'usar':>11} {n:>6} {peer['steps_per_s']:>12,.0f}")
        for name in args.envs.split(","):
            row = time_jax(name, n, args.steps, args.repeats)
            ratio = ""
            if peer is not None and name == "usar":
                row["ratio_vs_numpy"] = row["steps_per_s"] / peer["steps_per_s"]
                ratio = f"{row['ratio_vs_numpy']:.1f}x numpy"
            if name == "pacman" and jumanji_pacman.available():
                jum = time_jumanji(n, args.steps, args.repeats)
                rows.append(jum)
                print(
                    f"{'jumanji':>16} {'PacMan-v1':>11} {n:>6} {jum['steps_per_s']:>12,.0f} "
                    f"{jum['compile_s']:>10.2f}"
                )
                row["ratio_vs_jumanji"] = row["steps_per_s"] / jum["steps_per_s"]
                ratio = f"{row['ratio_vs_jumanji']:.1f}x jumanji"
            elif name == "pacman":
                print("(jumanji not installed: pip install -e '.[bench]' for the Pacman peer)")
            rows.append(row)
            print(
                f"{'jax':>16} {name:>11} {n:>6} {row['steps_per_s']:>12,.0f} "
                f"{row['compile_s']:>10.2f} {ratio:>9}"
            )
            if args.devices > 1 and n % args.devices == 0:
                wide = time_jax(name, n, args.steps, args.repeats, args.devices)
                if "ratio_vs_numpy" in row:  # (Jumanji, JAX too, could shard as well)
                    wide["ratio_vs_numpy"] = wide["steps_per_s"] / peer["steps_per_s"]
                rows.append(wide)
                print(f"{'jax, ' + str(args.devices) + ' devices':>16} {name:>11} {n:>6} "
                      f"{wide['steps_per_s']:>12,.0f} {wide['compile_s']:>10.2f}")
    for r in rows:  # the cores the process could use (the peers use one of them)
        r["cores"] = cores
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main()
