"""Whole PPO updates compiled with different XLA options, side by side in one process.

Each variant is a set of XLA debug options (`--option NAME=VALUE[,NAME=VALUE...]`, e.g.
`xla_cpu_enable_concurrency_optimized_scheduler=true`), given to the same update
(`ppo_throughput.jax_updater`: SPEC.md's USAR settings) through
`jax.stages.Lowered.compile(compiler_options=...)`; the defaults are always the first
variant. The variants then time one update each per round, in turn, the order rotated
every round: this machine's speed wanders by up to 2x within minutes (RESULTS.md), so
only updates timed seconds apart compare. Every variant starts from the same train state,
and after its first update its state's largest difference from the defaults' is
reported: an option may change float rounding (a wider vector changes a reduction's
order) or, for the experimental ones, the arithmetic itself.

Which options pay is a property of the machine and the XLA version, so this is a tool to
rerun, not a setting: on the machine of benchmarks/RESULTS.md none of those tried beat the
defaults ("Things that did not pay").

    python benchmarks/xla_options.py --pin-core \\
        --option xla_cpu_enable_concurrency_optimized_scheduler=true \\
        --option xla_cpu_prefer_vector_width=512 --rounds 5
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

DEFAULTS = "defaults"


def parse_option(text: str) -> dict:
    """`NAME=VALUE[,NAME=VALUE...]` -> {NAME: value}: `true`/`false` as booleans, digits as
    integers, anything else as the string XLA parses (an enum's name, say)."""
    opts = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise ValueError(f"--option {text!r}: each option is NAME=VALUE (several joined "
                             f"by commas), e.g. xla_cpu_prefer_vector_width=512")
        value = value.strip()
        if value.lower() in ("true", "false"):
            opts[name.strip()] = value.lower() == "true"
        else:
            opts[name.strip()] = int(value) if value.isdigit() else value
    return opts


def check_options(variants: dict[str, dict]) -> None:
    """Refuse an option XLA does not take, on a trivial function, before the updates are
    set up and compiled (about 30 s each for the CNN)."""
    import jax

    lowered = jax.jit(lambda x: x + 1).lower(1.0)
    for name, opts in variants.items():
        try:
            lowered.compile(compiler_options=opts)
        except Exception as e:  # XLA's own error says which option and why
            raise SystemExit(f"--option {name}: XLA refused it: {str(e).splitlines()[0]}") \
                from None


def largest_difference(a, b) -> float:
    """The largest absolute difference between two train states' float leaves."""
    import jax
    import jax.numpy as jnp

    diffs = [float(jnp.max(jnp.abs(x - y))) for x, y in zip(
        jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
        if jnp.issubdtype(x.dtype, jnp.floating) and x.size]
    return max(diffs, default=0.0)


def rotated(names: list[str], r: int) -> list[str]:
    """Round r's order: the variants rotated by r, so each goes first in turn."""
    k = r % len(names)
    return names[k:] + names[:k]


def summarize(times: dict[str, list[float]]) -> dict:
    """Per variant its median update time and the median of its per-round ratios to the
    defaults' (defaults' time over its: above 1 is faster)."""
    base = times[DEFAULTS]
    out = {}
    for name, ts in times.items():
        ratios = [b / t for b, t in zip(base, ts, strict=True)]
        out[name] = {"update_s": ts, "median_s": statistics.median(ts),
                     "speedup_per_round": ratios, "speedup": statistics.median(ratios)}
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--network", default="authors_cnn", choices=("authors_cnn", "objects"))
    ap.add_argument("--seeds", type=int, default=1, help="seeds vmapped in the update")
    ap.add_argument("--option", action="append", default=[], metavar="NAME=VALUE[,...]",
                    help="a variant: XLA options set together (repeat for more variants)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--pin-core", action="store_true",
                    help="run on one core (pinned before JAX starts, so XLA runs one thread)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not args.option:
        ap.error("give at least one --option to compare with the defaults")
    if args.seeds < 1 or args.rounds < 1:
        ap.error(f"--seeds {args.seeds} --rounds {args.rounds}: both must be at least 1")
    try:
        variants = {DEFAULTS: {}, **{text: parse_option(text) for text in args.option}}
    except ValueError as e:
        ap.error(str(e))
    if args.pin_core:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    check_options(variants)

    import ppo_throughput as P

    updaters, first, diff = {}, {}, {}
    for name, opts in variants.items():
        row, updaters[name] = P.jax_updater(args.network, args.seeds, compiler_options=opts)
        first[name] = updaters[name]()
        diff[name] = largest_difference(updaters[name].state(), updaters[DEFAULTS].state())
        print(f"{name}: first update {first[name]:.2f} s, largest difference from the "
              f"defaults' state {diff[name]:.3g}", flush=True)
    names = list(variants)
    times = {name: [] for name in names}
    for r in range(args.rounds):
        for name in rotated(names, r):
            times[name].append(updaters[name]())
        print(f"round {r + 1}: " + ", ".join(f"{n} {times[n][-1]:.2f} s" for n in names),
              flush=True)
    summary = summarize(times)
    for name in names:
        s = summary[name]
        print(f"{name}: median {s['median_s']:.2f} s an update, {s['speedup']:.3f}x the "
              f"defaults (rounds {min(s['speedup_per_round']):.3f}-"
              f"{max(s['speedup_per_round']):.3f}x)")
    result = {"network": args.network, "seeds": args.seeds, "rounds": args.rounds,
              "pinned": args.pin_core, "batch_size": row["batch_size"],
              "variants": {n: {"options": variants[n], "first_update_s": first[n],
                               "largest_difference": diff[n], **summary[n]} for n in names}}
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()
