"""Throughput at accelerator-sized batches: env steps/s and PPO steps/s with many seeds.

Run by `benchmarks/gpu_check.sh` on a GPU; on the CPU at small sizes as a smoke test. The
parts, in order, each a row printed (and written to `--json`) as soon as it is done, so a
run cut short by its time limit keeps what it measured (the order: every env's stepping,
the first env's PPO, the CNN rows, the other envs' PPO):

- `env`: random legal actions in one jitted scan over `vmap(step)`, `--num-envs` envs a
  seed x `--seeds` seeds, for each of `--envs`;
- `ppo`: the env's preset (its network and schedule) with `--ppo-envs` envs a seed and
  `--seeds` seeds vmapped, timed over `--updates` updates after a first, compiling one;
- `cnn`: PPO on USAR with the authors' CNN at SPEC.md's USAR settings (64 envs x 128
  steps a seed), `--cnn-seeds` seeds vmapped, once for each of `--cnn-algorithms` (how
  the 2x2 convolutions are computed, `NetworkConfig.conv_algorithm`: `auto` picks by
  what was measured on the CPU, so this row is how a GPU run learns which to use), with
  the nominal FLOP rate (the convolutions counted as direct ones, as `ppo_throughput`).

A part that raises is reported as a row with its error and the run goes on; parts that
would start after `--deadline-s` seconds are skipped (listed as such). Exit status 1 if
any part failed.

    python benchmarks/scale_throughput.py --num-envs 64 --seeds 2 --ppo-envs 16 \
        --cnn-seeds 1 --cnn-envs 8 --updates 1 --steps 20     # CPU smoke test
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import traceback
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402
from artjax import config as C  # noqa: E402
from artjax import presets
from artjax.nn.networks import count_flops  # noqa: E402
from artjax.train import make_train  # noqa: E402
from benchmarks.env_throughput import jax_runner  # noqa: E402
from benchmarks.ppo_throughput import forwards_per_step  # noqa: E402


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


def _time_ppo(env, cfg: C.RunConfig, updates: int) -> tuple[float, float]:
    """(first update's seconds, compile included; the median of `updates` more)."""
    trainer = make_train(env, cfg)
    keys = jnp.stack([jax.random.PRNGKey(s) for s in range(cfg.seeds)])
    state = jax.jit(jax.vmap(trainer.init))(keys)
    chunk = jax.jit(jax.vmap(trainer.run_chunk))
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
    return first, sorted(times)[len(times) // 2]


def ppo_steps(name: str, ppo_envs: int, seeds: int, updates: int) -> dict:
    cfg = presets.preset(name)
    ppo = replace(cfg.ppo, num_envs=ppo_envs)
    if ppo.batch_size % ppo.minibatch_size:
        ppo = replace(ppo, minibatch_size=ppo.rollout_length)
    cfg = C.validate(replace(cfg, seeds=seeds, chunk_updates=1, ppo=ppo))
    first, per_update = _time_ppo(envs.make(name), cfg, updates)
    return {"what": "ppo", "env": name, "network": cfg.ppo.network.kind,
            "envs": ppo_envs * seeds, "seeds": seeds,
            "steps_per_s": seeds * cfg.ppo.batch_size / per_update,
            "update_s": per_update, "compile_s": first - per_update}


def cnn_steps(algorithm: str, seeds: int, updates: int, num_envs: int = 64) -> dict:
    """PPO on USAR with the authors' CNN (SPEC.md's USAR settings; `num_envs` 64)
    computing its 2x2 convolutions by `algorithm`."""
    cfg = presets.preset("usar")
    net = C.NetworkConfig(kind="authors_cnn", hidden=(), conv_algorithm=algorithm)
    cfg = C.validate(replace(cfg, seeds=seeds, chunk_updates=1,
                             ppo=replace(cfg.ppo, network=net, num_envs=num_envs)))
    env = envs.make("usar")
    first, per_update = _time_ppo(env, cfg, updates)
    steps_per_s = seeds * cfg.ppo.batch_size / per_update
    flops = count_flops(net, env.observation_shape, env.num_actions)
    flops_per_s = flops * forwards_per_step(cfg.ppo.num_epochs) * steps_per_s
    return {"what": "cnn", "env": "usar", "network": f"authors_cnn ({algorithm})",
            "envs": cfg.ppo.num_envs * seeds, "seeds": seeds, "steps_per_s": steps_per_s,
            "update_s": per_update, "compile_s": first - per_update,
            "nominal_gflops_per_s": flops_per_s / 1e9}


def _peak_bytes(dev) -> int | None:
    try:
        stats = dev.memory_stats()
    except Exception:  # noqa: BLE001 (not every backend keeps them)
        return None
    return (stats or {}).get("peak_bytes_in_use")


def _parts(args) -> list[tuple[str, callable]]:
    """The parts in the order they run: every env's stepping (quick to compile), the first
    env's PPO, the CNN rows, then the other envs' PPO, so that a run cut short by the
    deadline has measured a bit of everything before the rest."""
    names = args.envs.split(",")
    env_parts = [(f"env {n}", lambda n=n: env_steps(n, args.num_envs, args.seeds, args.steps))
                 for n in names]
    ppo_parts = [(f"ppo {n}", lambda n=n: ppo_steps(n, args.ppo_envs, args.seeds, args.updates))
                 for n in names]
    cnn_parts = [(f"cnn {a}", lambda a=a: cnn_steps(a, args.cnn_seeds, args.updates,
                                                     args.cnn_envs))
                 for a in args.cnn_algorithms.split(",") if a]
    return env_parts + ppo_parts[:1] + cnn_parts + ppo_parts[1:]


def _row_line(r: dict) -> str:
    if "error" in r or "skipped" in r:
        return f"| {r['part']} | - | - | - | - | {r.get('error') or r['skipped']} |"
    gflops = r.get("nominal_gflops_per_s")
    extra = f"{gflops:,.0f} GFLOP/s (nominal)" if gflops else ""
    peak = r.get("peak_bytes")
    if peak:
        extra += f"{'; ' if extra else ''}peak memory {peak / 2**30:.1f} GiB"
    return (f"| {r['part']} | {r.get('network', '-')} | {r['envs']:,} | "
            f"{r['steps_per_s']:,.0f} | {r['compile_s']:.1f} | {extra} |")


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", default="usar,navigation,pacman")
    ap.add_argument("--num-envs", type=int, default=4096, help="env-stepping envs per seed")
    ap.add_argument("--seeds", type=int, default=64)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--ppo-envs", type=int, default=256, help="PPO envs per seed")
    ap.add_argument("--cnn-seeds", type=int, default=16)
    ap.add_argument("--cnn-envs", type=int, default=64,
                    help="the CNN rows' envs per seed (SPEC.md's USAR: 64)")
    ap.add_argument("--cnn-algorithms", default="im2col,winograd",
                    help="comma-separated conv_algorithm values ('' for no CNN rows)")
    ap.add_argument("--updates", type=int, default=3)
    ap.add_argument("--deadline-s", type=float, default=None,
                    help="skip the parts that would start after this many seconds")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    for a in [a for a in args.cnn_algorithms.split(",") if a]:
        if a not in ("auto", "im2col", "winograd"):
            ap.error(f"--cnn-algorithms: {a!r} is not a conv_algorithm "
                     "(auto, im2col, winograd)")
    start = time.perf_counter()
    dev = jax.devices()[0]
    info = {"device": str(dev.device_kind), "platform": dev.platform,
            "device_count": jax.device_count(), "jax": jax.__version__,
            "host": platform.node(), "args": {k: str(v) for k, v in vars(args).items()}}
    print(f"device: {info['device']} ({info['platform']}), {info['device_count']} "
          f"device(s), jax {info['jax']}, {info['host']}", flush=True)
    print("| part | network | envs in total | steps/s | compile s | notes |", flush=True)
    print("|---|---|---|---|---|---|", flush=True)
    rows = []
    for label, run in _parts(args):
        elapsed = time.perf_counter() - start
        if args.deadline_s is not None and elapsed > args.deadline_s:
            row = {"part": label, "skipped": f"skipped: {elapsed:.0f} s past the deadline"}
        else:
            try:
                row = {"part": label, **run(), "peak_bytes": _peak_bytes(dev)}
            except Exception as e:  # noqa: BLE001 (report the part, measure the rest)
                traceback.print_exc()
                row = {"part": label, "error": f"{type(e).__name__}: {e}"[:300]}
        row["elapsed_s"] = time.perf_counter() - start
        rows.append(row)
        print(_row_line(row), flush=True)
        if args.json:  # after every part: a run stopped by its time limit keeps its rows
            args.json.write_text(json.dumps({**info, "rows": rows}, indent=1))
    print(f"total {time.perf_counter() - start:.0f} s", flush=True)
    if any("error" in r for r in rows):
        raise SystemExit(1)
    return rows


if __name__ == "__main__":
    main()
