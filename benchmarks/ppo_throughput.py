"""PPO env-steps/s on USAR: artjax (JAX) vs a CleanRL-style PyTorch PPO, side by side.

SPEC.md's USAR settings (batch 8192 = 64 envs x 128 steps, minibatch 256, 4 epochs) in two
regimes: (b) the compact `objects` network (per-step overheads dominate) and (a) the
authors' 32-64-128 CNN (matrix arithmetic dominates). Each measurement runs in its own
process (so peak RSS is its own); the first update (compilation for JAX) is reported
apart and excluded from steps/s. FLOPs per env step = forward FLOPs x (1 rollout forward
+ 0.5 critic on `final_obs` + 3 x epochs for the update's forward and backward), set
against this machine's float32 matmul peak measured in the same run: the nominal FLOPs
(convolutions counted as direct ones) and, for the JAX side, the products it executes
(fewer: the authors' CNN's last layer runs by Winograd's F(3x3, 2x2), `artjax.winograd`).

    python benchmarks/ppo_throughput.py                  # both regimes
    python benchmarks/ppo_throughput.py --regimes objects --updates 4
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def matmul_peak(n: int = 2048, repeats: int = 5) -> float:
    import jax
    import jax.numpy as jnp

    a = jnp.ones((n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(a).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best


def add_flop_rates(row: dict, peak: float) -> None:
    """The row's FLOP/s against the matmul peak: `fraction_of_matmul_peak` from the
    network's nominal FLOPs (convolutions counted as direct ones, the same for both
    sides), `..._executed` from the products actually run (fewer where a layer runs by
    Winograd's algorithm; torch runs direct convolutions)."""
    steps = row["flops_per_step_factor"] * row["steps_per_s"]
    row["achieved_flops_per_s"] = row["flops_forward"] * steps
    row["fraction_of_matmul_peak"] = row["achieved_flops_per_s"] / peak
    executed = row.get("flops_forward_executed", row["flops_forward"])
    row["fraction_of_matmul_peak_executed"] = executed * steps / peak


def network_config(network: str):
    """The benchmark's network of a regime: `objects`, regime (b), is the USAR preset's
    compact default (its hidden sizes included, so the benchmark follows the default);
    `authors_cnn`, regime (a), the paper's CNN straight into the output layers."""
    from artjax import config as C

    if network == "objects":
        return C.preset("usar").ppo.network
    return C.NetworkConfig(kind=network, hidden=())


def one_jax(network: str, seeds: int, updates: int, devices: int = 1) -> dict:
    """`seeds` seeds vmapped; with `devices` > 1 the seed axis is split over that many
    (host) devices, padded to a multiple of them; steps/s counts the real seeds only."""
    import jax
    import jax.numpy as jnp

    import envs
    from artjax import config as C
    from artjax import parallel
    from artjax.networks import count_flops
    from artjax.train import make_train

    cfg = C.preset("usar")
    net = network_config(network)
    cfg = C.validate(replace(cfg, seeds=seeds, chunk_updates=1, ppo=replace(cfg.ppo, network=net)))
    env = envs.make("usar")
    trainer = make_train(env, cfg)
    total = parallel.padded_seeds(seeds, devices)
    keys = parallel.shard(jnp.stack([jax.random.PRNGKey(s) for s in range(total)]), devices)
    state = parallel.jit_over_seeds(jax.vmap(trainer.init), devices)(keys)
    chunk = parallel.jit_over_seeds(jax.vmap(trainer.run_chunk), devices)
    t0 = time.perf_counter()
    state, m = chunk(state)
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    times = []
    for _ in range(updates):
        t0 = time.perf_counter()
        state, m = chunk(state)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    times.sort()
    per_update = times[len(times) // 2]
    return {"impl": "jax" if devices == 1 else f"jax, {devices} devices", "network": network,
            "seeds": seeds, "devices": devices, "padded_seeds": total,
            "steps_per_s": seeds * cfg.ppo.batch_size / per_update,
            "batch_size": cfg.ppo.batch_size,
            "first_update_s": first, "update_s": times,
            "flops_forward": count_flops(net, env.observation_shape, env.num_actions),
            "flops_forward_executed": count_flops(net, env.observation_shape, env.num_actions,
                                                  executed=True),
            "conv_algorithm": net.conv_algorithm, "hidden": list(net.hidden),
            "flops_per_step_factor": 1.5 + 3 * cfg.ppo.num_epochs}


def one_torch(network: str, updates: int) -> dict:
    import torch

    from artjax.networks import count_flops
    from benchmarks.peers import ppo_torch

    torch.set_num_threads(2)
    net = network_config(network)
    out = ppo_torch.run(network, updates=updates + 1, hidden=net.hidden)
    return {"impl": f"torch {torch.__version__}", "network": network, "seeds": 1,
            "steps_per_s": out["steps_per_s"], "first_update_s": None,
            "update_s": out["update_s"], "flops_forward": count_flops(net, (17, 17, 3), 7),
            "hidden": list(net.hidden), "flops_per_step_factor": 1 + 3 * 4}


def pinned(network: str, seeds: int, processes: int, updates: int) -> dict:
    """The seeds split over `processes` JAX processes run at once, each pinned to a core
    of its own before JAX starts (XLA sizes its thread pool from the affinity mask, so
    each runs single-threaded), their `one_jax` rows combined. On this 2-core machine one
    pinned process ran a 1-seed `objects` update 1.3x faster than XLA's two threads did
    (81.6 vs 106 ms); whether that makes two pinned processes beat host devices in one
    process is what this row measures.
    Steps/s is the job's: all seeds' steps per update over the slowest process's update
    time (a process with fewer seeds finishes earlier and then idles its core; the sum of
    the processes' rates would overstate an uneven split). First update and peak RSS:
    their maxima."""
    cores = sorted(os.sched_getaffinity(0))
    if processes > len(cores):
        raise ValueError(f"--processes {processes}: only {len(cores)} cores to pin them to")
    shares = [seeds // processes + (i < seeds % processes) for i in range(processes)]
    procs = []
    for i, share in enumerate(s for s in shares if s):
        cmd = [sys.executable, __file__, "--one", "jax", "--network", network,
               "--seeds", str(share), "--updates", str(updates)]
        procs.append(subprocess.Popen(
            cmd, stdout=subprocess.PIPE, text=True,
            preexec_fn=lambda core=cores[i]: os.sched_setaffinity(0, {core})))
    rows = []
    for proc in procs:
        out, _ = proc.communicate()
        if proc.returncode:
            raise RuntimeError(f"a pinned process exited {proc.returncode}")
        rows.append(json.loads(out.strip().splitlines()[-1]))
    batch = rows[0]["batch_size"]
    slowest = max(r["seeds"] * batch / r["steps_per_s"] for r in rows)  # its update's time
    return {**rows[0], "impl": f"jax, {len(rows)} pinned processes", "seeds": seeds,
            "devices": 1, "processes": len(rows), "shares": [r["seeds"] for r in rows],
            "steps_per_s": seeds * batch / slowest,
            "steps_per_s_summed": sum(r["steps_per_s"] for r in rows),
            "first_update_s": max(r["first_update_s"] for r in rows),
            "update_s": [r["update_s"] for r in rows],
            "peak_rss_mb": max(r["peak_rss_mb"] for r in rows)}


def measure(args) -> dict:
    if args.one == "pinned":
        return pinned(args.network, args.seeds, args.processes, args.updates)
    if args.one == "jax":
        row = one_jax(args.network, args.seeds, args.updates, args.devices)
    elif args.one == "torch":
        row = one_torch(args.network, args.updates)
    else:
        row = {"impl": "matmul", "flops_per_s": matmul_peak()}
    row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--regimes", default="objects,authors_cnn")
    ap.add_argument("--updates", type=int, default=3, help="timed updates per measurement")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--one", choices=("jax", "pinned", "torch", "matmul"),
                    help=argparse.SUPPRESS)
    ap.add_argument("--processes", type=int, default=2, help=argparse.SUPPRESS)
    ap.add_argument("--network", default="objects", help=argparse.SUPPRESS)
    ap.add_argument("--seeds", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--devices", type=int, default=1, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(measure(args)))
        return

    def sub(*extra, devices=1):
        from artjax import parallel

        env = dict(os.environ)
        if devices > 1:  # host devices exist only if XLA hears of them before it starts
            env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {parallel.FLAG}={devices}".strip()
        cmd = [sys.executable, __file__, *extra, "--devices", str(devices)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env).stdout
        return json.loads(out.strip().splitlines()[-1])

    peak = sub("--one", "matmul")["flops_per_s"]
    print(f"float32 matmul peak: {peak / 1e9:.1f} GFLOP/s (read again after the rows)")
    rows = []
    for network in args.regimes.split(","):
        # (impl, seeds, devices): the 5 seeds vmapped on one device, split over 2 host
        # devices (this machine's 2 cores; padded to 6), and one seed per host device
        # (XLA runs the 5 device programs on its threads: small per-seed matmuls instead
        # of batched ones, which XLA:CPU runs no faster per element).
        # The last row: the seeds over 2 processes pinned to a core each (`pinned`), where
        # there are 2 cores.
        plan = [("torch", 1, 1), ("jax", 1, 1)]
        plan += ([("jax", 5, 1), ("jax", 5, 2), ("jax", 5, 5), ("pinned", 5, 1)]
                 if network == "objects" else [("jax", 2, 2), ("pinned", 2, 1)])
        if len(os.sched_getaffinity(0)) < 2:
            plan = [p for p in plan if p[0] != "pinned"]
        updates = args.updates
        base = None
        for impl, seeds, devices in plan:
            row = sub("--one", impl, "--network", network, "--seeds", str(seeds),
                      "--updates", str(updates), devices=devices)
            add_flop_rates(row, peak)  # against the first reading, for the printout
            if impl == "torch":
                base = row["steps_per_s"]
            row["ratio_vs_torch"] = row["steps_per_s"] / base if base else None
            rows.append(row)
            print(f"{network:>11} {row['impl']:>18} seeds {seeds}: {row['steps_per_s']:>9,.0f} "
                  f"steps/s, {row['ratio_vs_torch']:.1f}x torch, "
                  f"{100 * row['fraction_of_matmul_peak']:.1f}% of matmul peak, "
                  f"first update {row['first_update_s'] or 0:.1f} s, "
                  f"peak RSS {row['peak_rss_mb']:.0f} MB", flush=True)
    # The higher of two readings: one taken in a slow spell of a shared machine would
    # overstate every row's share of the peak (suite.py does the same).
    after = sub("--one", "matmul")["flops_per_s"]
    peak = max(peak, after)
    print(f"float32 matmul peak after the rows: {after / 1e9:.1f} GFLOP/s; "
          f"{peak / 1e9:.1f} used in --json")
    for row in rows:
        add_flop_rates(row, peak)
    if args.json:
        args.json.write_text(json.dumps({"matmul_peak": peak, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
