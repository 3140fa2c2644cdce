"""PPO env-steps/s on USAR: artjax (JAX) vs a CleanRL-style PyTorch PPO, side by side.

SPEC.md's USAR settings (batch 8192 = 64 envs x 128 steps, minibatch 256, 4 epochs) in two
regimes: (b) the compact `objects` network (per-step overheads dominate) and (a) the
authors' 32-64-128 CNN (matrix arithmetic dominates). Each measurement runs in its own
process (so peak RSS is its own); the first update (compilation for JAX) is reported
apart and excluded from steps/s. FLOPs per env step = forward FLOPs x (1 rollout forward
+ 3 x epochs for the update's forward and backward), set
against this machine's float32 matmul peak measured in the same run: the nominal FLOPs
(convolutions counted as direct ones) and, for the JAX side, the products it executes
(fewer: the authors' CNN's second and last layers run by Winograd's F(7x7, 2x2) and
F(6x6, 2x2), `artjax.nn.winograd`).

    python benchmarks/ppo_throughput.py                  # both regimes
    python benchmarks/ppo_throughput.py --regimes objects --updates 4
    python benchmarks/ppo_throughput.py --lockstep --regimes authors_cnn --rounds 7
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def matmul_reader(n: int = 2048, repeats: int = 5):
    """A function returning one reading of the float32 matmul peak (FLOP/s): the best of
    `repeats` (n, n) x (n, n) products, compiled once, on every core XLA uses."""
    import jax
    import jax.numpy as jnp

    a = jnp.ones((n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()

    def read() -> float:
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            f(a).block_until_ready()
            best = min(best, time.perf_counter() - t0)
        return 2 * n**3 / best

    return read


def matmul_peak(n: int = 2048, repeats: int = 5) -> float:
    return matmul_reader(n, repeats)()


def flop_shares(row: dict, steps_per_s: float, peak: float) -> tuple[float, float]:
    """`(nominal, executed)`: a side's FLOP/s at `steps_per_s` over the matmul `peak`,
    from the network's nominal FLOPs (convolutions counted as direct ones, the same for
    both sides) and from the products actually run (fewer where a layer runs by
    Winograd's algorithm; torch runs direct convolutions)."""
    forwards = row["flops_per_step_factor"] * steps_per_s
    executed = row.get("flops_forward_executed", row["flops_forward"])
    return row["flops_forward"] * forwards / peak, executed * forwards / peak


def add_flop_rates(row: dict, peak: float) -> None:
    """The row's FLOP/s and its `flop_shares` of the matmul peak."""
    row["achieved_flops_per_s"] = (row["flops_forward"] * row["flops_per_step_factor"]
                                   * row["steps_per_s"])
    row["fraction_of_matmul_peak"], row["fraction_of_matmul_peak_executed"] = flop_shares(
        row, row["steps_per_s"], peak)


def forwards_per_step(num_epochs: int) -> int:
    """Forward passes of both towers an env step costs, counting a backward pass as two:
    1 a rollout step (the actor while acting, the critic after the loop), 3 x epochs for
    the update's forward and backward. The critic on `final_obs` runs on the truncated
    entries only (USAR truncates at 500 steps: at most batch/500 of them, 0.1% of a
    forward), so it is left out."""
    return 1 + 3 * num_epochs


def split_seeds(seeds: int, parts: int) -> list[int]:
    """`seeds` over `parts` processes as evenly as possible, the first ones one more."""
    return [seeds // parts + (i < seeds % parts) for i in range(parts)]


def host_devices_env(devices: int) -> dict:
    """The environment of a child process that should see `devices` host devices (they
    exist only if XLA hears of them before it starts)."""
    from artjax.run import parallel

    env = dict(os.environ)
    if devices > 1:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {parallel.FLAG}={devices}".strip()
    return env


def network_config(network: str):
    """The benchmark's network of a regime: `objects`, regime (b), is the USAR preset's
    compact default (its hidden sizes included, so the benchmark follows the default);
    `authors_cnn`, regime (a), the paper's CNN straight into the output layers."""
    from artjax import config as C
    from artjax import presets

    if network == "objects":
        return presets.preset("usar").ppo.network
    return C.NetworkConfig(kind=network, hidden=())


def winograd_layers(net, obs_shape: tuple[int, ...]) -> list[dict]:
    """The convolutions a network runs by Winograd (`nn.conv.conv_layers`): each one's
    input (H, W, C), output channels and tile m."""
    from artjax.nn import winograd
    from artjax.nn.conv import conv_layers

    return [{"input": list(layer["input"]), "out": layer["out"],
             "m": winograd.tile_for(layer["input"])}
            for layer in conv_layers(net, obs_shape) if layer["algorithm"] == "winograd"]


def jax_updater(network: str, seeds: int, devices: int = 1,
                compiler_options: dict | None = None):
    """`(row, update)`: the run's description and a function that runs one PPO update of
    `seeds` seeds vmapped (split over `devices` host devices, padded to a multiple of them)
    and returns its wall time. The first call compiles, unless `compiler_options` (XLA
    options, {} for the defaults) are given: the update is then compiled here, ahead of
    time, with them (`benchmarks/xla_options.py`). `update.state()` is the seeds' train
    state after the updates so far."""
    import jax
    import jax.numpy as jnp

    import envs
    from artjax import config as C
    from artjax import presets
    from artjax.nn.networks import count_flops
    from artjax.run import parallel
    from artjax.train import make_train

    cfg = presets.preset("usar")
    net = network_config(network)
    cfg = C.validate(replace(cfg, seeds=seeds, chunk_updates=1, ppo=replace(cfg.ppo, network=net)))
    env = envs.make("usar")
    trainer = make_train(env, cfg)
    total = parallel.padded_seeds(seeds, devices)
    keys = parallel.shard(jnp.stack([jax.random.PRNGKey(s) for s in range(total)]), devices)
    box = [parallel.jit_over_seeds(jax.vmap(trainer.init), devices)(keys)]
    chunk = parallel.jit_over_seeds(jax.vmap(trainer.run_chunk), devices)
    if compiler_options is not None:
        chunk = chunk.lower(box[0]).compile(compiler_options=compiler_options)

    def update() -> float:
        t0 = time.perf_counter()
        box[0], m = chunk(box[0])
        jax.block_until_ready(m)
        return time.perf_counter() - t0

    update.state = lambda: box[0]

    row = {"impl": "jax" if devices == 1 else f"jax, {devices} devices", "network": network,
           "seeds": seeds, "devices": devices, "padded_seeds": total,
           "batch_size": cfg.ppo.batch_size,
           "flops_forward": count_flops(net, env.observation_shape, env.num_actions),
           "flops_forward_executed": count_flops(net, env.observation_shape, env.num_actions,
                                                 executed=True),
           "conv_algorithm": net.conv_algorithm, "hidden": list(net.hidden),
           # every layer run by Winograd and its tile (results_section reads them; rows
           # without this field name only the 7x7x64 layer's `winograd_tile`)
           "winograd_layers": winograd_layers(net, env.observation_shape),
           "flops_per_step_factor": forwards_per_step(cfg.ppo.num_epochs)}
    return row, update


def one_jax(network: str, seeds: int, updates: int, devices: int = 1) -> dict:
    """`seeds` seeds vmapped; with `devices` > 1 the seed axis is split over that many
    (host) devices, padded to a multiple of them; steps/s counts the real seeds only."""
    row, update = jax_updater(network, seeds, devices)
    first = update()
    times = sorted(update() for _ in range(updates))
    per_update = times[len(times) // 2]
    return {**row, "steps_per_s": seeds * row["batch_size"] / per_update,
            "first_update_s": first, "update_s": times}


def torch_updater(network: str):
    """`(row, update)` for the torch peer (2 threads), as `jax_updater`."""
    import torch

    from artjax.nn.networks import count_flops
    from benchmarks.peers import ppo_torch

    torch.set_num_threads(2)
    net = network_config(network)
    ppo = ppo_torch.TorchPPO(network, hidden=net.hidden)
    row = {"impl": f"torch {torch.__version__}", "network": network, "seeds": 1,
           "batch_size": ppo.num_envs * ppo.steps,
           "flops_forward": count_flops(net, (17, 17, 3), 7), "hidden": list(net.hidden),
           "flops_per_step_factor": forwards_per_step(ppo.epochs)}
    return row, ppo.update


def one_torch(network: str, updates: int) -> dict:
    row, update = torch_updater(network)
    times = [update() for _ in range(updates + 1)][1:]
    return {**row, "steps_per_s": row["batch_size"] / sorted(times)[len(times) // 2],
            "first_update_s": None, "update_s": times}


def pinned_popen(cmd: list[str], core: int | None, **kwargs) -> subprocess.Popen:
    """`cmd` started with its stdout piped, pinned to `core` (unless None) before it
    starts, so that XLA sizes its thread pool from the one-core affinity mask."""
    pin = None if core is None else (lambda: os.sched_setaffinity(0, {core}))
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, preexec_fn=pin, **kwargs)


def pinned(network: str, seeds: int, processes: int, updates: int) -> dict:
    """The seeds split over `processes` JAX processes run at once, each pinned to a core
    of its own before JAX starts (XLA sizes its thread pool from the affinity mask, so
    each runs single-threaded), their `one_jax` rows combined. One pinned process runs a
    1-seed `objects` update about 1.3x faster than XLA's two threads (benchmarks/RESULTS.md,
    "Scale"); whether that makes two pinned processes beat host devices in one process is
    what this row measures.
    Steps/s is the job's: all seeds' steps per update over the slowest process's update
    time (a process with fewer seeds finishes earlier and then idles its core; the sum of
    the processes' rates would overstate an uneven split). First update and peak RSS:
    their maxima."""
    cores = sorted(os.sched_getaffinity(0))
    if processes > len(cores):
        raise ValueError(f"--processes {processes}: only {len(cores)} cores to pin them to")
    shares = split_seeds(seeds, processes)
    procs = []
    for i, share in enumerate(s for s in shares if s):
        cmd = [sys.executable, __file__, "--one", "jax", "--network", network,
               "--seeds", str(share), "--updates", str(updates)]
        procs.append(pinned_popen(cmd, cores[i]))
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


# --- lockstep: the rows timed in turn, update by update, in one run ------------------------
PROTOCOL = "@lockstep "
# The layout of each regime's JAX side in `--lockstep` at 5 seeds, the fastest for both:
# the seeds over 5 host devices in one process (for the CNN faster than 3 + 2 seeds in two
# pinned processes, whose 2-seed core idles a third of each update; benchmarks/RESULTS.md,
# "Scale").
LOCKSTEP_LAYOUT = {"authors_cnn": ("devices", 5), "objects": ("devices", 5)}


def _emit(obj: dict) -> None:
    print(PROTOCOL + json.dumps(obj), flush=True)


def serve(args) -> None:
    """A lockstep worker: set up and run the first update (compilation), say `ready`, then
    run one more update per line on stdin and print its time (for `matmul`: one reading of
    the peak); at the end of stdin, print the row with the process's peak RSS."""
    if args.one == "jax":
        row, update = jax_updater(args.network, args.seeds, args.devices)
    elif args.one == "torch":
        row, update = torch_updater(args.network)
    else:
        row, update = {"impl": "matmul"}, matmul_reader()
    row["first_update_s"] = update()
    _emit({"ready": True})
    for _ in sys.stdin:
        _emit({"value": update()})
    row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    _emit({"done": row})


class _Worker:
    """One `serve` process, driven line by line."""

    def __init__(self, one: str, network: str = "objects", seeds: int = 1, devices: int = 1,
                 core: int | None = None):
        cmd = [sys.executable, __file__, "--one", one, "--serve", "--network", network,
               "--seeds", str(seeds), "--devices", str(devices)]
        self.name = (f"{one} {network} {seeds} seed(s)"
                     + ("" if core is None else f" on core {core}"))
        self.proc = pinned_popen(cmd, core, stdin=subprocess.PIPE,
                                 env=host_devices_env(devices))

    def read(self) -> dict:
        for line in self.proc.stdout:
            if line.startswith(PROTOCOL):
                return json.loads(line[len(PROTOCOL):])
        raise RuntimeError(f"lockstep worker '{self.name}' exited {self.proc.wait()} "
                           "before answering (its error is above)")

    def go(self) -> None:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def close(self) -> dict:
        self.proc.stdin.close()
        row = self.read()["done"]
        self.proc.wait()
        return row


def _start(workers: list[_Worker]) -> list[_Worker]:
    for w in workers:
        w.read()  # ready
    return workers


def _step(workers: list[_Worker]) -> list[float]:
    """One update (or reading) of every worker of a group at once; their values."""
    for w in workers:
        w.go()
    return [w.read()["value"] for w in workers]


def lockstep(network: str, rounds: int, seeds: int | None = None,
             layout: str | None = None) -> dict:
    """The torch peer, the JAX side in its best layout and the matmul peak, timed in turn
    in one run: each round runs one torch update, one JAX update (all its processes at
    once) and one peak reading, in alternating order, every process set up and compiled
    before the first round. A shared machine's speed wanders by up to 2x within minutes
    here; the rows of separate processes, minutes apart, each see a different machine,
    while a round's three measurements are seconds apart, so each round's ratio (and its
    share of its own peak reading) is read from one machine state. Reported: every round
    and the medians over rounds."""
    kind, default_seeds = LOCKSTEP_LAYOUT[network]
    kind, seeds = layout or kind, seeds or default_seeds
    cores = sorted(os.sched_getaffinity(0))
    if kind == "pinned" and len(cores) < 2:
        kind = "devices"
    matmul = _start([_Worker("matmul")])
    torch_w = _start([_Worker("torch", network)])
    if kind == "pinned":
        jax_w = _start([_Worker("jax", network, share, 1, core) for share, core in
                        zip(split_seeds(seeds, len(cores)), cores, strict=True) if share])
    else:
        jax_w = _start([_Worker("jax", network, seeds, devices=seeds)])
    groups = {"matmul": matmul, "torch": torch_w, "jax": jax_w}
    out_rounds = []
    for r in range(rounds):
        order = list(groups) if r % 2 == 0 else list(groups)[::-1]
        values = {}
        for g in order:
            time.sleep(0.25)  # let the last group's idle threads (OpenMP's spin) stop
            values[g] = _step(groups[g])
        out_rounds.append({"order": order, "matmul_peak": values["matmul"][0],
                           "torch_update_s": values["torch"][0],
                           "jax_update_s": values["jax"]})
    rows = {g: [w.close() for w in ws] for g, ws in groups.items()}
    torch_row, jax_rows = rows["torch"][0], rows["jax"]
    jax_row = {**jax_rows[0], "seeds": seeds,
               "impl": (f"jax, {len(jax_rows)} pinned processes" if kind == "pinned"
                        else jax_rows[0]["impl"]),
               "shares": [r["seeds"] for r in jax_rows],
               "first_update_s": max(r["first_update_s"] for r in jax_rows),
               "peak_rss_mb": max(r["peak_rss_mb"] for r in jax_rows)}
    batch = jax_row["batch_size"]
    for rd in out_rounds:
        rd["torch_steps_per_s"] = batch / rd["torch_update_s"]
        rd["jax_steps_per_s"] = seeds * batch / max(rd["jax_update_s"])  # the slowest process
        rd["ratio_vs_torch"] = rd["jax_steps_per_s"] / rd["torch_steps_per_s"]
        for side, row in (("torch", torch_row), ("jax", jax_row)):
            (rd[f"{side}_fraction_of_matmul_peak"],
             rd[f"{side}_fraction_of_matmul_peak_executed"]) = flop_shares(
                row, rd[f"{side}_steps_per_s"], rd["matmul_peak"])

    summary = {k: statistics.median(rd[k] for rd in out_rounds) for k in (
        "ratio_vs_torch", "torch_steps_per_s", "jax_steps_per_s", "matmul_peak",
        "jax_fraction_of_matmul_peak", "jax_fraction_of_matmul_peak_executed",
        "torch_fraction_of_matmul_peak")}
    ratios = [rd["ratio_vs_torch"] for rd in out_rounds]
    summary.update(ratio_min=min(ratios), ratio_max=max(ratios),
                   matmul_peak_max=max(rd["matmul_peak"] for rd in out_rounds))
    summary.update(lockstep_conservative_shares(jax_row, summary))
    return {"network": network, "layout": kind, "seeds": seeds, "rounds": out_rounds,
            "median": summary, "torch": torch_row, "jax": jax_row,
            "matmul": rows["matmul"][0]}


def lockstep_conservative_shares(jax_row: dict, summary: dict) -> dict:
    """The JAX side's median FLOP/s over the run's highest peak reading (nominal and
    executed): a round whose reading fell in a slow spell of the machine overstates that
    round's share, so the lower of this and the median of the rounds' shares is the one a
    target is judged on."""
    nominal, executed = flop_shares(jax_row, summary["jax_steps_per_s"],
                                    summary["matmul_peak_max"])
    return {"jax_fraction_of_highest_peak": nominal,
            "jax_fraction_of_highest_peak_executed": executed}


def print_lockstep(res: dict) -> None:
    m = res["median"]
    print(f"{res['network']:>11} lockstep, {res['jax']['impl']}, {res['seeds']} seed(s), "
          f"{len(res['rounds'])} rounds: {m['ratio_vs_torch']:.2f}x torch (median; rounds "
          f"{m['ratio_min']:.2f}-{m['ratio_max']:.2f}x), JAX {m['jax_steps_per_s']:,.0f} vs "
          f"torch {m['torch_steps_per_s']:,.0f} steps/s, JAX at "
          f"{100 * m['jax_fraction_of_matmul_peak']:.1f}% of its round's matmul peak "
          f"(executed {100 * m['jax_fraction_of_matmul_peak_executed']:.1f}%; peak median "
          f"{m['matmul_peak'] / 1e9:.0f} GFLOP/s)", flush=True)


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
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--lockstep", action="store_true",
                    help="time torch, JAX (each regime's best layout) and the matmul peak in "
                         "turn, update by update, every process compiled first (see lockstep)")
    ap.add_argument("--rounds", type=int, default=7, help="--lockstep: rounds to time")
    ap.add_argument("--lockstep-seeds", type=int, default=0,
                    help="--lockstep: the JAX side's seeds (0: its layout's, LOCKSTEP_LAYOUT)")
    args = ap.parse_args(argv)
    if args.serve:
        serve(args)
        return
    if args.one:
        print(json.dumps(measure(args)))
        return
    if args.lockstep:
        results = []
        for network in args.regimes.split(","):
            results.append(lockstep(network, args.rounds, args.lockstep_seeds or None))
            print_lockstep(results[-1])
        if args.json:
            args.json.write_text(json.dumps({"lockstep": results}, indent=1))
        return

    def sub(*extra, devices=1):
        cmd = [sys.executable, __file__, *extra, "--devices", str(devices)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True,
                             env=host_devices_env(devices)).stdout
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
