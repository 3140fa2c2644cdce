"""Whole PPO updates of S seeds on this machine's cores in three layouts, timed in turn.

Where the cores do not divide the seeds (5 on 2), splitting them over processes pinned to a
core each (3 + 2) idles a core for part of every update. Two layouts share the seeds' work
over every core instead: `devices`, one process with a host device per seed (the library's
`--devices S`), and `shared`, one process per seed, each started pinned to a core so that
XLA sizes its thread pool to one thread, then every thread's affinity widened to all the
cores, so that the OS balances the S threads. Every process is set up and compiled first;
each round then times one update of every layout (all its processes at once), the order
alternating, so a round's ratios come from one state of a machine whose speed wanders.

    python benchmarks/seed_layouts.py --network authors_cnn --seeds 5 --rounds 4
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import ppo_throughput as pt  # noqa: E402

LAYOUTS = ("pinned", "devices", "shared")


def widen(worker: pt._Worker, cores: set[int]) -> None:
    """Let every thread of `worker`'s process run on any of `cores` (its pool keeps the
    size XLA gave it at start-up)."""
    pid = worker.proc.pid
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.sched_setaffinity(int(tid), cores)
        except OSError:  # a thread that ended meanwhile
            pass


def start(layout: str, network: str, seeds: int, cores: list[int]) -> list[pt._Worker]:
    """The layout's processes, set up and compiled (`ready`)."""
    if layout == "pinned":
        shares = pt.split_seeds(seeds, len(cores))
        return pt._start([pt._Worker("jax", network, s, 1, c)
                          for s, c in zip(shares, cores, strict=True) if s])
    if layout == "devices":
        return pt._start([pt._Worker("jax", network, seeds, devices=seeds)])
    workers = pt._start([pt._Worker("jax", network, 1, 1, cores[i % len(cores)])
                         for i in range(seeds)])
    for w in workers:
        widen(w, set(cores))
    return workers


def summarize(rounds: list[dict[str, float]], base: str = "pinned") -> dict:
    """Per layout the median over rounds of its update time, and of `base`'s time over
    its own in each round (> 1: faster than `base`), with the rounds' range."""
    out = {}
    for layout in rounds[0]:
        ratios = [r[base] / r[layout] for r in rounds]
        out[layout] = {"update_s": statistics.median(r[layout] for r in rounds),
                       f"{base}_over_this": statistics.median(ratios),
                       "range": [min(ratios), max(ratios)]}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--network", default="authors_cnn", choices=("authors_cnn", "objects"))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--layouts", default=",".join(LAYOUTS),
                    help=f"comma-separated, of {','.join(LAYOUTS)} (the first is the base)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    layouts = args.layouts.split(",")
    if set(layouts) - set(LAYOUTS) or len(set(layouts)) != len(layouts):
        ap.error(f"--layouts: distinct names of {', '.join(LAYOUTS)}")
    if args.seeds < 1 or args.rounds < 1:
        ap.error("--seeds and --rounds: at least 1")
    cores = sorted(os.sched_getaffinity(0))
    groups = {name: start(name, args.network, args.seeds, cores) for name in layouts}
    rounds = []
    for r in range(args.rounds):
        order = layouts if r % 2 == 0 else layouts[::-1]
        times = {}
        for name in order:
            time.sleep(0.5)  # let the last group's idle threads stop spinning
            t0 = time.perf_counter()
            pt._step(groups[name])
            times[name] = time.perf_counter() - t0
        rounds.append({name: times[name] for name in layouts})
        print(f"round {r + 1}: " + ", ".join(f"{n} {times[n]:.2f} s" for n in layouts),
              flush=True)
    for ws in groups.values():
        for w in ws:
            w.close()
    res = {"network": args.network, "seeds": args.seeds, "cores": len(cores),
           "summary": summarize(rounds, layouts[0]), "rounds": rounds}
    for name, s in res["summary"].items():
        lo, hi = s["range"]
        print(f"{name}: {s['update_s']:.2f} s an update (median), {layouts[0]} / {name} "
              f"{s[f'{layouts[0]}_over_this']:.3f}x (rounds {lo:.3f}-{hi:.3f}x)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
