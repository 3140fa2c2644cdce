"""The reward-difference table of `artjax reproduce` (part `table_d`): D and D_norm per env
(paper section 5.4, appendix B) and EPIC distances, next to the paper's numbers.

For each env's source and target task, `reward_similarity` measures D and D_norm on the
state-action pairs a random legal policy visits in the target task (every action of each
state, legal ones counted) and EPIC between the two rewards on its transitions. Where an ART
run of `reproduce` exists (`OUT/ENV/art/`), it also gives EPIC between each seed's final
adapted reward M + E and the target reward, and between M and the source reward: how close
the teacher's reward models came to what they estimate.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import envs
from artjax.paper import reward_similarity as rs
from artjax.run import launch

# env -> (source task, target task); the paper's (D, D_norm) where it gives them.
TASKS = {"navigation": ("source", "target"), "usar": ("source", "target"),
         "usar10": ("teacher", "rubble_0.5"), "pacman": ("source", "target"),
         "skiing": ("source", "target")}
# Skiing's emulators branch on the host (save, try each action, restore): a few seconds per
# visited step here, so fewer states than the JAX envs' 64 x 128.
HOST_SIZE = (8, 64)
PAPER = {"usar": (0.0011848, 0.0023697), "skiing": (66.67, 0.000741),
         "pacman": (114.0, 0.02286)}
GAMMA = 0.99


def model_tables(run_dir: Path, obs: np.ndarray) -> tuple[list, list]:
    """Per seed, M and M + E of an ART run's final state tabulated on `obs` for every
    action: two lists of (num_states, num_actions) arrays."""

    _, trainer, _, state = launch.open_run(run_dir)
    art = trainer.method
    seeds = jax.tree.leaves(state.params)[0].shape[0]
    actions = jnp.arange(trainer.env.num_actions)

    @jax.jit
    def tables(ms, obs):  # obs an argument: as a constant XLA spent seconds folding it
        def at(a):
            act = jnp.full((obs.shape[0],), a, jnp.int32)
            m = art.reward_net.apply(ms.m_params, obs, act)
            return m, art.adapted_reward(ms, obs, act)

        m, me = jax.vmap(at)(actions)
        return m.T, me.T

    m_tabs, me_tabs = [], []
    for i in range(seeds):
        m, me = tables(jax.tree.map(lambda x, i=i: x[i], state.method_state), obs)
        m_tabs.append(np.asarray(m))
        me_tabs.append(np.asarray(me))
    return m_tabs, me_tabs


def measure(env_name: str, runs: Path | None = None, num_envs: int = 64, steps: int = 128,
            seed: int = 0) -> dict:

    src, tgt = TASKS[env_name]
    env = envs.make(env_name)
    if hasattr(env, "host_state"):
        try:
            pairs = rs.host_state_action_pairs(env, env.task(src), env.task(tgt),
                                               jax.random.PRNGKey(seed),
                                               *(min(a, b) for a, b in
                                                 zip(HOST_SIZE, (num_envs, steps), strict=True)))
        finally:
            env.close()
    else:
        pairs = rs.state_action_pairs(env, env.task(src), env.task(tgt),
                                      jax.random.PRNGKey(seed), num_envs, steps)
    row = {"env": env_name, "source": src, "target": tgt, **rs.reward_difference(pairs)}
    cover = (pairs.s_idx, pairs.action, pairs.next_idx, GAMMA)
    row["epic_source_target"] = rs.epic_tabular(pairs.reward_a, pairs.reward_b, *cover)
    run_dir = runs / env_name / "art" if runs is not None else None
    if run_dir is not None and (run_dir / "config.json").exists():
        try:
            m_tabs, me_tabs = model_tables(run_dir, pairs.obs)
        except Exception as e:  # an unfinished or foreign run: say so, keep the rest
            row["models_error"] = f"{type(e).__name__}: {e}"
        else:
            row["epic_adapted_target"] = [rs.epic_tabular(t, pairs.reward_b, *cover)
                                          for t in me_tabs]
            row["epic_m_source"] = [rs.epic_tabular(t, pairs.reward_a, *cover)
                                    for t in m_tabs]
            row["art_run"] = str(run_dir)
    return row


def _fmt(x) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, list):
        return f"{np.mean(x):.3f} ± {np.std(x):.3f}" if x else "n/a"
    if x == 0:
        return "0"
    return f"{x:.4g}" if abs(x) >= 1e-3 else f"{x:.3e}"


def write(rows: list[dict], out: Path) -> Path:
    lines = [
        "# Reward difference: D, D_norm (paper section 5.4) and EPIC", "",
        "D = mean |R_source(s, a) - R_target(s, a)| over the legal state-action pairs a "
        "uniformly random legal policy visits in the target task (every action of each "
        "visited state, both tasks with the same randomness); D_norm = D / max D(s, a). The "
        "paper counted its pairs by hand (appendix B); ours are measured, so the two agree "
        "in kind, not in the count of pairs. EPIC (Gleave et al. 2021; 0 = the same reward "
        "up to scale and potential shaping, 1 = negated) on the same policy's transitions, "
        "gamma 0.99, D_A uniform. `M + E -> target`: each ART seed's final adapted reward "
        "against the target reward (mean ± sd over seeds); `M -> source`: the source "
        "model against the source reward.", "",
        "| env | tasks | pairs | D | D_norm | paper D | paper D_norm | EPIC source-target | "
        "EPIC M + E -> target | EPIC M -> source |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        paper = PAPER.get(r["env"], (None, None))
        lines.append(
            f"| {r['env']} | {r['source']} vs {r['target']} | {r['pairs']:,} | {_fmt(r['D'])} "
            f"| {_fmt(r['D_norm'])} | {_fmt(paper[0])} | {_fmt(paper[1])} | "
            f"{_fmt(r['epic_source_target'])} | {_fmt(r.get('epic_adapted_target'))} | "
            f"{_fmt(r.get('epic_m_source'))} |"
        )
    for r in rows:
        if "models_error" in r:
            lines.append(f"\n{r['env']}: the ART run's models could not be read "
                         f"({r['models_error']}).")
    if any(r["env"] == "skiing" for r in rows):
        lines.append("\nSkiing: each visited state's emulators are saved (ALE cloneState) and "
                     "every action tried from a restored copy, then the policy's own action "
                     f"taken from another copy; {HOST_SIZE[0]} envs x {HOST_SIZE[1]} steps.")
    path = out / "table_d.md"
    path.write_text("\n".join(lines) + "\n")

    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    (out / "table_d.json").write_text(json.dumps(
        [{k: clean(v) for k, v in r.items()} for r in rows], indent=1) + "\n")
    return path


def _has_ale() -> bool:
    import importlib.util

    return importlib.util.find_spec("ale_py") is not None


ENVS = ("navigation", "usar", "usar10", "pacman") + (("skiing",) if _has_ale() else ())


def run(out: Path, env_names=None, log=print, **kwargs) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in env_names or ENVS:
        rows.append(measure(name, runs=out, **kwargs))
        log(f"[table_d] {name}: D {rows[-1]['D']:.4g}, D_norm {rows[-1]['D_norm']:.4g}")
    return write(rows, out)
