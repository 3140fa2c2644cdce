"""The authors' shipped USAR reward model applied directly and in `reward_model.predict`'s
blocks (how ART scores D_T and D_S with it): microseconds per sample of each.

    python benchmarks/shipped_m_predict.py [--samples 20000] [--blocks 256,2048]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs  # noqa: E402
from artjax import reward_model  # noqa: E402
from artjax.nn.authors import authors_reward_model  # noqa: E402


def per_sample_us(fn, *args) -> float:
    jax.block_until_ready(fn(*args))  # compile
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return (time.perf_counter() - t) / args[-1].shape[0] * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20_000)
    ap.add_argument("--blocks", default="256,2048")
    args = ap.parse_args(argv)
    env = envs.make("usar")
    net, params, _ = authors_reward_model("usar_wgt10-15", 3)
    keys = jax.random.split(jax.random.PRNGKey(0), args.samples)
    obs, _ = jax.vmap(env.reset, in_axes=(0, None))(keys, env.task("source"))
    action = jnp.zeros((args.samples,), jnp.int32)
    for n in (320, 2048):
        us = per_sample_us(jax.jit(net.apply), params, obs[:n], action[:n])
        print(f"direct, {n} samples at once: {us:.0f} us a sample")
    for block in (int(b) for b in args.blocks.split(",")):
        fn = jax.jit(lambda o, a, b=block: reward_model.predict(net, params, o, a, b))
        us = per_sample_us(fn, obs, action)
        print(f"predict, {args.samples} samples in blocks of {block}: {us:.0f} us a sample")
    return 0


if __name__ == "__main__":
    sys.exit(main())
