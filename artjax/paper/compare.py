"""`artjax compare`: several methods on one env, one run directory each, then the report.

Each method is an ordinary run (`OUT/METHOD/` with `config.json`, `metrics.jsonl`,
checkpoints; one compiled program per method with the seeds vmapped); a finished run is
skipped and a stopped one resumed, so an interrupted compare continues where it stopped.
The report is the paper's Fig. 3 (student return, mean and 95% bootstrap band over seeds),
Fig. 4 (advice probability) and `results.md`: area under the curve, final return and the
steps to reach 90% of the ideal teacher's return (evaluated on the target task), with
bootstrap confidence intervals, plus ART's reward-model errors and the wall-time split.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

import envs
from artjax import authors_files
from artjax import config as C
from artjax.paper import curves, plots, variants
from artjax.run import evaluate, launch, runner, teachers

LABELS = {
    "art": "ART", "non_adaptive": "non-adaptive teacher", "ideal": "ideal teacher",
    "no_advice": "no advice", "random": "random init (no advice)",
    "art_joint": "ART, joint-data reward model", "finetune": "finetune",
    "kickstarting": "kickstarting", "distill_reward": "distillation reward",
    "iaa": "IAA", **variants.LABELS,
}


# Methods whose run is another method's, bit for bit: the paper's "random" baseline (a
# randomly initialised student without advice) is the no-advice student, same trainer, same
# seeds. In a compare directory it is trained once and `random/` links to `no_advice/`.
SAME_RUN = {"random": "no_advice"}


def method_config(base: C.RunConfig, method: str, out: Path,
                  variant_overrides: dict | None = None) -> C.RunConfig:
    """`method`'s config in the compare directory `out`; a variant (`variants.VARIANTS`)
    is its method with the variant's overrides for the env (then `variant_overrides`, a
    scale's cost cuts), under its own name."""
    if method in variants.VARIANTS:
        plain, ingredient = variants.VARIANTS[method]
        if not variants.has(base.env, ingredient):
            raise C.ConfigError(f"--methods: {method} does not exist for {base.env}")
        changes = {**variants.overrides(base.env, ingredient), **(variant_overrides or {})}
        cfg = C.override(replace(base, method=plain, out=str(out / method)), changes)
        return C.validate(cfg)
    return C.validate(replace(base, method=method, out=str(out / method)))


def known_methods() -> tuple[str, ...]:
    """The methods a comparison takes: every method and the named variants."""
    return C.METHODS + tuple(variants.VARIANTS)


def run_dir_of(out: Path, method: str) -> Path:
    """The directory that trains `method` in the compare directory `out`."""
    return Path(out) / SAME_RUN.get(method, method)


def _link_same_run(out: Path, method: str, log=print) -> None:
    """`out/METHOD` -> `out/SAME_RUN[METHOD]` (relative, so the results folder can move)."""
    link, target = Path(out) / method, SAME_RUN[method]
    if link.is_symlink() and link.readlink() == Path(target):
        return
    if link.exists() or link.is_symlink():

        raise runner.RunError(
            f"{link} exists but is not a link to {target}/: {method} is the {target} run "
            f"(same trainer, same seeds); delete {link} and rerun")
    link.symlink_to(target, target_is_directory=True)
    log(f"[{method}] is the {target} run (same trainer, same seeds): {link} -> {target}/")


def run_methods(base: C.RunConfig, methods: list[str], out: Path, log=print,
                variant_overrides: dict | None = None) -> None:
    """Train each method (skipping finished runs, resuming stopped ones); a method of
    `SAME_RUN` trains its twin and links to it. `variant_overrides`: `method_config`'s."""

    for m in methods:
        if m in SAME_RUN:
            run_methods(base, [SAME_RUN[m]], out, log, variant_overrides)
            _link_same_run(out, m, log)
            continue
        cfg = method_config(base, m, out, variant_overrides)
        run_dir = Path(cfg.out)
        done = teachers.is_complete(run_dir)
        _check_same_config(cfg, run_dir, finished=done)
        if done:
            log(f"[{m}] finished earlier: {run_dir}")
            continue
        resume = (run_dir / "config.json").exists()
        tasks = f" x {len(cfg.sweep_tasks)} tasks" if cfg.sweep_tasks else ""
        log(f"[{m}] {'resuming' if resume else 'training'} {cfg.seeds} seeds{tasks} x "
            f"{cfg.total_steps:,} steps -> {run_dir}")
        launch.train(cfg, resume=resume, log=log)


def _check_same_config(cfg, run_dir: Path, finished: bool = False) -> None:
    """A run directory from a different config is never reused or resumed by mistake. A
    finished run is reused whatever its `devices` (they change no result; resuming a stopped
    run needs its own, as its checkpoint holds the padded seeds)."""

    path = run_dir / "config.json"
    if not path.exists():
        return
    old = C.to_dict(C.load(path))
    new = C.to_dict(cfg)
    for name in ("teacher", "ideal_teacher") + (("devices",) if finished else ()):
        old.pop(name, None), new.pop(name, None)  # resolved by the run itself, or no matter
    if old != new:
        diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        raise runner.RunError(
            f"{run_dir} holds a run with a different config (fields {', '.join(diff)}); "
            "choose another --out or delete it"
        )


def teacher_return(cfg: C.RunConfig, method: str, episodes: int, seed: int = 777):
    """Mean return of the teacher a method advises from, on the student's task. Kept in
    the teacher's directory (`teacher_eval.json`, per task, episodes and seed), so the
    figures that share a teacher (Fig. 3, 5 and 12) evaluate it once."""

    teacher = teachers.resolve(replace(cfg, method=method))
    shipped = teacher.run_dir.startswith(authors_files.PREFIX)
    # a shipped policy's evaluations are kept in the teacher store, under its name
    home = (teachers.store_root() / teacher.run_dir.replace(":", "-") if shipped
            else Path(teacher.run_dir))
    home.mkdir(parents=True, exist_ok=True)
    cache = home / "teacher_eval.json"
    key = f"{cfg.task}/{episodes}/{seed}"
    try:
        known = json.loads(cache.read_text()) if cache.exists() else {}
    except ValueError:
        known = {}
    latest = home / "checkpoints" / "LATEST"
    fresh = cache.exists() and (not latest.exists()
                                or cache.stat().st_mtime >= latest.stat().st_mtime)
    if key in known and fresh:
        return float(known[key]), teacher.run_dir
    env = envs.make(cfg.env)
    stats = evaluate.evaluate_policy(env, env.task(cfg.task), evaluate.sampler(teacher.network),
                                     jax.random.PRNGKey(seed), episodes,
                                     policy_params=teacher.params)
    value = float(np.mean(stats["episode_return"]))
    known[key] = value
    tmp = cache.with_suffix(".tmp")
    tmp.write_text(json.dumps(known, indent=1))
    tmp.replace(cache)
    return value, teacher.run_dir


def _art_lines(run_dir: Path, label: str = "ART") -> list[str]:
    """ART's reward-model errors and the teacher's work, from its metrics.jsonl."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    adapt_rows = [r for r in rows if r.get("e_holdout_loss") is not None]
    if not rows:
        return []

    def mean(key, rs):
        vals = [r[key] for r in rs if r.get(key) is not None]
        return (float(np.mean(vals)), float(np.std(vals))) if vals else (float("nan"), 0.0)

    first = [r for r in rows if r["update"] == 1]
    lines = ["", f"### {label}: reward models (mean ± sd over seeds)", "",
             "| quantity | value |", "|---|---|"]
    for key, what in (
        ("m_holdout_loss", "M on the source task: held-out MSE on D_T"),
        ("m_holdout_target_var", "variance of the source reward on D_T's held-out part"),
        ("m_holdout_nonzero_loss", "M on D_T, non-zero rewards only: MSE"),
    ):
        v, sd = mean(key, first)
        lines.append(f"| {what} | {v:.5f} ± {sd:.5f} |")
    for key, what in (
        ("m_on_student_loss", "M alone on the student's data D_S (target reward): MSE"),
        ("e_holdout_loss", "M + E on the target task: held-out MSE on D_S"),
        ("e_holdout_nonzero_loss", "M + E on D_S, non-zero rewards only: MSE"),
        ("teacher_model_return", "adapted teacher's return under M + E (last 10% of TTI)"),
        ("teacher_target_return", "adapted teacher's return under the true target reward"),
    ):
        v, sd = mean(key, adapt_rows)
        lines.append(f"| {what} | {v:.4f} ± {sd:.4f} |")
    last = max(r["update"] for r in rows)
    steps = [r["teacher_env_steps"] for r in rows if r["update"] == last]
    n_adapt = len({r["update"] for r in adapt_rows})
    lines.append(f"| adaptations per seed | {n_adapt} |")
    lines.append(f"| teacher env steps per seed (not counted in the student's) | "
                 f"{int(np.mean(steps)):,} |")
    return lines


DIAGNOSTICS = (
    ("teacher_target_return_before", "true target return before"),
    ("teacher_target_return_after", "true target return after"),
    ("teacher_adapted_return", "return under the adapted reward"),
    ("teacher_kl_from_start", "KL from the original teacher"),
    ("spurious_reward", "spurious reward an episode"),
    ("spurious_reward_m", "... from M"),
    ("spurious_reward_e", "... from E"),
    ("spurious_steps", "steps carrying it an episode"),
)


def adaptation_diagnostics(run_dir: Path) -> list[dict]:
    """Per adaptation (in order): its update and, for each diagnostic (`DIAGNOSTICS`), the
    per-seed values with their mean and a 95% bootstrap CI over seeds."""
    rows = curves.read_rows(run_dir)
    updates = sorted({r["update"] for r in rows
                      if r.get("teacher_target_return_after") is not None})
    out = []
    for u in updates:
        at = sorted((r for r in rows if r["update"] == u), key=lambda r: r["seed"])
        entry = {"update": u}
        for key, _ in DIAGNOSTICS:
            vals = np.array([r[key] for r in at if r.get(key) is not None], float)
            vals = vals[np.isfinite(vals)]
            entry[key] = curves.seed_stats(vals) if len(vals) else None
        out.append(entry)
    return out


def _diagnostic_lines(run_dir: Path, label: str) -> list[str]:
    """The adaptation diagnostics as a table: a row per adaptation, mean [95% CI]."""
    diags = adaptation_diagnostics(run_dir)
    if not diags:
        return []
    lines = ["", f"### {label}: the teacher before and after each adaptation (mean [95% CI] "
             "over seeds; evaluation on the student's task, never seen by the teacher)", "",
             "| update | " + " | ".join(what for _, what in DIAGNOSTICS) + " |",
             "|---|" + "---|" * len(DIAGNOSTICS)]
    for d in diags:
        cells = [curves.cell(d[k]) if d[k] else "n/a" for k, _ in DIAGNOSTICS]
        lines.append(f"| {d['update']} | " + " | ".join(cells) + " |")
    return lines


def _timing_lines(out: Path, methods: list[str]) -> list[str]:
    lines = ["", "### Wall time (s, all seeds together; first chunk of each kind includes "
             "compilation)", "", "| method | init (ART: D_T + fit M) | student chunks | "
             "chunks with adaptation | updates in them |", "|---|---|---|---|---|"]
    for m in methods:
        path = out / m / "timing.json"
        if not path.exists():
            continue
        t = json.loads(path.read_text())
        lines.append(f"| {m} | {t['init_s']:.1f} | {t['student_s']:.1f} | "
                     f"{t['adapt_chunks_s']:.1f} | {t['adapt_chunk_updates']} |")
    return lines


def biased_steps(cfg: C.RunConfig) -> int:
    """Env steps per seed during which episode returns are survivorship-biased: until
    every env has run a whole episode limit (`num_envs x max_steps`)."""

    env = envs.make(cfg.env)
    return cfg.ppo.num_envs * int(env.task(cfg.task).max_steps)


def report(base: C.RunConfig, methods: list[str], out: Path, episodes: int = 500,
           log=print, figure: str = "fig3", advice_figure: str = "fig4",
           table: str = "results") -> Path:
    """Figures (`FIGURE.png`: return; `ADVICE_FIGURE.png`: advice probability, where a
    method advises) and `TABLE.md`/`.json` for the methods of a compare directory; several
    reports (Fig. 3, Fig. 5, Fig. 12) can share one directory of runs."""

    reference, teacher_dir = teacher_return(base, "ideal", episodes)
    source_return, source_dir = teacher_return(base, "non_adaptive", episodes)
    refs = {"ideal teacher": reference, "source teacher (on target)": source_return}
    title = f"{base.env}: student return on the target task ({base.seeds} seeds)"
    min_steps = biased_steps(base)
    plots.plot_returns(out, methods, out / f"{figure}.png", title, reference=refs,
                       labels=LABELS, min_steps=min_steps)
    advising = [m for m in methods
                if variants.VARIANTS.get(m, (m,))[0] in C.ADVISING_METHODS]
    figures = f"`{figure}.png` (return)"
    if advising:
        plots.plot_advice(out, advising, out / f"{advice_figure}.png",
                          f"{base.env}: advice probability")
        figures += f", `{advice_figure}.png` (advice probability)"
    extra = [
        "", f"Teachers evaluated on the student's task over {episodes} episodes: ideal "
        f"{reference:.3f} (`{teacher_dir}`), source {source_return:.3f} (`{source_dir}`).",
        f"Figures: {figures}.",
    ]
    diagnostics = {}
    for m in ("art", "art_joint", *variants.VARIANTS):
        if m in methods and method_config(base, m, out).method in C.ADAPTING_METHODS:
            extra += _art_lines(out / m, LABELS[m])
            extra += _diagnostic_lines(out / m, LABELS[m])
            diagnostics[m] = adaptation_diagnostics(out / m)
    extra += _timing_lines(out, methods)
    path = curves.write_results(out, methods, reference, "the ideal teacher's return",
                                extra_markdown="\n".join(extra) + "\n", min_steps=min_steps,
                                name=table, extra_json={
                                    "env": base.env, "task": base.task, "seeds": base.seeds,
                                    "total_steps": base.total_steps,
                                    "teachers": {"ideal": reference,
                                                 "source": source_return},
                                    "teacher_dirs": {"ideal": teacher_dir,
                                                     "source": source_dir},
                                    "adaptation_diagnostics": diagnostics})
    log(f"wrote {path}, {out / (figure + '.png')}")
    return path
