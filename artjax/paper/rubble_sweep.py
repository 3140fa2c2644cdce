"""Fig. 6 and 7: USAR with 10 rubble, one teacher (rubble weight 1) and students whose
rubble reward is 0.5, 0.25, 0.125 or 0.0625 (paper section 5.3).

Each method trains ONE program vmapped over the four tasks' params and the seeds (a
`RunConfig.sweep_tasks` run, `OUT/METHOD/`): ART, the non-adaptive teacher and no advice.
After training every member's final policy plays `episodes` evaluation episodes on its
own task (`OUT/METHOD/eval.json`, written once and reused): Fig. 7 is the percentage of
rubble removed (out of 10) and of victims found (out of 1), mean over seeds with a 95%
bootstrap interval over the seeds' means. Fig. 6 is the return curve of each task, one panel
per task. `fig6.md`/`fig6.json` hold both figures' numbers: per task and method the
return curve's AUC and final value (as the other figures' tables) and the evaluation.

Everything here is drawn from the run directories alone, so `artjax plot OUT --figure
fig6` redraws it without training.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from artjax import config as C
from artjax.paper import compare, curves, plots
from artjax.run import evaluate

ENV = "usar10"
TASKS = ("rubble_0.5", "rubble_0.25", "rubble_0.125", "rubble_0.0625")
METHODS = ("art", "non_adaptive", "no_advice")
STATS = (("rubble_removed", "rubble removed (%)"), ("victim_found", "victims found (%)"))


def sweep_config(base: C.RunConfig) -> C.RunConfig:
    """`base` (the usar10 preset at some scale) as the four-task sweep."""
    return C.validate(replace(base, env=ENV, sweep_tasks=TASKS, task=TASKS[0]))


def run(base: C.RunConfig, out: Path, episodes: int, log=print,
        methods=METHODS) -> Path:
    """Train (or finish, or skip) each method's sweep, evaluate it, write the figures and
    the table. Returns the table's path."""

    out = Path(out)
    cfg = sweep_config(replace(base, out=str(out)))
    compare.run_methods(cfg, list(methods), out, log=log)
    for m in methods:
        evaluation(out / m, episodes, log)
    return write(out, list(methods))


def evaluation(run_dir: Path, episodes: int, log=print) -> dict:
    """The run's `eval.json` (every member on its own task), computed unless a file with
    the same number of episodes that is newer than the run's last checkpoint is there."""

    path = Path(run_dir) / "eval.json"
    latest = Path(run_dir) / "checkpoints" / "LATEST"
    if path.exists() and (not latest.exists() or path.stat().st_mtime >= latest.stat().st_mtime):
        data = json.loads(path.read_text())
        if data.get("episodes") == episodes and "per_task" in data:
            return data
    log(f"evaluating {run_dir}: {episodes} episodes per member")
    return evaluate.evaluate_run(run_dir, episodes)


def return_curves(out: Path, methods: list[str]) -> tuple[C.RunConfig, int, dict]:
    """`(config, min_steps, {(task, method): Curves})`: each method's return curves per
    task from the first unbiased step, read once for the table and the figure."""

    out = Path(out)
    cfg = C.load(out / methods[0] / "config.json")
    min_steps = compare.biased_steps(cfg)
    per = {}
    for m in methods:
        rows = curves.read_rows(out / m)
        for task in cfg.sweep_tasks:
            c = curves.curves_from_rows(curves.task_rows(rows, task), "return_mean",
                                        source=str(out / m / "metrics.jsonl"))
            per[task, m] = curves.from_step(c, min_steps)
    return cfg, min_steps, per


def summary(out: Path, methods: list[str], loaded=None) -> dict:
    """Per task, per method: the return curve's summary (from the first unbiased step)
    and the evaluation's per-seed percentages with their bootstrap intervals."""
    out = Path(out)
    cfg, min_steps, per = loaded or return_curves(out, methods)
    table: dict = {"env": cfg.env, "tasks": list(cfg.sweep_tasks), "seeds": cfg.seeds,
                   "total_steps": cfg.total_steps, "min_steps": min_steps, "per_task": {}}
    for task in cfg.sweep_tasks:
        row = {}
        for m in methods:
            entry = curves.summarise(per[task, m])
            ev = _read_eval(out / m)
            if ev is not None:
                table["episodes"] = ev["episodes"]
                per_seed = ev["per_task"][task]["per_seed"]
                seeds = sorted(per_seed, key=int)
                for stat, _ in STATS:
                    entry[stat] = curves.seed_stats(
                        np.array([100.0 * per_seed[s][stat] for s in seeds]))
            row[m] = entry
        table["per_task"][task] = row
    return table


def _read_eval(run_dir: Path) -> dict | None:
    path = Path(run_dir) / "eval.json"
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    return data if "per_task" in data else None


def write(out: Path, methods: list[str]) -> Path:
    """fig6.png, fig7.png (when evaluated), fig6.md and fig6.json from the run dirs."""
    out = Path(out)
    loaded = return_curves(out, methods)
    table = summary(out, methods, loaded)
    plot_fig6(out, methods, table, loaded[2])
    evaluated = all(STATS[0][0] in table["per_task"][t][m]
                    for t in table["tasks"] for m in methods)
    if evaluated:
        plot_fig7(out, methods, table)
    (out / "fig6.json").write_text(json.dumps(curves.json_safe(table), indent=1) + "\n")
    path = out / "fig6.md"
    path.write_text(markdown(table, methods, evaluated))
    return path


def plot_fig6(out: Path, methods: list[str], table: dict, per: dict) -> Path:
    """One panel per task: each method's return on that task (`per[task, method]`, from
    `return_curves`), mean and 95% band."""

    plt = plots.plt
    tasks = table["tasks"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.0 * len(tasks), 3.6), dpi=plots.DPI,
                             sharey=True)
    for ax, task in zip(np.atleast_1d(axes), tasks, strict=True):
        for m in methods:
            c = per[task, m]
            mean, lo, hi = curves.band(c)
            col = plots.colour(m)
            ax.plot(c.steps, mean, color=col, lw=1.6, label=plots.LABELS.get(m, m))
            ax.fill_between(c.steps, lo, hi, color=col, alpha=0.2, lw=0)
        ax.set_title(f"rubble reward {task.split('_', 1)[1]}")
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(plots.FuncFormatter(plots.format_steps))
        ax.grid(True, alpha=0.3)
        ax.set_xlim(left=0)
    first = np.atleast_1d(axes)[0]
    first.set_ylabel("student return (own task)")
    first.legend(fontsize=8, loc="best", framealpha=0.85)
    fig.suptitle(f"USAR, 10 rubble: teacher rubble reward 1, students below "
                 f"({table['seeds']} seeds)", fontsize=10)
    return plots.save(fig, out / "fig6.png")


def plot_fig7(out: Path, methods: list[str], table: dict) -> Path:
    """Rubble removed and victims found after training: bars per task and method, the
    mean over seeds with its 95% bootstrap interval."""

    plt = plots.plt
    tasks = table["tasks"]
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 3.8), dpi=plots.DPI)
    width = 0.8 / len(methods)
    x = np.arange(len(tasks))
    for ax, (stat, label) in zip(axes, STATS, strict=True):
        for i, m in enumerate(methods):
            s = [table["per_task"][t][m][stat] for t in tasks]
            mean = np.array([v["mean"] for v in s])
            err = np.array([[v["mean"] - v["lo"] for v in s], [v["hi"] - v["mean"] for v in s]])
            ax.bar(x + (i - (len(methods) - 1) / 2) * width, mean, width, yerr=err,
                   color=plots.colour(m), capsize=2, label=plots.LABELS.get(m, m))
        ax.set_xticks(x, [t.split("_", 1)[1] for t in tasks])
        ax.set_xlabel("student's rubble reward")
        ax.set_ylabel(label)
        ax.set_ylim(0, 105)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right", framealpha=0.85)
    fig.suptitle(f"USAR, 10 rubble: {table.get('episodes', '?')} evaluation episodes per "
                 f"seed, {table['seeds']} seeds", fontsize=10)
    return plots.save(fig, out / "fig7.png")


def markdown(table: dict, methods: list[str], evaluated: bool) -> str:
    lines = ["# USAR with 10 rubble: students at four rubble rewards (Fig. 6, 7)", "",
             f"{table['seeds']} seeds x {table['total_steps']:,} steps per task, all tasks and "
             "seeds of a method in one vmapped program. Return on the student's own task "
             f"(AUC and final from step {table['min_steps']:,}); mean [95% bootstrap CI].", ""]
    head = "| rubble reward | method | AUC | final |"
    rule = "|---|---|---|---|"
    if evaluated:
        head += " rubble removed % | victims found % |"
        rule += "---|---|"
        lines.insert(3, f"Evaluation: {table.get('episodes')} episodes per seed after training.")
    lines += [head, rule]
    for task in table["tasks"]:
        for m in methods:
            e = table["per_task"][task][m]
            cells = [task.split("_", 1)[1], m, curves.cell(e["auc"]), curves.cell(e["final"])]
            if evaluated:
                cells += [_pct(e[s]) for s, _ in STATS]
            lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Figures: `fig6.png` (return per task)"
              + (", `fig7.png` (rubble removed, victims found)." if evaluated else ".")]
    return "\n".join(lines) + "\n"


def _pct(stat: dict) -> str:
    return f"{stat['mean']:.1f} [{stat['lo']:.1f}, {stat['hi']:.1f}]"
