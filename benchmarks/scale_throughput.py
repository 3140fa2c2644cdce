"""Throughput at accelerator-sized batches: env steps/s and PPO steps/s with many seeds.

For a GPU (run by `benchmarks/gpu_check.sh`), also runs on the CPU at small sizes. Env
stepping: random legal actions in one jitted scan over `vmap(step)`, `--num-envs` envs per
seed x `--seeds` seeds. PPO: the env's preset with `--ppo-envs` envs per seed and `--seeds`
seeds vmapped, timed over `--updates` updates after a first (compiling) one. Prints a
Markdown table and, with `--json`, writes the rows.

    python benchmarks/scale_throughput.py --num-envs 64 --seeds 2 --updates 1   # CPU smoke
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402
from artjax import config as C  # noqa: E402
from artjax.train import make_train  # noqa: E402
from benchmarks.env_throughput import jax_runner  # noqa: E402


def env_steps(name: str, num_envs: int, seeds: int, steps: int) -> dict:
    env = envs.make(name)
    run = jax_runner(env, env.default_params, num_envs * seeds, steps)
    t0 = time.perf_counter()
    run(jax.random.key(0)).block_until_ready()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    run(jax.random.key(1)).block_until_ready()
    wall = time.perf_counter() - t0
    return {"what": "env", "env": name, "envs": num_envs * seeds,
            "steps_per_s": num_envs * seeds * steps / wall, "compile_s": compile_s}


def ppo_steps(name: str, ppo_envs: int, seeds: int, updates: int) -> dict:
    cfg = C.preset(name)
    ppo = replace(cfg.ppo, num_envs=ppo_envs)
    if ppo.batch_size % ppo.minibatch_size:
        ppo = replace(ppo, minibatch_size=ppo.rollout_length)
    cfg = C.validate(replace(cfg, seeds=seeds, chunk_updates=1, ppo=ppo))
    env = envs.make(name)
    trainer = make_train(env, cfg)
    keys = jnp.stack([jax.random.PRNGKey(s) for s in range(seeds)])
    state = jax.jit(jax.vmap(trainer.init))(keys)
    chunk = jax.jit(jax.vmap(trainer.run_chunk))
    t0 = time.perf_counter()
    state, m = chunk(state)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(updates):
        state, m = chunk(state)
    jax.block_until_ready(m)
    wall = (time.perf_counter() - t0) / updates
    return {"what": "ppo", "env": name, "envs": ppo_envs * seeds, "seeds": seeds,
            "steps_per_s": seeds * cfg.ppo.batch_size / wall, "compile_s": compile_s}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", default="usar,navigation,pacman")
    ap.add_argument("--num-envs", type=int, default=4096, help="env-stepping envs per seed")
    ap.add_argument("--seeds", type=int, default=64)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--ppo-envs", type=int, default=256, help="PPO envs per seed")
    ap.add_argument("--updates", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}), {jax.device_count()} device(s), "
          f"jax {jax.__version__}, {platform.node()}")
    rows = []
    for name in args.envs.split(","):
        rows.append(env_steps(name, args.num_envs, args.seeds, args.steps))
        rows.append(ppo_steps(name, args.ppo_envs, args.seeds, args.updates))
    print("| what | env | envs in total | steps/s | compile s |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['what']} | {r['env']} | {r['envs']:,} | {r['steps_per_s']:,.0f} | "
              f"{r['compile_s']:.1f} |")
    if args.json:
        args.json.write_text(json.dumps({"device": str(dev.device_kind), "rows": rows},
                                        indent=1))
    return rows


if __name__ == "__main__":
    main()
