"""Same step count, both learners: does the JAX PPO learn USAR as the PyTorch peer does?

Trains artjax's PPO (the `objects` network, SPEC.md's USAR settings) and the CleanRL-style
PyTorch peer of `ppo_throughput.py` (same network and settings, on the NumPy USAR) for the
same number of updates, one seed each, and prints the mean return of the episodes that
ended in each window of updates. Speed is measured in `ppo_throughput.py`; this only checks
that it is not bought with worse learning. (The peer has no adaptive KL coefficient and no
truncation bootstrap; artjax has both, as RLlib.)

    python benchmarks/ppo_learning_curves.py --updates 245 --json /tmp/curves.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def torch_curve(updates: int, seed: int) -> list:
    from benchmarks.peers.ppo_torch import run

    return run("objects", updates=updates, seed=seed)["curve"]  # the preset's network


def jax_curve(updates: int, seed: int) -> list:
    from dataclasses import replace

    import jax

    import envs
    from artjax import config as C
    from artjax import presets
    from artjax.train import make_train

    cfg = presets.preset("usar")
    cfg = C.validate(replace(cfg, total_steps=updates * cfg.ppo.batch_size, chunk_updates=1))
    trainer = make_train(envs.make("usar"), cfg)
    _, m = jax.jit(trainer.train)(jax.random.PRNGKey(seed))
    return [(int(s), float(r), int(e)) for s, r, e in
            zip(m["env_steps"], m["return_mean"], m["episodes"], strict=True)]


def windows(curve: list, every: int) -> list:
    out = []
    for i in range(0, len(curve), every):
        part = curve[i : i + every]
        n = sum(e for _, _, e in part)
        total = sum(r * e for _, r, e in part if e)
        out.append((part[-1][0], total / n if n else float("nan")))
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--updates", type=int, default=245)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=25, help="updates per reported window")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--one", choices=("jax", "torch"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        fn = jax_curve if args.one == "jax" else torch_curve
        print(json.dumps(fn(args.updates, args.seed)))
        return 0
    procs = {side: subprocess.Popen(
        [sys.executable, __file__, "--one", side, "--updates", str(args.updates),
         "--seed", str(args.seed)], stdout=subprocess.PIPE, text=True)
        for side in ("jax", "torch")}
    curves = {side: json.loads(p.communicate()[0].strip().splitlines()[-1])
              for side, p in procs.items()}
    rows = {side: windows(c, args.every) for side, c in curves.items()}
    print("| env steps | artjax (JAX) | CleanRL-style torch |\n|---|---|---|")
    for (s, rj), (_, rt) in zip(rows["jax"], rows["torch"], strict=True):
        print(f"| {s:,} | {rj:.3f} | {rt:.3f} |")
    if args.json:
        args.json.write_text(json.dumps(curves))
    return 0 if all(np.isfinite(r) for _, r in rows["jax"][1:]) else 1


if __name__ == "__main__":
    sys.exit(main())
