"""ALE Skiing agent steps per second: through the JAX callback vs the pool stepped directly.

Two questions about the host bridge (`envs/ale_pool.py`):
  1. What does stepping from inside a jitted rollout cost? A tiny MLP policy samples
     actions inside one `lax.scan`, vmapped over seeds x envs, the env stepped by the
     batched `pure_callback` (one host call per agent step). The baseline steps the same
     pool from a Python loop with the same per-frame actions and resets (recorded from the
     rollout), so both emulate exactly the same frames. Overhead = time ratio - 1.
  2. Do the worker processes run in parallel? The same two measurements with 1 and 2
     workers.

Sticky actions are off here (frame skip 4) so the replay's frames are the actions
repeated; the emulation cost does not depend on that. Each number is the median of
`--repeats` timed runs after a warm-up (compile included there, not in the timings).

    python benchmarks/skiing_throughput.py                    # 2 seeds x 8 envs, 1 and 2 workers
    python benchmarks/skiing_throughput.py --seeds 2 --envs 8 --steps 500 --workers 1 2
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402
from envs import skiing as sk  # noqa: E402

FRAMESKIP = 4


def mlp_init(key, sizes=(9, 32, 32, 3)):
    keys = jax.random.split(key, len(sizes) - 1)
    return [
        (jax.random.normal(k, (a, b), jnp.float32) / np.sqrt(a), jnp.zeros((b,), jnp.float32))
        for k, a, b in zip(keys, sizes[:-1], sizes[1:], strict=True)
    ]


def mlp(params, x):
    for w, b in params[:-1]:
        x = jnp.tanh(x @ w + b)
    w, b = params[-1]
    return x @ w + b


def make_rollout(env, params, num_seeds: int, num_envs: int, num_steps: int):
    """Jitted `reset(keys (S,))` and `play(keys, obs, state, weights) -> (actions, done)`:
    the policy and the env in one scan, vmapped over seeds and envs. The reset is apart
    from the timed scan: it creates the emulators (ALE loads a ROM, ~0.1 s each)."""

    def reset_seed(key):
        return jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), params)

    def play_seed(key, obs, state, weights):
        def body(carry, k):
            obs, state = carry
            k_act, k_env = jax.random.split(k)
            action = jax.random.categorical(k_act, mlp(weights, obs)).astype(jnp.int32)
            obs, state, _, _, _, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k_env, num_envs), state, action, params
            )
            return (obs, state), (action, info["episode_done"])

        (obs, state), (actions, done) = jax.lax.scan(
            body, (obs, state), jax.random.split(key, num_steps)
        )
        return (obs, state), (actions, done)

    return jax.jit(jax.vmap(reset_seed)), jax.jit(jax.vmap(play_seed, in_axes=(0, 0, 0, None)))


def replay(pool, actions, done, slots, seq0, first_reset):
    """Step the pool from Python with the rollout's actions and auto-resets:
    `(seconds, last RAM)`.

    `actions`, `done`: (seeds, steps, envs) as the vmapped rollout returns them."""
    t_steps = actions.shape[1]
    actions = actions.transpose(1, 0, 2).reshape(t_steps, -1)
    done = done.transpose(1, 0, 2).reshape(t_steps, -1)
    slots = slots.reshape(-1)
    seq = seq0.reshape(-1).astype(np.int64)
    frames = np.repeat(actions[..., None], FRAMESKIP, axis=-1).astype(np.int8)
    reset = first_reset
    start = time.perf_counter()
    for t in range(t_steps):
        ram, _ = pool.step(slots, seq, reset, frames[t])
        seq = seq + 1
        reset = done[t]
    return time.perf_counter() - start, ram


def cpu_seconds(pids) -> float:
    """User + system CPU time of processes `pids` so far (Linux /proc)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])  # utime, stime
    return total / tick


def measure(num_workers: int, args) -> dict:
    env = envs.make("skiing", num_workers=num_workers)
    params = sk.skiing_params(sk.TARGET_WEIGHTS, sticky_prob=0.0, frameskip=FRAMESKIP)
    reset, play = make_rollout(env, params, args.seeds, args.envs, args.steps)
    weights = mlp_init(jax.random.key(0))
    n = args.seeds * args.envs * args.steps

    def keys(i):
        return jax.random.split(jax.random.key(100 + i), args.seeds)

    t0 = time.perf_counter()
    obs, state = reset(keys(0))  # starts the workers and creates the emulators
    (obs, state), _ = jax.block_until_ready(play(keys(1), obs, state, weights))  # compile
    compile_s = time.perf_counter() - t0
    t_jax, t_py, busy = [], [], []
    for i in range(args.repeats):
        # Snapshot the emulators, so the Python loop can replay the same frames from the
        # same states on emulators of its own.
        blobs = env.pool.get_states(np.asarray(state.slot).reshape(-1))
        first_reset = np.asarray(state.needs_reset).reshape(-1)
        c0, t0 = cpu_seconds(env.pool.worker_pids), time.perf_counter()
        (obs, state), (actions, done) = jax.block_until_ready(
            play(keys(i + 2), obs, state, weights)
        )
        t_jax.append(time.perf_counter() - t0)
        busy.append((cpu_seconds(env.pool.worker_pids) - c0) / t_jax[-1])
        slots, seq = env.pool.set_states(blobs)
        seconds, ram = replay(env.pool, np.asarray(actions), np.asarray(done), slots, seq,
                              first_reset)
        t_py.append(seconds)
        going = ~np.asarray(done)[:, -1].reshape(-1)  # (an ended episode shows the start)
        if not np.array_equal(ram[going], np.asarray(state.ram).reshape(-1, 128)[going]):
            raise AssertionError("the Python replay diverged from the jitted rollout")
    env.close()
    jax_s, py_s = statistics.median(t_jax), statistics.median(t_py)
    return dict(workers=num_workers, compile_s=compile_s, jax_sps=n / jax_s, py_sps=n / py_s,
                overhead=jax_s / py_s - 1.0, busy=statistics.median(busy))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args(argv)
    rows = [measure(w, args) for w in args.workers]
    base = {r["workers"]: r for r in rows}.get(1)
    cpu = platform.processor() or platform.machine()
    print(f"\nALE Skiing, {args.seeds} seeds x {args.envs} envs, {args.steps} steps, frame "
          f"skip {FRAMESKIP}; median of {args.repeats}; {cpu}, jax {jax.__version__}, "
          f"{len(os.sched_getaffinity(0))} cores, load average {os.getloadavg()[0]:.1f}\n")
    print("| workers | jitted rollout (agent steps/s) | Python loop, same frames (steps/s) "
          "| callback overhead | speed-up vs 1 worker (rollout / loop) "
          "| worker CPU s per wall s (rollout) | compile + warm-up (s) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        speed = (f"{r['jax_sps'] / base['jax_sps']:.2f}x / {r['py_sps'] / base['py_sps']:.2f}x"
                 if base else "n/a")
        print(f"| {r['workers']} | {r['jax_sps']:,.0f} | {r['py_sps']:,.0f} | "
              f"{100 * r['overhead']:+.1f}% | {speed} | {r['busy']:.2f} | {r['compile_s']:.1f} |")


if __name__ == "__main__":
    main()
