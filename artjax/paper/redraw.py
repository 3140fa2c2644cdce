"""`artjax plot`: redraw a figure from metric files alone (no training, no evaluation)."""

from __future__ import annotations

import json
from pathlib import Path

from artjax import config as C
from artjax.paper import compare, curves, plots, rubble_sweep, variants


def runs_in(where: Path) -> list[str]:
    """The run directories (those holding metrics.jsonl) directly under `where`."""
    return sorted(p.name for p in where.iterdir() if (p / "metrics.jsonl").exists()) \
        if where.is_dir() else []


def redraw(where: Path, methods: list[str], figure: str = "fig3", table: str = "") -> list[Path]:
    """The figures of `where`: one run's return curve, a reward sweep's Fig. 6/7 and table,
    or a comparison's return figure `FIGURE.png` (with the reference line of `TABLE.json`,
    else `results.json`) and its advice figure. Returns the files written; ValueError
    naming the runs there when `methods` (default: every run) are not all there."""
    where = Path(where)
    if (where / "metrics.jsonl").exists():  # one run: its return curve
        cfg = C.load(where / "config.json")
        return [plots.plot_returns(where.parent, [where.name], where / "return.png",
                                   f"{cfg.env}/{cfg.task}: {cfg.method} ({cfg.seeds} seeds)",
                                   labels={where.name: cfg.method})]
    found = runs_in(where)
    methods = methods or found
    missing = [m for m in methods if m not in found]
    if not found or missing:
        raise ValueError(f"{where} holds no run of {', '.join(missing) or 'any method'} "
                         f"(runs there: {', '.join(found) or 'none'})")
    cfg = C.load(where / methods[0] / "config.json")
    if cfg.sweep_tasks:  # reward sweeps (Fig. 6/7): a panel per task, and the evaluation
        path = rubble_sweep.write(where, methods)
        return [path] + [where / p for p in ("fig6.png", "fig7.png") if (where / p).exists()]
    refs = {}
    table_path = where / f"{table or figure}.json"
    if not table_path.exists():
        table_path = where / "results.json"
    if table_path.exists():
        ref = json.loads(table_path.read_text()).get("reference")
        if ref:
            refs[ref["label"]] = ref["value"]
    title = f"{cfg.env}: student return on the target task ({cfg.seeds} seeds)"
    written = [plots.plot_returns(where, methods, where / f"{figure}.png", title,
                                  reference=refs, labels=compare.LABELS,
                                  min_steps=compare.biased_steps(cfg))]
    advising = [m for m in methods
                if variants.VARIANTS.get(m, (m,))[0] in C.ADVISING_METHODS
                and curves.has_metric(curves.read_rows(where / m), "advice_prob")]
    if advising:
        written.append(plots.plot_advice(where, advising, where / f"{figure}_advice.png",
                                         f"{cfg.env}: advice probability"))
    return written
