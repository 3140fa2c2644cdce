"""ALE Skiing agent steps per second: through the JAX callback vs the pool stepped directly.

Two questions about the host bridge (`envs/ale_pool.py`):
  1. What does stepping from inside a jitted rollout cost? `artjax.ppo.rollout` (the
     trainer's rollout) with a tiny MLP policy, vmapped over seeds, the envs stepped by
     the batched `pure_callback`s, in two forms: `plain` (one host call per agent step for
     the whole batch, the policy waiting for the emulators and they for it) and
     `pipelined` (the batch as two half-batches in turn: one half emulates while the
     policy and the env's JAX code run for the other; Skiing's default). The baseline steps
     the same pool from a Python loop with the same per-frame actions and resets (recorded
     from the rollout), so both emulate exactly the same frames. Overhead = time ratio - 1.
  2. Do the worker processes run in parallel? The same measurements with 1 and 2 workers;
     speed-ups are against 1 worker's plain rollout (the loop's against 1 worker's loop).
     With 2 workers also the pool whose worker 0 is the main process itself (`inline`: it
     emulates its share inside the step call instead of waiting for a second process).

The bare loop pays for emulation only, so the overhead above also counts the policy's own
work (a forward pass and a sample a step), which any trainer pays. The `policy loop` column
is the host-driven design such a trainer would use instead of the callback: the same pool
stepped from Python, a jitted policy (RAM features, the same MLP, a categorical sample)
called and waited for on every step, the frames again the rollout's (so the emulation is
the same); `vs policy loop` is the jitted rollout's time over that loop's, minus 1.

Sticky actions are off here (frame skip 4) so the replay's frames are the actions
repeated; the emulation cost does not depend on that. The setups take turns within every
repeat (rollout, then its replay, for each), so each ratio compares runs made side by side,
and every ratio is the median of its per-repeat values (the steps/s columns: medians of
the repeats). Warm-up and compile are not timed.

Where the time of a rollout step goes: `host` is the time inside the pool's calls
(writing the inputs, waking the workers, waiting for their emulation, reading the
outputs; for the pipelined rollout its submits and collects), `outside` the rest of the
step: the policy and the env's JAX code, and `pure_callback`'s own cost (its operand's
`device_put`, the conversions, the hand-over between XLA and Python); the loop pays only
the host part.

    python benchmarks/skiing_throughput.py                    # 2 seeds x 8 envs, 1 and 2 workers
    python benchmarks/skiing_throughput.py --seeds 2 --envs 8 --steps 500 --workers 1 2 \
        --rollouts plain pipelined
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
from artjax import ppo  # noqa: E402
from envs import skiing as sk  # noqa: E402
from envs.ale_pool import CALLBACKS  # noqa: E402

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


def make_rollout(env, params, num_seeds: int, num_envs: int, num_steps: int,
                 pipelined: bool):
    """Jitted `reset(keys (S,))` and `play(keys, obs, state, weights) -> (actions, done)`:
    `artjax.ppo.rollout` (the trainer's rollout, plain or pipelined) with a small MLP
    policy, vmapped over seeds. The reset is apart from the timed rollout: it creates the
    emulators (ALE loads a ROM, ~0.1 s each)."""

    def reset_seed(key):
        return jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), params)

    def play_seed(key, obs, state, weights):
        def policy(o, mask):
            return mlp(weights, o)

        mask = jnp.ones((num_envs, env.num_actions), bool)
        (state, obs, _), traj = ppo.rollout(
            env, params, policy, None, state, obs, mask, key, num_steps,
            pipelined=pipelined,
        )
        return (obs, state), (traj.action.T, traj.episode_done.T)

    return jax.jit(jax.vmap(reset_seed)), jax.jit(jax.vmap(play_seed, in_axes=(0, 0, 0, None)))


def make_host_policy(weights):
    """A jitted `(key, ram (B, 128)) -> actions (B,)`: the rollout's policy (RAM
    features, the MLP, a categorical sample) as a host-driven loop would call it."""

    @jax.jit
    def act(key, ram):
        logits = mlp(weights, jax.vmap(sk.observe_ram)(ram))
        return jax.random.categorical(key, logits)

    return act


def replay(pool, actions, done, slots, seq0, first_reset, policy=None, ram0=None):
    """Step the pool from Python with the rollout's actions and auto-resets:
    `(seconds, last RAM)`. With `policy` (`make_host_policy`), every step first calls it
    on the latest RAM (`ram0` before the first step) and waits for its actions, which are
    then discarded for the recorded ones, so the frames stay the rollout's.

    `actions`, `done`: (seeds, envs, steps) as the vmapped rollout returns them."""
    t_steps = actions.shape[2]
    actions = actions.transpose(2, 0, 1).reshape(t_steps, -1)
    done = done.transpose(2, 0, 1).reshape(t_steps, -1)
    slots = slots.reshape(-1)
    seq = seq0.reshape(-1).astype(np.int64)
    frames = np.repeat(actions[..., None], FRAMESKIP, axis=-1).astype(np.int8)
    reset = first_reset
    ram = ram0
    # One key per step, split apart before the clock (indexing a key array inside the loop
    # would add a JAX dispatch a step that the design being timed does not need).
    keys = list(jax.random.split(jax.random.key(7), t_steps)) if policy is not None else None
    start = time.perf_counter()
    for t in range(t_steps):
        if policy is not None:
            np.asarray(policy(keys[t], ram))  # the host needs the actions before it steps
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


class Setup:
    """One pool of `num_workers` workers, its compiled rollout (plain or pipelined), and
    the rollout's state."""

    def __init__(self, num_workers: int, pipelined: bool, inline: bool, callback: str, args):
        self.workers, self.pipelined, self.callback, self.args = (
            num_workers, pipelined, callback, args)
        self.env = envs.make("skiing", num_workers=num_workers, pipeline=pipelined,
                             inline=inline, callback=callback)
        self.inline = self.env.pool.inline
        params = sk.skiing_params(sk.TARGET_WEIGHTS, sticky_prob=0.0, frameskip=FRAMESKIP)
        reset, self.play = make_rollout(self.env, params, args.seeds, args.envs, args.steps,
                                        pipelined)
        self.weights = mlp_init(jax.random.key(0))
        self.host_policy = make_host_policy(self.weights)
        t0 = time.perf_counter()
        self.obs, self.state = reset(self.keys(0))  # starts the workers, makes the emulators
        (self.obs, self.state), _ = jax.block_until_ready(
            self.play(self.keys(1), self.obs, self.state, self.weights)
        )  # compile
        self.compile_s = time.perf_counter() - t0
        np.asarray(self.host_policy(jax.random.key(0),  # compiled once, before any clock
                                    np.asarray(self.state.ram).reshape(-1, 128)))
        self.rows: list[dict] = []

    def keys(self, i):
        return jax.random.split(jax.random.key(100 + i), self.args.seeds)

    def repeat(self, i: int) -> dict:
        """One timed rollout and the Python replay of its frames."""
        pool, n = self.env.pool, self.args.steps
        # Snapshot the emulators, so the Python loop can replay the same frames from the
        # same states on emulators of its own.
        blobs = pool.get_states(np.asarray(self.state.slot).reshape(-1))
        first_reset = np.asarray(self.state.needs_reset).reshape(-1)
        ram0 = np.asarray(self.state.ram).reshape(-1, 128)
        c0, h0, t0 = cpu_seconds(pool.worker_pids), pool.host_seconds, time.perf_counter()
        (self.obs, self.state), (actions, done) = jax.block_until_ready(
            self.play(self.keys(i + 2), self.obs, self.state, self.weights)
        )
        jax_s = time.perf_counter() - t0
        host_s = pool.host_seconds - h0
        busy = (cpu_seconds(pool.worker_pids) - c0) / jax_s
        actions, done = np.asarray(actions), np.asarray(done)
        going = ~done[:, :, -1].reshape(-1)  # (an ended episode shows the start)
        final_ram = np.asarray(self.state.ram).reshape(-1, 128)
        slots, seq = pool.set_states(blobs)
        py_s, ram = replay(pool, actions, done, slots, seq, first_reset)
        if not np.array_equal(ram[going], final_ram[going]):
            raise AssertionError("the Python replay diverged from the jitted rollout")
        slots, seq = pool.set_states(blobs)
        policy_s, ram = replay(pool, actions, done, slots, seq, first_reset,
                               self.host_policy, ram0)
        if not np.array_equal(ram[going], final_ram[going]):
            raise AssertionError("the policy loop's replay diverged from the jitted rollout")
        row = dict(jax_s=jax_s, py_s=py_s, policy_s=policy_s, busy=busy,
                   host_ms=1e3 * host_s / n, outside_ms=1e3 * (jax_s - host_s) / n,
                   loop_ms=1e3 * py_s / n)
        self.rows.append(row)
        return row


def measure_all(args) -> list[dict]:
    """Every (worker count, rollout) setup in turn within each repeat; per-setup medians,
    the overhead against its own Python replay and the speed-up against 1 worker's plain
    rollout (for the loop: 1 worker's loop)."""
    combos = [(w, p, i, c) for w in args.workers for p in args.rollouts for i in args.inline
              for c in args.callbacks if w > 1 or not i]  # (1 worker: inline means nothing)
    setups = [Setup(w, p, i, c, args) for w, p, i, c in dict.fromkeys(combos)]
    try:
        for i in range(args.repeats):
            for st in setups:
                st.repeat(i)
    finally:
        for st in setups:
            st.env.close()
    n = args.seeds * args.envs * args.steps
    base = {(st.workers, st.pipelined, st.callback): st for st in setups}.get(
        (1, False, args.callbacks[0]))
    out = []
    for st in setups:
        med = {k: statistics.median(r[k] for r in st.rows) for k in st.rows[0]}
        mode = "pipelined" if st.pipelined else "plain"
        r = dict(workers=st.workers, rollout=mode + (", worker 0 inline" if st.inline else ""),
                 callback=st.callback,
                 compile_s=st.compile_s, jax_sps=n / med["jax_s"],
                 py_sps=n / med["py_s"], busy=med["busy"], host_ms=med["host_ms"],
                 outside_ms=med["outside_ms"], loop_ms=med["loop_ms"],
                 overhead=statistics.median(x["jax_s"] / x["py_s"] - 1 for x in st.rows),
                 policy_sps=n / med["policy_s"],
                 vs_policy=statistics.median(x["jax_s"] / x["policy_s"] - 1 for x in st.rows))
        if base is not None:
            r["speedup_jax"] = statistics.median(
                b["jax_s"] / x["jax_s"] for b, x in zip(base.rows, st.rows, strict=True))
            r["speedup_py"] = statistics.median(
                b["py_s"] / x["py_s"] for b, x in zip(base.rows, st.rows, strict=True))
        out.append(r)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--rollouts", nargs="+", default=["plain", "pipelined"],
                    choices=["plain", "pipelined"])
    ap.add_argument("--inline", nargs="+", default=["no", "yes"], choices=["no", "yes"],
                    help="pools with worker 0 in this process (yes) and without (no)")
    ap.add_argument("--callbacks", nargs="+", default=["buffer"], choices=list(CALLBACKS),
                    help="host-call mechanisms (envs.ale_pool.CALLBACKS); speed-ups are "
                         "against the first one's 1-worker plain rollout")
    args = ap.parse_args(argv)
    args.rollouts = [r == "pipelined" for r in args.rollouts]
    args.inline = [i == "yes" for i in args.inline]
    load0 = os.getloadavg()[0]
    rows = measure_all(args)
    cpu = platform.processor() or platform.machine()
    flags = os.environ.get("XLA_FLAGS", "").strip() or "none"
    print(f"\nALE Skiing, {args.seeds} seeds x {args.envs} envs, {args.steps} steps, frame "
          f"skip {FRAMESKIP}; median of {args.repeats}; {cpu}, jax {jax.__version__}, "
          f"{len(os.sched_getaffinity(0))} cores, load average {load0:.1f} before, "
          f"{os.getloadavg()[0]:.1f} after; XLA_FLAGS: {flags}\n")
    print("| workers | rollout | callback | jitted rollout (agent steps/s) "
          "| Python loop, same frames (steps/s) "
          "| callback overhead | speed-up vs 1 worker, plain (rollout / loop) "
          "| rollout step: host + outside (ms) | loop step (ms) "
          "| worker CPU s per wall s (rollout) | compile + warm-up (s) "
          "| policy loop: Python loop + jitted policy (steps/s) | vs policy loop |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        speed = (f"{r['speedup_jax']:.2f}x / {r['speedup_py']:.2f}x"
                 if "speedup_jax" in r else "n/a")
        print(f"| {r['workers']} | {r['rollout']} | {r['callback']} | {r['jax_sps']:,.0f} | "
              f"{r['py_sps']:,.0f} | "
              f"{100 * r['overhead']:+.1f}% | {speed} | "
              f"{r['host_ms']:.2f} + {r['outside_ms']:.2f} | {r['loop_ms']:.2f} | "
              f"{r['busy']:.2f} | {r['compile_s']:.1f} | {r['policy_sps']:,.0f} | "
              f"{100 * r['vs_policy']:+.1f}% |")


if __name__ == "__main__":
    main()
