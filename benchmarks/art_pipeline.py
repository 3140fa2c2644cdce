"""The training pipeline per method on one env: compile time, recompilation, ART's time split.

For each method the env's preset (its networks, batch sizes, reward-model data and the
teacher's adaptation iterations) runs `--updates` chunks of one update each, one seed, with
the schedule moved so that ART adapts once, after update 3: chunks 1-2 advise and keep D_S,
chunk 3 adapts, chunks 4-5 only advise. Measured:

- compile time (jax.monitoring's trace, lowering and XLA compile durations) of `init` and
  of each chunk program, the first chunk's included: no persistent compilation cache;
- recompilation: every chunk program is wrapped in `chex.assert_max_traces(n=1)`, and a
  chunk whose plan was already compiled must trigger no XLA compile (monitoring events);
- for the adapting methods (art, art_joint), `--repeats` more passes with the compiled
  programs (medians): `init` (D_T collected with the teacher and M fitted: ART's
  reward-model fitting), student chunks, and the adaptation chunk (E fitted on D_S, then
  the teacher's PPO iterations, plus that chunk's own student update, subtracted), and the
  share of fitting in the pass; then the same shares projected onto the preset's whole
  schedule (its updates by kind and its adaptations, each at the measured cost);
- the process's peak RSS.

Teachers: the store's (`teachers/`, `artjax teacher`) if a finished one exists for the env's
source task, else an untrained one initialised in memory (the timings do not depend on how
good it is; `--teachers untrained` forces it). The JSON says which.

    python benchmarks/art_pipeline.py --env usar --json /tmp/art_usar.json
    python benchmarks/art_pipeline.py --env navigation --quick      # seconds, tiny sizes
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import chex  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs  # noqa: E402
from artjax import config as C  # noqa: E402
from artjax import methods, presets  # noqa: E402
from artjax.run import teachers  # noqa: E402
from artjax.train import make_train  # noqa: E402

METHODS = ("no_advice", "non_adaptive", "art", "iaa", "kickstarting", "distill_reward",
           "finetune", "art_joint")
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")
BACKEND_COMPILE = COMPILE_EVENTS[2]


class CompileLog:
    """Collects JAX's compile events (durations and the function names) while active."""

    def __init__(self):
        self.events: list[tuple[str, float, str]] = []
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, **kwargs):
        if event in COMPILE_EVENTS:
            self.events.append((event, float(duration), str(kwargs.get("fun_name", ""))))

    def mark(self) -> int:
        return len(self.events)

    def since(self, mark: int) -> dict:
        ev = self.events[mark:]
        return {"compile_s": sum(d for _, d, _ in ev),
                "xla_compiles": sum(1 for e, _, _ in ev if e == BACKEND_COMPILE),
                "compiled": sorted({f for e, _, f in ev if e == BACKEND_COMPILE})}


def bench_config(env_name: str, method: str, updates: int, quick: bool) -> C.RunConfig:
    """The env's preset, one seed, one update per chunk, ART's one adaptation after update 3
    (`quick`: small batches, data and iterations as well)."""
    cfg = presets.preset(env_name)
    ppo, adapt, rm = cfg.ppo, cfg.adapt, cfg.reward_model
    if quick:
        ppo = replace(ppo, num_envs=8, rollout_length=16, minibatch_size=64, num_epochs=2)
        adapt = replace(adapt, iterations=2, teacher_ppo=replace(
            adapt.teacher_ppo, num_envs=8, rollout_length=16, minibatch_size=64, num_epochs=2))
        rm = replace(rm, teacher_steps=512, buffer_size=1024, epochs=2, minibatch_size=64)
    b = ppo.batch_size
    adapt = replace(adapt, start=int(2.5 * b), window=b, every=b // 2)
    cfg = replace(cfg, method=method, seeds=1, chunk_updates=1, total_steps=updates * b,
                  ppo=ppo, adapt=adapt, reward_model=rm, out="/nonexistent/not-written")
    return C.validate(cfg)


def untrained_teacher(env, cfg: C.RunConfig) -> methods.Teacher:
    """A freshly initialised policy with the student's (the preset's) network."""
    trainer = make_train(env, replace(cfg, method="no_advice"))
    obs, state = env.reset(jax.random.PRNGKey(1000), env.task(cfg.teacher_task))
    mask = env.action_mask(state, env.task(cfg.teacher_task))
    params = trainer.network.init(jax.random.PRNGKey(1001), obs[None], mask[None])
    return methods.Teacher(network=trainer.network, params=params, task=cfg.teacher_task)


def get_teacher(env, env_name: str, cfg: C.RunConfig, which: str):
    """`(teacher, description)`: the store's finished source teacher, or an untrained one."""
    if which != "untrained":
        store = teachers.teacher_config(env_name, cfg.teacher_task,
                                        root=ROOT / "teachers").out
        if teachers.is_complete(store):
            teacher = teachers.load_teacher(store)
            if teacher.network.cfg == cfg.ppo.network:
                return teacher, f"store: {Path(store).relative_to(ROOT)}"
        if which == "store":
            raise SystemExit(f"no finished teacher at {store}; train it with `artjax teacher "
                             f"--env {env_name} --task {cfg.teacher_task}`")
    return untrained_teacher(env, cfg), "untrained (initialised in memory)"


def plan_name(plan) -> str:
    """A plan as text, e.g. `advise+record x1, advise+record+adapt x1`."""
    parts = []
    for flags, count in plan:
        on = [f for f in ("advise", "record", "adapt") if getattr(flags, f)]
        parts.append(f"{'+'.join(on) or 'plain'} x{count}")
    return ", ".join(parts)


def block(tree):
    return jax.block_until_ready(tree)


def bench_method(env_name: str, method: str, args, log: CompileLog, teacher, tdesc: str):
    env = envs.make(env_name)
    cfg = bench_config(env_name, method, args.updates, args.quick)
    env_params = env.task(cfg.task)
    trainer = make_train(env, cfg, teacher if method in C.TEACHER_METHODS else None)
    chex.clear_trace_counter()
    traces: dict[str, int] = {}

    init_fn = jax.jit(jax.vmap(lambda k: trainer.init(k, env_params)))
    chunk_fns: dict = {}

    def chunk_fn(plan):
        if plan not in chunk_fns:
            name = f"{env_name}_{method}_chunk{len(chunk_fns)}"

            def one(state, plan=plan, name=name):
                traces[name] = traces.get(name, 0) + 1
                return trainer.run_chunk(state, env_params, plan)

            one.__name__ = name  # chex counts traces per (source, name)
            chunk_fns[plan] = (name, jax.jit(jax.vmap(chex.assert_max_traces(one, n=1))))
        return chunk_fns[plan]

    def one_pass(seed: int, first: bool) -> dict:
        keys = jnp.stack([jax.random.PRNGKey(seed)])
        mark, t0 = log.mark(), time.perf_counter()
        state = block(init_fn(keys))
        out = {"init_s": time.perf_counter() - t0, "init_compile": log.since(mark), "chunks": []}
        seen = set()
        for c in range(trainer.num_chunks):
            plan = trainer.chunk_plan(c)
            name, fn = chunk_fn(plan)
            mark, t0 = log.mark(), time.perf_counter()
            state, metrics = block(fn(state))
            wall = time.perf_counter() - t0
            comp = log.since(mark)
            out["chunks"].append({
                "chunk": c, "program": name, "plan": plan_name(plan),
                "adapt": any(f.adapt for f, _ in plan), "updates": sum(n for _, n in plan),
                "wall_s": wall, "compile_s": comp["compile_s"],
                "xla_compiles": comp["xla_compiles"], "compiled": comp["compiled"],
                "program_seen_before": name in seen or not first,
            })
            seen.add(name)
        return out

    first = one_pass(0, first=True)
    chunks = first["chunks"]
    recompiles = [c for c in chunks if c["program_seen_before"] and c["xla_compiles"]]
    row = {
        "method": method, "teacher": tdesc if method in C.TEACHER_METHODS else None,
        "config": {"batch": cfg.ppo.batch_size, "updates": trainer.total_updates,
                   "network": cfg.ppo.network.kind, "teacher_steps": cfg.reward_model.teacher_steps,
                   "adapt_iterations": cfg.adapt.iterations,
                   "teacher_batch": cfg.adapt.teacher_ppo.batch_size},
        "init_compile_s": first["init_compile"]["compile_s"],
        "first_chunk_compile_s": chunks[0]["compile_s"],
        "first_chunk_wall_s": chunks[0]["wall_s"],
        "programs": {c["program"]: {"plan": c["plan"], "compile_s": c["compile_s"]}
                     for c in chunks if not c["program_seen_before"]},
        "compile_total_s": first["init_compile"]["compile_s"] + sum(
            c["compile_s"] for c in chunks),
        "chunks": chunks,
        "traces": traces,
        "rechecked_chunks": sum(c["program_seen_before"] for c in chunks),
        "recompiled": bool(recompiles),
        "first_pass_wall_s": first["init_s"] + sum(c["wall_s"] for c in chunks),
    }
    if method in C.ADAPTING_METHODS:
        passes = [one_pass(100 + r, first=False) for r in range(args.repeats)]
        extra = [c for p in passes for c in p["chunks"] if c["xla_compiles"]]
        row["recompiled"] = row["recompiled"] or bool(extra)
        row["rechecked_chunks"] += sum(len(p["chunks"]) for p in passes)
        row["split"] = split(passes)
        row["split"]["first_pass_fit_fraction"] = first["init_s"] / row["first_pass_wall_s"]
        row["projection"] = project(env, env_name, method, row["split"], teacher, args.quick)
    row["max_traces"] = max(traces.values()) if traces else 0
    return row


def split(passes: list[dict]) -> dict:
    """Medians over passes of ART's time split (compiled programs: no compile inside)."""

    def med(f):
        return statistics.median(f(p) for p in passes)

    def student(p):
        return [c["wall_s"] / c["updates"] for c in p["chunks"] if not c["adapt"]]

    def record_update(p):  # the student update of an adaptation chunk: as a recording one
        rec = [c["wall_s"] / c["updates"] for c in p["chunks"]
               if not c["adapt"] and "record" in c["plan"]]
        return statistics.median(rec or student(p))

    def adapt(p):
        return sum(c["wall_s"] - c["updates"] * record_update(p) for c in p["chunks"]
                   if c["adapt"])

    def total(p):
        return p["init_s"] + sum(c["wall_s"] for c in p["chunks"])

    def by_plan(p):
        out: dict[str, list] = {}
        for c in p["chunks"]:
            if not c["adapt"]:
                out.setdefault(c["plan"].rsplit(" x", 1)[0], []).append(c["wall_s"] / c["updates"])
        return {k: statistics.median(v) for k, v in out.items()}

    plans = [by_plan(p) for p in passes]
    per_update = {k: statistics.median(p[k] for p in plans if k in p) for k in plans[0]}
    return {
        "repeats": len(passes),
        "fit_s": med(lambda p: p["init_s"]),
        "student_s": med(lambda p: sum(c["wall_s"] for c in p["chunks"] if not c["adapt"])
                         + sum(c["updates"] * record_update(p) for c in p["chunks"]
                               if c["adapt"])),
        "adapt_s": med(adapt),
        "total_s": med(total),
        "fit_fraction": med(lambda p: p["init_s"] / total(p)),
        "student_update_s": per_update,
        "adaptations": sum(c["adapt"] for c in passes[0]["chunks"]),
    }


def project(env, env_name: str, method: str, sp: dict, teacher, quick: bool) -> dict:
    """The split over the preset's whole schedule (one seed): each of its updates at the
    measured cost of its kind, each adaptation at the measured one."""
    cfg = C.validate(replace(presets.preset(env_name), method=method, seeds=1))
    trainer = make_train(env, cfg, teacher)
    counts: dict[str, int] = {}
    for u in range(1, trainer.total_updates + 1):
        f = trainer.flags(u)
        on = "+".join(x for x in ("advise", "record") if getattr(f, x)) or "plain"
        counts[on] = counts.get(on, 0) + 1
    per = sp["student_update_s"]
    fallback = per.get("advise") or statistics.median(per.values())
    # The plain updates after the cut-off: costed as advising ones (an upper bound).
    student = sum(n * per.get(k, fallback) for k, n in counts.items())
    adaptations = len(trainer.adaptation_updates())
    adapt = adaptations * sp["adapt_s"] / max(sp["adaptations"], 1)
    total = sp["fit_s"] + student + adapt
    return {"updates": counts, "adaptations": adaptations, "fit_s": sp["fit_s"],
            "student_s": student, "adapt_s": adapt, "total_s": total,
            "fit_fraction": sp["fit_s"] / total,
            "at_preset_scale": not quick,
            "note": "plain updates costed as advising ones" if "plain" in counts and
                    "plain" not in per else ""}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="navigation", choices=("navigation", "usar", "pacman"))
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--updates", type=int, default=5, help="chunks of one update each")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes (adapting methods)")
    ap.add_argument("--teachers", choices=("auto", "store", "untrained"), default="auto")
    ap.add_argument("--quick", action="store_true", help="tiny batches and data (smoke test)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.updates < 5:
        ap.error("--updates: at least 5 (ART adapts after update 3; 2 chunks per plan)")
    jax.config.update("jax_enable_compilation_cache", False)  # compile times, not cache hits
    log = CompileLog()
    env = envs.make(args.env)
    teacher, tdesc = get_teacher(env, args.env, bench_config(args.env, "non_adaptive",
                                                             args.updates, args.quick),
                                 args.teachers)
    rows = []
    print(f"{args.env}: teacher {tdesc}", flush=True)
    for m in args.methods.split(","):
        t0 = time.perf_counter()
        row = bench_method(args.env, m, args, log, teacher, tdesc)
        rows.append(row)
        line = (f"{args.env:>10} {m:>14}: compile init {row['init_compile_s']:5.1f} s, first "
                f"chunk {row['first_chunk_compile_s']:5.1f} s, {len(row['programs'])} "
                f"program(s), max traces {row['max_traces']}, recompiled {row['recompiled']}")
        if "split" in row:
            s, pr = row["split"], row["projection"]
            line += (f"; fit {s['fit_s']:.2f} s, student {s['student_s']:.2f} s, adapt "
                     f"{s['adapt_s']:.2f} s: fit {100 * s['fit_fraction']:.1f}% (preset "
                     f"schedule: {100 * pr['fit_fraction']:.1f}%)")
        print(line + f"  [{time.perf_counter() - t0:.0f} s]", flush=True)
    out = {"env": args.env, "teacher": tdesc, "quick": args.quick, "seeds": 1,
           "repeats": args.repeats, "updates": args.updates, "backend": jax.default_backend(),
           "methods": rows,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    print(f"peak RSS {out['peak_rss_mb']:.0f} MB")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
