"""Whole PPO updates of two checkouts side by side: a code change's before / after.

Each round starts one process per checkout at once, each pinned to a core of its own
(so each runs XLA single-threaded, as the CNN regime's pinned layout does), and swaps the
cores every round: a shared machine's speed wanders by up to 2x within minutes, so the
two sides of a round see one machine state, and a slow core cannot favour one side. Each
process compiles (its first update, not timed), then times `--updates` updates; a round's
ratio is the before process's median over the after one's.

With `--devices D` (D > 1) the seeds are split over D host devices in each process, as
`artjax train --devices D` runs them, and a process needs the whole machine: the two
sides then run one after the other in each round, free on every core, the order swapped
every round (rounds a minute or two apart see nearly one machine state; more rounds
for a noisy one).

With `--persistent` each side's processes live for the whole run (each checkout's own
lockstep workers, `ppo_throughput --serve`): set up and compiled once, then every round
times one update of each side, the sides in turn on every core (`--devices D` > 1: one
process of D host devices a side; one device: one process of `--seeds` seeds pinned to
each core a side), the order swapped every round. Rounds are seconds apart and cost no
compilation, so more of them fit; the two sides never run at once.

    git worktree add /tmp/before HEAD~1
    python benchmarks/ab_update.py --before /tmp/before --after . --seeds 3 --rounds 4
    python benchmarks/ab_update.py --before /tmp/before --after . --seeds 5 --devices 5
    python benchmarks/ab_update.py --before /tmp/before --after . --seeds 5 --devices 5 \
        --persistent --rounds 6
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"  # artjax.run.parallel.FLAG


def one(checkout: str, network: str, seeds: int, updates: int, devices: int = 1) -> dict:
    """In this process: `checkout`'s own `ppo_throughput.one_jax` (its `artjax`), one
    compiling update then `updates` timed ones, the seeds over `devices` host devices
    (the process was started with that many: `side_env`)."""
    root = str(Path(checkout).resolve())
    sys.path[:0] = [root, os.path.join(root, "benchmarks")]
    import ppo_throughput as theirs

    return {"checkout": root, **theirs.one_jax(network, seeds, updates, devices)}


def side_env(devices: int) -> dict | None:
    """The environment of a side's process: XLA's host devices set before JAX starts
    (None: the driver's own, for one device)."""
    if devices == 1:
        return None
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                     if not f.startswith(HOST_DEVICES_FLAG))
    return {**os.environ, "XLA_FLAGS": f"{flags} {HOST_DEVICES_FLAG}={devices}".strip()}


def summarize(rounds: list[dict]) -> dict:
    """Per round the two sides' median update times and before / after; their medians."""
    per = []
    for r in rounds:
        b, a = statistics.median(r["before"]["update_s"]), statistics.median(r["after"]["update_s"])
        layout = {k: r[k] for k in ("cores", "order") if k in r}
        per.append({"before_s": b, "after_s": a, "speedup": b / a, **layout})
    return {"rounds": per,
            "before_s": statistics.median(p["before_s"] for p in per),
            "after_s": statistics.median(p["after_s"] for p in per),
            "speedup": statistics.median(p["speedup"] for p in per)}


def checkout_module(checkout: str, side: str):
    """`checkout`'s own `benchmarks/ppo_throughput.py`, loaded under a name of its own (so
    both sides' can live in the driver); its `_Worker`s start that checkout's processes."""
    path = Path(checkout).resolve() / "benchmarks" / "ppo_throughput.py"
    spec = importlib.util.spec_from_file_location(f"ppo_throughput_{side}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    if not hasattr(mod, "_Worker"):
        raise SystemExit(f"--{side} {checkout}: its ppo_throughput has no lockstep workers "
                         "(an older checkout); run without --persistent")
    return mod


def persistent_workers(mod, network: str, seeds: int, devices: int, cores: list[int]):
    """A side's long-lived workers: one process of `devices` host devices, or with one
    device a process of `seeds` seeds pinned to each core."""
    if devices > 1:
        return mod._start([mod._Worker("jax", network, seeds, devices=devices)])
    return mod._start([mod._Worker("jax", network, seeds, 1, c) for c in cores])


def side_order(r: int) -> tuple[str, str]:
    """Round r's order when the sides run in turn: the first side alternates."""
    return ("before", "after") if r % 2 == 0 else ("after", "before")


def persistent_rounds(step, rounds: int, pause_s: float = 0.5) -> list[dict]:
    """`rounds` rounds of `step(side) -> [seconds per process]`, the sides in turn, the
    first side alternating; each side's time a round is its slowest process's (the
    processes of a side run at once)."""
    out = []
    for r in range(rounds):
        order = side_order(r)
        times = {}
        for side in order:
            time.sleep(pause_s)  # the other side's idle threads stop spinning
            times[side] = {"update_s": [max(step(side))]}
        out.append({**times, "order": list(order)})
        print_round(out)
    return out


def print_round(rounds: list[dict]) -> None:
    """The latest round's line."""
    s = summarize(rounds[-1:])
    print(f"round {len(rounds)}: before {s['before_s']:.2f} s, after {s['after_s']:.2f} s an "
          f"update, {s['speedup']:.3f}x", flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", help="checkout of the code before the change (required)")
    ap.add_argument("--after", help="checkout of the code after it (required)")
    ap.add_argument("--network", default="authors_cnn", choices=("authors_cnn", "objects"))
    ap.add_argument("--seeds", type=int, default=1, help="seeds vmapped in each process")
    ap.add_argument("--devices", type=int, default=1,
                    help="host devices the seeds are split over (> 1: the sides run in "
                         "turn on every core instead of side by side on a core each)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--updates", type=int, default=3, help="timed updates per process")
    ap.add_argument("--persistent", action="store_true",
                    help="long-lived workers compiled once, the sides in turn every round")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(args.one, args.network, args.seeds, args.updates,
                             args.devices)))
        return
    if args.devices < 1 or args.seeds < 1:
        ap.error(f"--seeds {args.seeds} --devices {args.devices}: both must be at least 1")
    # the driver's helper from this checkout; imported here, not in the `--one` processes,
    # whose `ppo_throughput` (and `artjax`) must be their own checkout's
    sys.path.insert(0, str(ROOT))
    from benchmarks.ppo_throughput import pinned_popen
    for name in ("before", "after"):
        side = getattr(args, name)
        if side is None:
            ap.error(f"--{name} is required: the checkout of the code {name} the change")
        if not (Path(side) / "benchmarks" / "ppo_throughput.py").is_file():
            raise SystemExit(f"--before/--after {side}: not an artjax checkout "
                             "(no benchmarks/ppo_throughput.py)")
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        raise SystemExit("ab_update needs 2 cores: one per side")
    in_turn = args.devices > 1

    def start(side: str, core: int | None):
        cmd = [sys.executable, __file__, "--one", getattr(args, side), "--network",
               args.network, "--seeds", str(args.seeds), "--updates", str(args.updates),
               "--devices", str(args.devices)]
        return pinned_popen(cmd, core, env=side_env(args.devices))

    def result(r: int, side: str, proc) -> dict:
        text, _ = proc.communicate()
        if proc.returncode:
            raise SystemExit(f"round {r + 1}: the {side} process exited {proc.returncode}")
        return json.loads(text.strip().splitlines()[-1])

    rounds: list[dict] = []
    if args.persistent:
        mods = {side: checkout_module(getattr(args, side), side) for side in ("before", "after")}
        workers = {side: persistent_workers(mods[side], args.network, args.seeds, args.devices,
                                            cores) for side in mods}
        rounds = persistent_rounds(lambda side: mods[side]._step(workers[side]), args.rounds)
        for ws in workers.values():
            for w in ws:
                w.close()
    else:  # fresh processes every round
        for r in range(args.rounds):
            pair = (cores[0], cores[1]) if r % 2 == 0 else (cores[1], cores[0])
            if in_turn:  # one process at a time, every core; the first side alternates
                order = side_order(r)
                out = {side: result(r, side, start(side, None)) for side in order}
                rounds.append({**out, "order": list(order)})
            else:
                procs = {side: start(side, core)
                         for side, core in zip(("before", "after"), pair, strict=True)}
                out = {side: result(r, side, proc) for side, proc in procs.items()}
                rounds.append({**out, "cores": {"before": pair[0], "after": pair[1]}})
            print_round(rounds)
    res = {"network": args.network, "seeds": args.seeds, "devices": args.devices,
           "layout": ("persistent workers in turn, every core" if args.persistent
                      else "in turn, every core" if in_turn else "side by side, a core each"),
           **summarize(rounds),
           "raw": rounds}
    print(f"median over {args.rounds} rounds: before {res['before_s']:.2f} s, after "
          f"{res['after_s']:.2f} s, {res['speedup']:.3f}x "
          f"(rounds {min(p['speedup'] for p in res['rounds']):.3f}-"
          f"{max(p['speedup'] for p in res['rounds']):.3f}x)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
