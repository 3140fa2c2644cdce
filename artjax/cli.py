"""The `artjax` command line (also `python -m artjax`).

    artjax reproduce --scale cpu --out results/    # every part of the paper that exists so far
    artjax envs                                   # the environments and their tasks
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# Parts of `reproduce` that exist so far, in order; the others are listed as not yet available.
PARTS = ("teachers",)
PLANNED = ("fig3", "fig4", "fig5", "fig6", "fig7", "fig8", "fig11", "fig12", "table_d")
SCALES = {"cpu": {"episodes": 200}, "paper": {"episodes": 1000}}


def _enable_compile_cache() -> None:
    """JAX's persistent compilation cache: a 12 s compile became 0.5 s on the next start."""
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(
        Path.home() / ".cache" / "artjax" / "jax"
    )
    import jax

    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def cmd_reproduce(args) -> int:
    only = [p.strip() for p in args.only.split(",")] if args.only else list(PARTS)
    unknown = [p for p in only if p not in PARTS + PLANNED]
    if unknown:
        raise SystemExit(
            f"--only: unknown part(s) {', '.join(unknown)}; known: {', '.join(PARTS + PLANNED)}"
        )
    _enable_compile_cache()
    from artjax import reference

    out = Path(args.out)
    scale = SCALES[args.scale]
    t0 = time.perf_counter()
    print(f"artjax reproduce --scale {args.scale} -> {out}/")
    for part in only:
        if part not in PARTS:
            print(f"[{part}] not available yet: its issue has not landed")
            continue
        if part == "teachers":
            print("[teachers] the authors' shipped policies in our environments")
            reference.run(out, episodes=scale["episodes"])
            print(f"[teachers] wrote {out / 'authors_teachers.md'}")
    missing = [p for p in PLANNED if p not in only]
    if missing and not args.only:
        print(f"not available yet: {', '.join(missing)}")
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return 0


def cmd_envs(args) -> int:
    import envs

    for name in envs.names():
        env = envs.make(name)
        print(f"{name:>11}: obs {env.observation_shape}, {env.num_actions} actions, "
              f"events {', '.join(env.event_names)}; tasks {', '.join(env.task_names())} "
              f"(default {env.default_task})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="artjax", description="Adaptive Reward Teaching in JAX")
    sub = ap.add_subparsers(dest="command", required=True)
    rp = sub.add_parser("reproduce", help="regenerate the paper's results that exist so far")
    rp.add_argument("--scale", choices=tuple(SCALES), default="cpu")
    rp.add_argument("--out", default="results")
    rp.add_argument("--only", default="", help=f"comma-separated parts of {PARTS + PLANNED}")
    rp.set_defaults(func=cmd_reproduce)
    ep = sub.add_parser("envs", help="list environments and tasks")
    ep.set_defaults(func=cmd_envs)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
