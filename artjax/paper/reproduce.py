"""`artjax reproduce`: the paper's figures and tables as a plan of parts, run in order.

A part is one function of `(scale, out)`. The comparison parts (Fig. 3/4, 5, 11, 12) are
`Comparison`s: methods on one env, whose runs share `OUT/ENV/METHOD/` (a method in several
figures trains once), with the figure and table written next to them. Finished runs are
skipped, so an interrupted job resumes where it stopped.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from artjax import config as C
from artjax.paper import compare, reference, report, rubble_sweep, table_d, variants
from artjax.paper.scales import Scale, base_config
from artjax.run import progress, teachers
from artjax.run.errors import RunError

FOUR = ("art", "non_adaptive", "ideal", "no_advice")
BASELINES = ("art", "iaa", "kickstarting", "distill_reward", "finetune", "random")
JOINT = ("art", "art_joint", "non_adaptive")


@dataclass(frozen=True)
class Comparison:
    """Methods on one env, and the names of the files they are reported in."""

    env: str
    methods: tuple[str, ...]
    figure: str  # OUT/ENV/FIGURE.png: the students' returns
    advice_figure: str  # OUT/ENV/ADVICE_FIGURE.png: the advice probability
    table: str  # OUT/ENV/TABLE.md and .json


def _same(envs: tuple[str, ...], methods, figure: str, advice: str) -> tuple[Comparison, ...]:
    return tuple(Comparison(e, methods, figure, advice, figure) for e in envs)


def with_authors(env: str, methods: tuple[str, ...]) -> tuple[str, ...]:
    """`methods` and, where the authors shipped the env's teachers, ART's authors' variant
    with its non-adaptive twin (the same teacher)."""
    extra = tuple(v for v in variants.VARIANTS if variants.has(env, variants.VARIANTS[v][1]))
    return methods + extra


# Fig. 3/4: the four methods and the authors' variant of ART; Fig. 5: the transfer
# baselines; Fig. 11: navigation (left: as Fig. 3, right: the baselines); Fig. 12: the
# joint-data reward model.
COMPARE_PARTS: dict[str, tuple[Comparison, ...]] = {
    "fig11": (Comparison("navigation", with_authors("navigation", FOUR), "fig11",
                         "fig11_advice", "fig11"),
              Comparison("navigation", BASELINES, "fig11_baselines", "fig11_baselines_advice",
                         "fig11_baselines")),
    "fig3": tuple(Comparison(e, with_authors(e, FOUR), "fig3", "fig4", "fig3")
                  for e in ("usar", "pacman", "skiing")),
    "fig5": _same(("usar", "pacman", "skiing"), BASELINES, "fig5", "fig5_advice"),
    "fig12": _same(("usar", "pacman", "navigation", "skiing"), JOINT, "fig12", "fig12_advice"),
}


def methods_at(c: Comparison, scale: Scale) -> list[str]:
    """`c.methods` as the scale runs them: without the authors' variants where the scale's
    budget for the env leaves them out (`EnvBudget.authors_variant`)."""
    keep = scale.budget(c.env).authors_variant
    return [m for m in c.methods if keep or m not in variants.VARIANTS]


def run_comparison(part: str, c: Comparison, scale: Scale, out: Path, log=print) -> None:
    """`c.methods` on `c.env` (finished runs, e.g. of another part, are skipped), then the
    part's figure and table."""
    where = out / c.env
    base = base_config(scale, c.env, where)
    methods = methods_at(c, scale)
    log(f"[{part}] {c.env}: {', '.join(methods)}, {base.seeds} seeds x "
        f"{base.total_steps:,} steps")
    compare.run_methods(C.validate(base), methods, where,
                        log=lambda s: log(f"[{part}/{c.env}] {s}"),
                        variant_overrides=scale.budget(c.env).variant_overrides)
    compare.report(base, methods, where, episodes=scale.episodes_of(c.env),
                   figure=c.figure, advice_figure=c.advice_figure, table=c.table)


def _teachers(scale: Scale, out: Path, log) -> None:
    log("[teachers] the authors' shipped policies in our environments")
    reference.run(out, episodes=scale.authors_episodes, log=log)
    log(f"[teachers] wrote {out / 'authors_teachers.md'}")


def _rubble(scale: Scale, out: Path, log) -> None:
    """Fig. 6 and 7: the three methods' four-task sweeps on USAR with 10 rubble."""
    where = out / rubble_sweep.ENV
    base = base_config(scale, rubble_sweep.ENV, where)
    log(f"[fig6] {rubble_sweep.ENV}: {', '.join(rubble_sweep.METHODS)}, each one program "
        f"over {len(rubble_sweep.TASKS)} tasks x {base.seeds} seeds x {base.total_steps:,} "
        "steps")
    try:
        path = rubble_sweep.run(base, where, scale.sweep_episodes,
                                log=lambda s: log(f"[fig6] {s}"))
    except RunError as e:
        raise SystemExit(f"artjax reproduce [fig6/{rubble_sweep.ENV}]: {e}") from None
    log(f"[fig6] wrote {path}, {where / 'fig6.png'}, {where / 'fig7.png'}")


def _table_d(scale: Scale, out: Path, log) -> None:
    log(f"[table_d] wrote {table_d.run(out, log=log)}")


def _fig8(scale: Scale, out: Path, log) -> None:
    path = report.plot_fig8(out)
    log(f"[fig8] wrote {path}" if path else
        "[fig8] needs the fig3 (or fig11) tables and table_d first")


def _comparisons(part: str) -> Callable[[Scale, Path, Callable], None]:
    def run(scale: Scale, out: Path, log) -> None:
        for c in COMPARE_PARTS[part]:
            try:
                run_comparison(part, c, scale, out, log)
            except RunError as e:
                raise SystemExit(f"artjax reproduce [{part}/{c.env}]: {e}") from None
    return run


# Every part, in the order a whole job runs them.
PARTS: dict[str, Callable[[Scale, Path, Callable], None]] = {
    "teachers": _teachers,
    "fig11": _comparisons("fig11"),
    "fig3": _comparisons("fig3"),
    "fig5": _comparisons("fig5"),
    "fig12": _comparisons("fig12"),
    "fig6": _rubble,
    "table_d": _table_d,
    "fig8": _fig8,
}
ALIASES = {"fig7": "fig6", "fig4": "fig3"}  # parts drawn by another part's runs


def parts_of(only: str) -> list[str]:
    """The parts `--only` names (all when empty), aliases resolved; SystemExit naming the
    known ones for an unknown part."""
    asked = [p.strip() for p in only.split(",") if p.strip()] if only else list(PARTS)
    asked = list(dict.fromkeys(ALIASES.get(p, p) for p in asked))
    unknown = [p for p in asked if p not in PARTS]
    if unknown:
        raise SystemExit(f"--only: unknown part(s) {', '.join(unknown)}; known: "
                         f"{', '.join((*PARTS, *ALIASES))}")
    return asked


def plan(parts: list[str], scale: Scale, out: Path) -> progress.Job:
    """Every run the parts train, for the job's progress line."""
    job = progress.Job()
    for part in parts:
        comparisons = [(c.env, methods_at(c, scale)) for c in COMPARE_PARTS.get(part, ())]
        if part == "fig6":
            comparisons.append((rubble_sweep.ENV, rubble_sweep.METHODS))
        for env, methods in comparisons:
            base = base_config(scale, env, out / env)
            tasks = len(rubble_sweep.TASKS) if part == "fig6" else 1
            for m in methods:
                seeds = base.seeds
                if m in variants.VARIANTS:
                    seeds = scale.budget(env).variant_overrides.get("seeds", seeds)
                run_dir = compare.run_dir_of(out / env, m)
                job.add(run_dir, f"{part} {env}/{m}", env, seeds * tasks * base.run_steps,
                        teachers.is_complete(run_dir))
    return job


def run(scale_name: str, scale: Scale, out: Path, parts: list[str], log=print) -> Path:
    """Run `parts` at `scale` into `out`, then write `out/REPORT.md` (returned)."""
    out = Path(out)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    log(f"artjax reproduce --scale {scale_name} -> {out}/")
    job = plan(parts, scale, out)
    todo = sum(r.done_steps < r.member_steps for r in job.runs.values())
    log(f"{len(job.runs)} runs planned, {todo} to train; each run's progress line ends "
        "with the job's (rough) ETA")
    progress.start(job)
    for part in parts:
        t_part = time.perf_counter()
        PARTS[part](scale, out, log)
        timings[part] = time.perf_counter() - t_part
    path = report.write(out, scale_name,
                        timings=add_timings(out / "reproduce_times.json", timings))
    log(f"wrote {path}")
    log(f"done in {time.perf_counter() - t0:.0f} s")
    return path


def add_timings(path: Path, timings: dict[str, float]) -> dict[str, dict]:
    """Each part's wall time summed over the reproduce invocations that wrote `out` (a
    resumed job's parts are not reported as the seconds their rerun took to skip them)."""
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
