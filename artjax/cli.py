"""The `artjax` command line (also `python -m artjax`).

    artjax train --env navigation --task target --seeds 5 --total-steps 300000 --out runs/nav
    artjax train --resume runs/nav                # continue a stopped run
    artjax evaluate runs/nav --episodes 1000      # eval.json: statistics per seed, aggregated
    artjax evaluate runs/ski --task target        # on another task: eval_target.json
    artjax reproduce --scale cpu --out results/   # every part of the paper that exists so far
    artjax envs                                   # the environments and their tasks
    artjax plot results/usar --methods art,iaa --figure fig5   # redraw from metric files
    artjax teacher --env usar --task source       # train (or finish) a teacher in the store
    artjax compare --env usar --methods art,non_adaptive,ideal,no_advice --seeds 5 --out runs/usar

`train` takes every field of `artjax.config.RunConfig` as a flag, generated from the
dataclasses (`--seeds 5`, `--ppo.lr 3e-4`, `--ppo.network.hidden "[128, 128]"`); the
precedence is env preset < `--config FILE` < flags.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

# Parts of `reproduce` that exist so far, in order; the others are listed as not yet available.
PARTS = ("teachers", "fig11", "fig3", "fig5", "fig12", "fig6", "table_d", "fig8")
PLANNED = ()
ALIASES = {"fig7": "fig6", "fig4": "fig3"}  # parts drawn by another part's runs
# Student and teacher budgets per env (teacher 0: the preset's). Pacman's cpu budget is the
# one measured in benchmarks/RESULTS.md (300k student steps, 1M-step teachers).
SCALES = {
    # `devices`: the seeds of a run split over this many (host) devices; 2 uses both cores.
    # "cpu" is `make reproduce`'s: the whole job in under an hour on 2 cores, teachers
    # included (benchmarks/RESULTS.md). Its schedules are the presets' scaled to its budgets:
    # - USAR (1M student steps, 3M-step teachers): the preset's burn-in and its three
    #   adaptations from 100k, advice to the cut-off at 800k with p ~ 0.19 there (the
    #   preset's p at its 1.2M cut-off), TTI 35 (the paper's 150 x 7M scaled to 1M is 21).
    # - Skiing (host emulators, about 3k agent steps/s here): 2 seeds x 100k steps (the
    #   unadvised students reach 90% of the ideal teacher's return by about 90k), 200k-step
    #   teachers (every gate by about 125k); its schedule (100k burn-in, advice to 2M, TTI
    #   500) scaled: p = 1 for 15k steps, ADR to p ~ 0.14 (the paper's p at 2M) at the 83k
    #   cut-off, one adaptation at 16.8k (the authors' trigger, every 2 updates of 4192) of
    #   TTI 20, D_T half the authors' 41,920 steps.
    # - USAR 10 rubble (ADS 5e-7 to 0 at 1M, three adaptations of TTI 150 from 100k), at
    #   300k steps x 20 members: advice to 0 at 240k, one adaptation (at 106k) of TTI 25.
    # - Teachers' evaluations (Fig. 3/5/12 tables) 100 episodes, Skiing's 30 (1500-step
    #   episodes on the emulators); the authors' policies 50 episodes each.
    "cpu": {"episodes": 100, "skiing_episodes": 30, "reference_episodes": 50, "seeds": 5,
            "devices": 2,
            "navigation_steps": 300_000,
            "usar_steps": 1_000_000, "usar_teacher_steps": 3_000_000,
            "pacman_steps": 300_000, "pacman_teacher_steps": 1_000_000,
            "skiing_steps": 100_000, "skiing_teacher_steps": 200_000, "skiing_seeds": 2,
            "usar10_steps": 300_000, "usar10_teacher_steps": 3_000_000,
            "sweep_episodes": 1000,
            "overrides": {"skiing": {"advice.burn_in": 15_000, "advice.adr": 0.99997109,
                                     "advice.cutoff": 83_000, "adapt.start": 15_000,
                                     "adapt.iterations": 20,
                                     "reward_model.teacher_steps": 20_960, "devices": 1},
                          "usar": {"advice.cutoff": 800_000, "advice.adr": 0.9999976,
                                   "adapt.iterations": 35},
                          "usar10": {"advice.ads": 2.08e-6, "advice.cutoff": 240_000,
                                     "adapt.window": 10_000, "adapt.iterations": 25}}},
    # The scale of the previous `make reproduce` (about two hours on 2 cores): 1.5M-step
    # USAR students with TTI 50, Skiing 2 seeds x 150k, USAR 10 rubble 500k steps.
    "cpu-long": {"episodes": 200, "reference_episodes": 100, "seeds": 5, "devices": 2,
                 "navigation_steps": 300_000,
                 "usar_steps": 1_500_000, "usar_teacher_steps": 3_000_000,
                 "pacman_steps": 300_000, "pacman_teacher_steps": 1_000_000,
                 "skiing_steps": 150_000, "skiing_teacher_steps": 250_000, "skiing_seeds": 2,
                 "usar10_steps": 500_000, "usar10_teacher_steps": 3_000_000,
                 "sweep_episodes": 1000,
                 "overrides": {"skiing": {"advice.burn_in": 15_000, "advice.adr": 0.999982,
                                          "advice.cutoff": 125_000, "adapt.start": 15_000,
                                          "adapt.iterations": 25, "devices": 1},
                               "usar": {"adapt.iterations": 50},
                               "usar10": {"advice.ads": 1.25e-6, "advice.cutoff": 400_000,
                                          "adapt.window": 10_000, "adapt.iterations": 40}}},
    "paper": {"episodes": 1000, "seeds": 5, "navigation_steps": 300_000,
              "usar_steps": 7_000_000, "usar_teacher_steps": 7_000_000,
              "pacman_steps": 1_000_000, "pacman_teacher_steps": 1_000_000,
              "skiing_steps": 3_000_000, "skiing_teacher_steps": 3_000_000,
              "usar10_steps": 3_000_000, "usar10_teacher_steps": 7_000_000,
              "sweep_episodes": 1000},
}
FOUR = ("art", "non_adaptive", "ideal", "no_advice")
BASELINES = ("art", "iaa", "kickstarting", "distill_reward", "finetune", "random")
JOINT = ("art", "art_joint", "non_adaptive")
# Part -> its comparisons: (env, methods, figure, advice figure, table). All of an env's
# runs share `OUT/ENV/METHOD/` (a method in several figures trains once); the figures and
# tables are written next to them, `OUT/ENV/FIGURE.png` and `OUT/ENV/TABLE.md`. Fig. 3/4:
# the four methods; Fig. 5: the transfer baselines; Fig. 11: navigation (left: the four
# methods, right: the baselines); Fig. 12: the joint-data reward model.
COMPARE_PARTS = {
    "fig11": (("navigation", FOUR, "fig11", "fig11_advice", "fig11"),
              ("navigation", BASELINES, "fig11_baselines", "fig11_baselines_advice",
               "fig11_baselines")),
    "fig3": (("usar", FOUR, "fig3", "fig4", "fig3"),
             ("pacman", FOUR, "fig3", "fig4", "fig3"),
             ("skiing", FOUR, "fig3", "fig4", "fig3")),
    "fig5": (("usar", BASELINES, "fig5", "fig5_advice", "fig5"),
             ("pacman", BASELINES, "fig5", "fig5_advice", "fig5"),
             ("skiing", BASELINES, "fig5", "fig5_advice", "fig5")),
    "fig12": (("usar", JOINT, "fig12", "fig12_advice", "fig12"),
              ("pacman", JOINT, "fig12", "fig12_advice", "fig12"),
              ("navigation", JOINT, "fig12", "fig12_advice", "fig12"),
              ("skiing", JOINT, "fig12", "fig12_advice", "fig12")),
}


def _enable_compile_cache() -> None:
    """JAX's persistent compilation cache: a 12 s compile became 0.5 s on the next start."""
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(
        Path.home() / ".cache" / "artjax" / "jax"
    )
    import jax

    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def cmd_reproduce(args) -> int:
    only = [p.strip() for p in args.only.split(",")] if args.only else list(PARTS)
    only = list(dict.fromkeys(ALIASES.get(p, p) for p in only))
    unknown = [p for p in only if p not in PARTS + PLANNED]
    if unknown:
        raise SystemExit(
            f"--only: unknown part(s) {', '.join(unknown)}; known: "
            f"{', '.join(PARTS + PLANNED + tuple(ALIASES))}"
        )
    _enable_compile_cache()
    from artjax.paper import reference

    out = Path(args.out)
    scale = SCALES[args.scale]
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    print(f"artjax reproduce --scale {args.scale} -> {out}/")
    from artjax.run import progress

    job = _plan(only, scale, out)
    todo = sum(r.done_steps < r.member_steps for r in job.runs.values())
    print(f"{len(job.runs)} runs planned, {todo} to train; each run's progress line ends "
          "with the job's (rough) ETA")
    progress.start(job)
    for part in only:
        if part not in PARTS:
            print(f"[{part}] not available yet: its issue has not landed")
            continue
        t_part = time.perf_counter()
        if part == "teachers":
            print("[teachers] the authors' shipped policies in our environments")
            reference.run(out, episodes=scale.get("reference_episodes", scale["episodes"]),
                          log=lambda s: print(s, flush=True))
            print(f"[teachers] wrote {out / 'authors_teachers.md'}")
        elif part == "table_d":
            from artjax.paper import table_d

            path = table_d.run(out, log=lambda s: print(s, flush=True))
            print(f"[table_d] wrote {path}")
        elif part == "fig8":
            from artjax.paper import report

            path = report.plot_fig8(out)
            print(f"[fig8] wrote {path}" if path else
                  "[fig8] needs the fig3 (or fig11) tables and table_d first")
        elif part == "fig6":
            from artjax.run import runner

            try:
                _reproduce_rubble(scale, out)
            except runner.RunError as e:
                raise SystemExit(f"artjax reproduce [fig6/usar10]: {e}") from None
        elif part in COMPARE_PARTS:
            from artjax.run import runner

            for env, methods, figure, advice_figure, table in COMPARE_PARTS[part]:
                try:
                    _reproduce_compare(part, env, list(methods), scale, out,
                                       (figure, advice_figure, table))
                except runner.RunError as e:
                    raise SystemExit(f"artjax reproduce [{part}/{env}]: {e}") from None
        timings[part] = time.perf_counter() - t_part
    missing = [p for p in PLANNED if p not in only]
    if missing and not args.only:
        print(f"not available yet: {', '.join(missing)}")
    from artjax.paper import report

    path = report.write(out, args.scale, not_available=PLANNED,
                        timings=_add_timings(out / "reproduce_times.json", timings))
    print(f"wrote {path}")
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return 0


def _add_timings(path: Path, timings: dict[str, float]) -> dict[str, dict]:
    """Each part's wall time summed over the reproduce invocations that wrote `out` (a
    resumed job's parts are not reported as the seconds their rerun took to skip them)."""
    import json

    try:
        known = json.loads(path.read_text()) if path.exists() else {}
    except ValueError:
        known = {}
    for part, seconds in timings.items():
        entry = known.setdefault(part, {"seconds": 0.0, "invocations": 0})
        entry["seconds"] += seconds
        entry["invocations"] += 1
    path.write_text(json.dumps(known, indent=1) + "\n")
    return known


def _reproduce_compare(part: str, env: str, methods: list[str], scale: dict, out: Path,
                       names: tuple[str, str, str]) -> None:
    """`methods` on one env (finished runs, e.g. of another part, are skipped), then the
    part's figure and table."""
    from artjax import config as C
    from artjax.paper import compare

    where = out / env
    base = _scaled_base(env, scale, where)
    print(f"[{part}] {env}: {', '.join(methods)}, {base.seeds} seeds x "
          f"{base.total_steps:,} steps")
    compare.run_methods(C.validate(base), methods, where,
                        log=lambda s: print(f"[{part}/{env}] {s}", flush=True))
    figure, advice_figure, table = names
    compare.report(base, methods, where, episodes=scale.get(f"{env}_episodes",
                                                            scale["episodes"]), figure=figure,
                   advice_figure=advice_figure, table=table)


def _plan(only: list[str], scale: dict, out: Path):
    """Every run the parts in `only` train, for the job's progress line."""
    from artjax.paper import compare, rubble_sweep
    from artjax.run import progress, teachers

    job = progress.Job()
    for part in only:
        comparisons = list(COMPARE_PARTS.get(part, ()))
        if part == "fig6":
            comparisons.append((rubble_sweep.ENV, rubble_sweep.METHODS))
        for env, methods, *_ in comparisons:
            base = _scaled_base(env, scale, out / env)
            members = base.seeds * (len(rubble_sweep.TASKS) if part == "fig6" else 1)
            for m in methods:
                run_dir = compare.run_dir_of(out / env, m)
                job.add(run_dir, f"{part} {env}/{m}", env, members * base.run_steps,
                        teachers.is_complete(run_dir))
    return job


def _scaled_base(env: str, scale: dict, where: Path):
    """The env's preset at the scale's budgets (and its overrides), runs under `where`."""
    from artjax import config as C

    base = replace(C.preset(env), seeds=scale.get(f"{env}_seeds", scale["seeds"]),
                   total_steps=scale[f"{env}_steps"],
                   chunk_updates=5, teacher_steps=scale.get(f"{env}_teacher_steps", 0),
                   devices=scale.get("devices", 1), out=str(where))
    if env in scale.get("overrides", {}):
        base = C.override(base, scale["overrides"][env])
    return base


def _reproduce_rubble(scale: dict, out: Path) -> None:
    """Fig. 6 and 7: the three methods' four-task sweeps on USAR with 10 rubble."""
    from artjax.paper import rubble_sweep

    where = out / rubble_sweep.ENV
    base = _scaled_base(rubble_sweep.ENV, scale, where)
    print(f"[fig6] {rubble_sweep.ENV}: {', '.join(rubble_sweep.METHODS)}, each one program "
          f"over {len(rubble_sweep.TASKS)} tasks x {base.seeds} seeds x "
          f"{base.total_steps:,} steps")
    path = rubble_sweep.run(base, where, scale["sweep_episodes"],
                            log=lambda s: print(f"[fig6] {s}", flush=True))
    print(f"[fig6] wrote {path}, {where / 'fig6.png'}, {where / 'fig7.png'}")


def _config_flags(ap: argparse.ArgumentParser, cls, prefix: str = "") -> list[str]:
    """Add one `--a.b` flag per (nested) dataclass field; returns the dotted names."""
    import dataclasses

    names = []
    default = cls()
    for f in dataclasses.fields(cls):
        value = getattr(default, f.name)
        dotted = prefix + f.name
        if dataclasses.is_dataclass(value):
            names += _config_flags(ap, type(value), dotted + ".")
            continue
        opts = ["--" + dotted]
        if "_" in dotted:
            opts.append("--" + dotted.replace("_", "-"))
        ap.add_argument(*opts, dest="cfg:" + dotted, default=None,
                        metavar=type(value).__name__.upper(), help=f"(default {value!r})")
        names.append(dotted)
    return names


def _train_config(args):
    from artjax import config as C

    flags = {k[4:]: v for k, v in vars(args).items() if k.startswith("cfg:") and v is not None}
    env = flags.get("env") or (C.load(args.config).env if args.config else "navigation")
    cfg = C.preset(env) if env in C.PRESET_ENVS else C.RunConfig(env=env)
    if args.config:
        cfg = C.override(cfg, _flatten(C.to_dict(C.load(args.config))))
    cfg = C.override(cfg, flags)
    if cfg.sweep_tasks and "task" not in flags and cfg.task not in cfg.sweep_tasks:
        cfg = replace(cfg, task=cfg.sweep_tasks[0])  # --sweep-tasks alone names the tasks
    return C.validate(cfg)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, prefix + k + "."))
        else:
            out[prefix + k] = v
    return out


def cmd_train(args) -> int:
    from artjax import config as C
    from artjax.run import runner

    try:
        if args.resume:
            cfg = C.validate(C.load(Path(args.resume) / "config.json"))
        else:
            cfg = _train_config(args)
    except C.ConfigError as e:
        raise SystemExit(f"artjax train: bad config: {e}") from None
    _enable_compile_cache()
    print(f"artjax train: {cfg.env}/{','.join(cfg.tasks)}, method {cfg.method}, "
          f"{cfg.seeds} seed(s), {cfg.total_steps:,} steps -> {cfg.out}", flush=True)
    try:
        runner.run(cfg, resume=bool(args.resume))
    except runner.RunError as e:
        raise SystemExit(f"artjax train: {e}") from None
    except KeyboardInterrupt:
        return 130
    import jax

    if jax.process_index() == 0:
        print(f"done: {cfg.out}/metrics.jsonl, checkpoints in {cfg.out}/checkpoints",
              flush=True)
    return 0


def cmd_teacher(args) -> int:
    from artjax import config as C
    from artjax.run import runner, teachers

    try:
        cfg = teachers.teacher_config(args.env, args.task, args.total_steps or 0,
                                      Path(args.root) if args.root else None)
    except C.ConfigError as e:
        raise SystemExit(f"artjax teacher: bad config: {e}") from None
    _enable_compile_cache()
    try:
        path = teachers.ensure_teacher(args.env, args.task, args.total_steps or 0,
                                       Path(args.root) if args.root else None)
    except runner.RunError as e:
        raise SystemExit(f"artjax teacher: {e}") from None
    print(f"teacher {args.env}/{args.task}: {path} ({cfg.total_steps:,} steps)")
    return 0


def cmd_compare(args) -> int:
    from artjax import config as C
    from artjax.paper import compare
    from artjax.run import runner

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in C.METHODS]
    if not methods or unknown:
        raise SystemExit(f"artjax compare: --methods: unknown method(s) {', '.join(unknown)}; "
                         f"known: {', '.join(C.METHODS)}")
    try:
        base = _train_config(args)
        for m in methods:  # every method's config is checked before anything trains
            compare.method_config(base, m, Path(base.out))
    except C.ConfigError as e:
        raise SystemExit(f"artjax compare: bad config: {e}") from None
    _enable_compile_cache()
    out = Path(base.out)
    try:
        compare.run_methods(base, methods, out, log=lambda s: print(s, flush=True))
        compare.report(base, methods, out, episodes=args.episodes)
    except runner.RunError as e:
        raise SystemExit(f"artjax compare: {e}") from None
    except KeyboardInterrupt:
        return 130
    return 0


def cmd_evaluate(args) -> int:
    from artjax.run import evaluate, runner

    if args.episodes <= 0:
        raise SystemExit("artjax evaluate: --episodes must be positive")
    try:
        result = evaluate.evaluate_run(args.run_dir, args.episodes, seed=args.seed,
                                       task=args.task or None)
    except runner.RunError as e:
        raise SystemExit(f"artjax evaluate: {e}") from None
    tables = result.get("per_task") or {result["task"]: result}
    for task, table in tables.items():
        agg = table["aggregate"]
        print(f"{task}: " + ", ".join(f"{k} {v:.3f}" for k, v in agg.items()
                                      if not k.endswith("_se")))
    print(f"wrote {result['file']}")
    return 0


def cmd_plot(args) -> int:
    """Redraw a figure from metric files alone (no training, no teacher evaluation)."""
    import json

    from artjax import config as C
    from artjax.paper import compare, curves, plots

    where = Path(args.dir)
    if (where / "metrics.jsonl").exists():  # one run: its return curve
        cfg = C.load(where / "config.json")
        path = plots.plot_returns(where.parent, [where.name], where / "return.png",
                                  f"{cfg.env}/{cfg.task}: {cfg.method} ({cfg.seeds} seeds)",
                                  labels={where.name: cfg.method})
        print(f"wrote {path}")
        return 0
    found = sorted(p.name for p in where.iterdir() if (p / "metrics.jsonl").exists()) \
        if where.is_dir() else []
    methods = [m.strip() for m in args.methods.split(",") if m.strip()] or found
    missing = [m for m in methods if m not in found]
    if not found or missing:
        raise SystemExit(f"artjax plot: {where} holds no run of "
                         f"{', '.join(missing) or 'any method'} (runs there: "
                         f"{', '.join(found) or 'none'})")
    first = C.load(where / methods[0] / "config.json")
    if first.sweep_tasks:  # reward sweeps (Fig. 6/7): a panel per task, and the evaluation
        from artjax.paper import rubble_sweep

        path = rubble_sweep.write(where, methods)
        drawn = [p for p in ("fig6.png", "fig7.png") if (where / p).exists()]
        print(f"wrote {path}, " + ", ".join(str(where / p) for p in drawn))
        return 0
    refs = {}
    table = where / f"{args.table or args.figure}.json"
    if not table.exists():
        table = where / "results.json"
    if table.exists():
        ref = json.loads(table.read_text()).get("reference")
        if ref:
            refs[ref["label"]] = ref["value"]
    cfg = C.load(where / methods[0] / "config.json")
    min_steps = compare.biased_steps(cfg)
    title = f"{cfg.env}: student return on the target task ({cfg.seeds} seeds)"
    out = plots.plot_returns(where, methods, where / f"{args.figure}.png", title,
                             reference=refs, labels=compare.LABELS, min_steps=min_steps)
    print(f"wrote {out}")
    advising = [m for m in methods if m in C.ADVISING_METHODS
                and curves.has_metric(curves.read_rows(where / m), "advice_prob")]
    if advising:
        adv = plots.plot_advice(where, advising, where / f"{args.figure}_advice.png",
                                f"{cfg.env}: advice probability")
        print(f"wrote {adv}")
    return 0


def cmd_envs(args) -> int:
    import envs

    for name in envs.names():
        try:
            env = envs.make(name)
        except ImportError as e:  # Skiing without ale-py: say how to get it
            print(f"{name:>11}: not available ({e})")
            continue
        print(f"{name:>11}: obs {env.observation_shape}, {env.num_actions} actions, "
              f"events {', '.join(env.event_names)}; tasks {', '.join(env.task_names())} "
              f"(default {env.default_task})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="artjax", description="Adaptive Reward Teaching in JAX")
    sub = ap.add_subparsers(dest="command", required=True)
    rp = sub.add_parser("reproduce", help="regenerate the paper's results that exist so far")
    rp.add_argument("--scale", choices=tuple(SCALES), default="cpu")
    rp.add_argument("--out", default="results")
    rp.add_argument("--only", default="", help=f"comma-separated parts of {PARTS + PLANNED}")
    rp.set_defaults(func=cmd_reproduce)
    tp = sub.add_parser("train", help="train PPO students (and teachers) over seeds")
    tp.add_argument("--config", help="a config.json to start from")
    tp.add_argument("--resume", metavar="RUN_DIR", help="continue a stopped run")
    from artjax.config import RunConfig

    _config_flags(tp, RunConfig)
    mp = tp.add_argument_group(
        "several processes (hosts)", "each trains its share of the seeds on its own devices "
        "and writes its own files; process 0 merges metrics.jsonl at the end. Default: the "
        "environment variables " + ", ".join(ENV_DISTRIBUTED))
    mp.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    mp.add_argument("--num-processes", type=int, metavar="N")
    mp.add_argument("--process-id", type=int, metavar="I")
    tp.set_defaults(func=cmd_train)
    cp = sub.add_parser("compare", help="run several methods and write figures and results.md")
    cp.add_argument("--methods", default="art,non_adaptive,ideal,no_advice")
    cp.add_argument("--episodes", type=int, default=500,
                    help="episodes to evaluate the teachers on the student's task")
    cp.add_argument("--config", help="a config.json to start from")
    _config_flags(cp, RunConfig)
    cp.set_defaults(func=cmd_compare)
    pp = sub.add_parser("plot", help="redraw a figure from a run's or a compare's metric files")
    pp.add_argument("dir", help="a run directory, or a compare directory of method runs")
    pp.add_argument("--methods", default="", help="comma-separated (default: every run there)")
    pp.add_argument("--figure", default="fig3", help="file name of the figure, without .png")
    pp.add_argument("--table", default="",
                    help="the table whose reference line to draw (default FIGURE.json, "
                    "else results.json)")
    pp.set_defaults(func=cmd_plot)
    hp = sub.add_parser("teacher", help="train (or finish) a teacher in the teacher store")
    hp.add_argument("--env", required=True)
    hp.add_argument("--task", default="source")
    hp.add_argument("--total-steps", type=int, default=0, help="0: the env preset's budget")
    hp.add_argument("--root", help="the store's folder (default $ARTJAX_TEACHERS or teachers/)")
    hp.set_defaults(func=cmd_teacher)
    vp = sub.add_parser("evaluate", help="evaluate a run's final policies")
    vp.add_argument("run_dir")
    vp.add_argument("--episodes", type=int, default=1000)
    vp.add_argument("--seed", type=int, default=12345)
    vp.add_argument("--task", default="",
                    help="evaluate on this task (default: the run's own); writes eval_TASK.json")
    vp.set_defaults(func=cmd_evaluate)
    ep = sub.add_parser("envs", help="list environments and tasks")
    ep.set_defaults(func=cmd_envs)
    return ap


ENV_DISTRIBUTED = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def _join_processes(argv: list[str]) -> None:
    """`train --coordinator/--num-processes/--process-id` (or the JAX_* variables): join
    the other processes before JAX does anything else."""
    from artjax.run import parallel

    def num(name):
        v = _flag(argv, name)
        try:
            return None if v is None else int(v)
        except ValueError:
            raise SystemExit(f"artjax train: {name} must be an integer, got {v!r}") from None

    try:
        parallel.init_distributed(_flag(argv, "--coordinator"), num("--num-processes"),
                                  num("--process-id"))
    except ValueError as e:
        raise SystemExit(f"artjax train: {e}") from None


def _flag(argv: list[str], name: str) -> str | None:
    """The value of `name VALUE` or `name=VALUE` in argv, if there."""
    for i, a in enumerate(argv):
        if a == name and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
    return None


def _devices_asked(argv: list[str]) -> int:
    """`--devices N` (or a resumed run's `devices`), read before JAX starts: on the CPU the
    host devices must be requested before its backend exists."""
    import json

    for i, a in enumerate(argv):
        try:
            if a == "--devices" and i + 1 < len(argv):
                return int(argv[i + 1])
            if a.startswith("--devices="):
                return int(a.split("=", 1)[1])
            if a == "--resume" and i + 1 < len(argv):
                return int(json.loads((Path(argv[i + 1]) / "config.json").read_text())
                           .get("devices", 1))
        except (ValueError, OSError):
            return 1  # the parser or the run reports the bad value
    return 1


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    devices = _devices_asked(argv)
    if argv and argv[0] == "reproduce":  # the scale's devices
        scale = _flag(argv, "--scale") or "cpu"
        devices = SCALES.get(scale, {}).get("devices", 1)
    if devices > 1:
        from artjax.run import parallel

        parallel.configure_host_devices(devices)
    if argv and argv[0] == "train":
        _join_processes(argv)
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
