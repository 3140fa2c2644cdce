"""The authors' shipped teachers evaluated in artjax's environments, against SPEC.md.

A policy behaves as trained only where the environment agrees with the one it was trained
in, so this table is the first part of `artjax reproduce`: a direct check of our USAR and
navigation against the authors' (SPEC.md's measured references in the last column).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax

import envs
from artjax.paper import authors_teachers
from artjax.run.evaluate import evaluate_policy, summarise

# (env, policy, task, reference from SPEC.md)
CHECKS = (
    ("usar", "14room_ignore_rubble", "target", "0.95-0.97 return, victim 90%, rubble 30%"),
    ("usar", "14room_remove_rubble", "target", "1.04 return, victim 90%, rubble 48%"),
    ("usar", "random", "target", "0.17 return"),
    ("usar", "14room_ignore_rubble", "source", "(teacher in its own task)"),
    ("usar10", "more_rubble_10rubble_perfect", "teacher", "(10-rubble teacher, own task)"),
    ("usar10", "more_rubble_10rubble_perfect", "rubble_0.5", "(student task 0.5)"),
    ("navigation", "bidirection_tl", "source", "paper: 15 steps, 100%, 0.89"),
    ("navigation", "bidirection_tl", "target", "paper: 85 steps, 0.14"),
    ("navigation", "bidirection_br", "target", "100%, 0.86, 15.2 steps"),
    ("pacman", "pacman_avoider", "target", "1712 +- 26 return, 72% food"),
    ("pacman", "pacman_chaser", "target", "754 +- 20 return, 39% food"),
)


def run(out: Path, episodes: int = 200, seed: int = 0, log=print) -> list[dict]:
    """Evaluate every check; write `authors_teachers.json` and `.md` under `out`. A table
    already there for the same checks, episodes and seed is kept (a rerun skips it)."""
    out.mkdir(parents=True, exist_ok=True)
    done = out / "authors_teachers.json"
    wanted = [(e, p, t, episodes, seed) for e, p, t, _ in CHECKS]
    if done.exists():
        try:
            old = json.loads(done.read_text())
            have = [(r["env"], r["policy"], r["task"], r["episodes"], r.get("seed")) for r in old]
        except (ValueError, KeyError, TypeError):
            have = None
        if have == wanted:
            log(f"  finished earlier: {done}")
            (out / "authors_teachers.md").write_text(to_markdown(old))
            return old
    rows = []
    for env_name, policy, task, reference in CHECKS:
        t0 = time.perf_counter()
        env = envs.make(env_name)
        stats = evaluate_policy(
            env, env.task(task), authors_teachers.make_sampler(policy), jax.random.key(seed),
            episodes,
        )
        row = {"env": env_name, "policy": policy, "task": task, "episodes": episodes,
               "seed": seed, "reference": reference, **summarise(stats)}
        rows.append(row)
        log(f"  {env_name:>10} {policy:>28} on {task:<11} return {row['episode_return']:.3f}"
            f" +- {row['episode_return_se']:.3f}  ({time.perf_counter() - t0:.0f} s)")
    (out / "authors_teachers.json").write_text(json.dumps(rows, indent=1))
    (out / "authors_teachers.md").write_text(to_markdown(rows))
    return rows


def to_markdown(rows: list[dict]) -> str:
    lines = [
        "# The authors' shipped teachers in artjax's environments",
        "",
        "Stochastic policy (sampled), one episode per env copy, mean +- standard error.",
        "",
        "| env | policy | task | episodes | return | length | statistics | SPEC.md reference |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        extra = ", ".join(
            [f"{k} {100 * r[k]:.0f}%" for k in ("victim_found", "rubble_removed",
                                               "goal_reached", "food_eaten_fraction", "won",
                                               "died") if k in r]
            + [f"ghosts_eaten {r['ghosts_eaten']:.2f}" for _ in [0] if "ghosts_eaten" in r]
        )
        lines.append(
            f"| {r['env']} | {r['policy']} | {r['task']} | {r['episodes']} | "
            f"{r['episode_return']:.3f} +- {r['episode_return_se']:.3f} | "
            f"{r['episode_length']:.1f} | {extra} | {r['reference']} |"
        )
    return "\n".join(lines) + "\n"
