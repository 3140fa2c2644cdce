"""Does up-weighting non-zero rewards help the reward model on USAR's sparse rewards?

Collects D_T with a trained source teacher in USAR's source task (victim reward only) and
D_S-like data with the same teacher in the target task (rubble 0.5 + victim), then fits
M on D_T and M + E (E on D_S, to r - M) for `nonzero_weight` 1, 3 and 10 (3 data seeds
each), and reports held-out errors on the non-zero and zero rewards apart.

    python benchmarks/reward_model_weighting.py --teacher teachers/usar-source-XXXX
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def collect(env, params, teacher, key, steps, num_envs=64):
    from artjax import ppo, reward_model

    net = teacher.network

    def policy(obs, mask):
        return net.apply(teacher.params, obs, mask)[0]

    k_reset, k_roll = jax.random.split(key)
    obs, st = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, num_envs), params)
    mask = jax.vmap(env.action_mask, in_axes=(0, None))(st, params)
    _, traj = jax.jit(
        lambda st, obs, mask, k: ppo.rollout(env, params, policy, None, st, obs, mask, k,
                                             steps // num_envs)
    )(st, obs, mask, k_roll)
    return reward_model.Samples(obs=traj.obs.reshape((-1, *traj.obs.shape[2:])),
                                action=traj.action.reshape(-1), reward=traj.reward.reshape(-1))


def main() -> int:
    import envs
    from artjax import presets, reward_model
    from artjax.run import teachers

    ap = argparse.ArgumentParser()
    ap.add_argument("--teacher", required=True, help="a USAR source-task teacher run directory")
    ap.add_argument("--steps", type=int, default=65_536)
    ap.add_argument("--weights", default="1,3,10")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    env = envs.make("usar")
    teacher = teachers.load_teacher(args.teacher)
    base = presets.preset("usar").reward_model
    net = reward_model.RewardNet(base, env.num_actions, len(env.observation_shape))
    out = []
    for seed in range(args.seeds):
        k_t, k_s, k_m, k_e = jax.random.split(jax.random.PRNGKey(seed), 4)
        d_t = collect(env, env.task("source"), teacher, k_t, args.steps)
        d_s = collect(env, env.task("target"), teacher, k_s, args.steps)
        for w in [float(x) for x in args.weights.split(",")]:
            cfg = replace(base, nonzero_weight=w)
            fit = jax.jit(lambda p, s, k, t=None, r=None, cfg=cfg: reward_model.fit(
                net, p, s, None, k, cfg, targets=t, rewards=r))
            m0 = reward_model.init_params(net, k_m, d_t.obs[:1])
            m, mm = fit(m0, d_t, k_m)
            residual = d_s.reward - net.apply(m, d_s.obs, d_s.action)
            e0 = reward_model.scale_head(reward_model.init_params(net, k_e, d_t.obs[:1]), 0.0)
            _, em = fit(e0, d_s, k_e, residual, d_s.reward)
            row = {"seed": seed, "nonzero_weight": w,
                   "d_t_nonzero_fraction": float(np.mean(np.asarray(d_t.reward) != 0)),
                   "d_s_nonzero_fraction": float(np.mean(np.asarray(d_s.reward) != 0)),
                   **{f"m_{k}": float(v) for k, v in mm.items()},
                   **{f"me_{k}": float(v) for k, v in em.items()}}
            out.append(row)
            print(f"seed {seed} weight {w:>4}: M on D_T nonzero {row['m_holdout_nonzero_loss']:.4f}"
                  f" zero {row['m_holdout_zero_loss']:.5f} | M+E on D_S nonzero "
                  f"{row['me_holdout_nonzero_loss']:.4f} zero {row['me_holdout_zero_loss']:.5f}",
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
