"""Learning-curve statistics from metric files alone: smoothing, bootstrap bands, result tables.

A run directory holds `metrics.jsonl`, one row per seed per update (see `artjax.run.runner`);
a compare directory holds one run directory per method. Nothing here needs JAX, so results
can be summarised on any machine that has the files.

Choices (documented because they change numbers):
- Smoothing reproduces RLlib's `episode_reward_mean`, which the paper plots (Fig. 3): at
  each update, the episode-weighted mean of `return_mean` over the most recent updates that
  together hold at least `smooth_episodes` completed episodes (whole updates, so the window
  may hold slightly more; fewer while fewer have completed). NaN until the first episode.
- AUC is the trapezoid area under a seed's curve over its *defined* points only, divided by
  the env-step range those points span: the average return over training, with the steps
  before the first completed episode (and any NaN gap, bridged linearly) left out rather
  than counted as 0 or as the first value. A single defined point gives its value.
- "Reaching 90% of the reference" means the curve reaches `reference - 0.1 * |reference|`
  (= 0.9 x reference for a positive reference, and still "within 10% of it" for Skiing's
  negative returns, where 0.9 x reference would lie above the reference).
- CIs are 95% percentile bootstraps of the mean over seeds (seed indices resampled).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

# Metrics that are per-episode means, weighted by `episodes` when smoothed.
EPISODE_METRICS = ("return_mean", "episode_length_mean")
N_BOOT = 2000
LEVEL = 0.95
FINAL_FRACTION = 0.1  # `final` is the mean over the last 10% of updates
THRESHOLD_FRACTION = 0.9  # `steps_to_threshold`: first step at 90% of the reference


class Curves(NamedTuple):
    """One metric of one run: `values[s, u]` for seed `seeds[s]` at env step `steps[u]`."""

    steps: np.ndarray  # (U,) env steps of the updates every seed has
    values: np.ndarray  # (S, U) float, NaN where undefined
    seeds: list[int]


# ---------------------------------------------------------------------------- reading


def read_rows(run_dir: str | Path) -> list[dict[str, Any]]:
    """The rows of `run_dir/metrics.jsonl`; ValueError naming the path if it is missing.

    An unparsable *last* line without a newline (a write cut short by a crash) is ignored;
    an unparsable line anywhere else is an error naming the line.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"run directory {run_dir} does not exist")
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        raise ValueError(f"{path} does not exist (is {run_dir} a run directory?)")
    text = path.read_text()
    lines = text.split("\n")
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:  # no trailing newline: a partial final write
                continue
            raise ValueError(f"{path}:{i + 1}: not a JSON row ({e})") from None
    if not rows:
        raise ValueError(f"{path} holds no metric rows")
    return rows


def has_metric(rows: list[dict[str, Any]], metric: str) -> bool:
    """Whether any row carries `metric` (a no-advice run has no `advice_prob`)."""
    return any(metric in r for r in rows)


def smooth_returns(means: np.ndarray, episodes: np.ndarray, window: int) -> np.ndarray:
    """Episode-weighted running mean over the latest updates holding >= `window` episodes.

    means, episodes: (U,) per-update mean and count of completed episodes (NaN mean where
    the count is 0). Reproduces RLlib's `episode_reward_mean` at update granularity.
    """
    means = np.asarray(means, dtype=float)
    episodes = np.nan_to_num(np.asarray(episodes, dtype=float), nan=0.0)
    episodes = np.where(np.isfinite(means), np.maximum(episodes, 0.0), 0.0)
    totals = np.where(episodes > 0, means, 0.0) * episodes
    c_eps = np.concatenate([[0.0], np.cumsum(episodes)])  # c_eps[u + 1] = episodes up to u
    c_tot = np.concatenate([[0.0], np.cumsum(totals)])
    out = np.full(means.shape, np.nan)
    for u in range(len(means)):
        if c_eps[u + 1] == 0:
            continue
        # Latest start j with episodes in [j, u] >= window; 0 if there are not that many yet.
        j = int(np.searchsorted(c_eps, c_eps[u + 1] - window, side="right")) - 1
        j = min(max(j, 0), u)
        out[u] = (c_tot[u + 1] - c_tot[j]) / (c_eps[u + 1] - c_eps[j])
    return out


def curves_from_rows(
    rows: list[dict[str, Any]], metric: str = "return_mean", smooth_episodes: int | None = 100,
    source: str = "metrics",
) -> Curves:
    """`Curves` of `metric` over the updates all seeds have (see `load_metric`)."""
    if not has_metric(rows, metric):
        raise ValueError(f"{source}: no row has the metric {metric!r}")
    tasks = {r["task"] for r in rows if "task" in r}
    if len(tasks) > 1:
        raise ValueError(f"{source}: rows of a sweep over {len(tasks)} tasks "
                         f"({', '.join(sorted(tasks))}); pick one with `task=`")
    by_seed: dict[int, dict[int, dict]] = {}
    for r in rows:
        if "seed" not in r or "update" not in r:
            raise ValueError(f"{source}: row without 'seed'/'update': {r}")
        by_seed.setdefault(int(r["seed"]), {})[int(r["update"])] = r  # a repeat: last wins
    seeds = sorted(by_seed)
    if smooth_episodes is not None and smooth_episodes < 1:
        raise ValueError(f"smooth_episodes must be >= 1 or None, got {smooth_episodes}")
    smooth = smooth_episodes is not None and metric in EPISODE_METRICS
    common = set.intersection(*(set(u) for u in by_seed.values()))
    updates = sorted(common)

    def col(seed_rows: list[dict], key: str) -> np.ndarray:
        return np.array([_num(r.get(key)) for r in seed_rows], dtype=float)

    values = np.full((len(seeds), len(updates)), np.nan)
    for s, seed in enumerate(seeds):
        seed_rows = [by_seed[seed][u] for u in sorted(by_seed[seed])]  # full history
        v = col(seed_rows, metric)
        if smooth:
            if not has_metric(seed_rows, "episodes"):
                raise ValueError(
                    f"{source}: smoothing {metric!r} needs the 'episodes' column "
                    "(pass smooth_episodes=None for raw values)"
                )
            v = smooth_returns(v, col(seed_rows, "episodes"), int(smooth_episodes))
        keep = np.isin([r["update"] for r in seed_rows], updates)
        values[s] = v[keep]
    if updates:
        first = by_seed[seeds[0]]
        if all("env_steps" in first[u] for u in updates):
            steps = np.array([float(first[u]["env_steps"]) for u in updates])
        else:
            raise ValueError(f"{source}: rows without 'env_steps'")
    else:
        steps = np.zeros(0)
    return Curves(steps=steps, values=values, seeds=seeds)


def load_metric(
    run_dir: str | Path, metric: str = "return_mean", smooth_episodes: int | None = 100,
    task: str | None = None,
) -> Curves:
    """One metric of a run directory as (seeds x updates) curves against env steps.

    Only the updates every seed has are kept (an interrupted run may be ragged); smoothing
    (episode metrics only, see the module docstring) uses each seed's full history first.
    `smooth_episodes=None` gives the raw per-update values; other metrics are never smoothed.
    A sweep's rows (labelled by task) need `task`, the task whose members to read.
    """
    run_dir = Path(run_dir)
    return curves_from_rows(task_rows(read_rows(run_dir), task), metric, smooth_episodes,
                            source=str(run_dir / "metrics.jsonl"))


def task_rows(rows: list[dict[str, Any]], task: str | None) -> list[dict[str, Any]]:
    """The rows of one task of a sweep (`task` None: all rows, as for a one-task run)."""
    if task is None:
        return rows
    out = [r for r in rows if r.get("task") == task]
    if not out:
        have = sorted({r["task"] for r in rows if "task" in r})
        raise ValueError(f"no rows of task {task!r}; the run has "
                         + (f"tasks {', '.join(have)}" if have else "no sweep tasks"))
    return out


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


# -------------------------------------------------------------------------- bootstrap


def _boot_means(x: np.ndarray, n_boot: int, seed: int, chunk: int = 2_000_000) -> np.ndarray:
    """(n_boot, U) NaN-ignoring means of `x` (S, U) over seed indices resampled once."""
    s, u = x.shape
    idx = np.random.default_rng(seed).integers(0, s, size=(n_boot, s))
    out = np.empty((n_boot, u))
    step = max(1, chunk // max(n_boot * s, 1))
    with np.errstate(invalid="ignore", divide="ignore"):
        for a in range(0, u, step):
            block = x[:, a:a + step][idx]  # (n_boot, S, block)
            ok = np.isfinite(block)
            out[:, a:a + step] = np.where(ok, block, 0.0).sum(1) / ok.sum(1)
    return out


def _percentiles(means: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    q = 100 * np.array([(1 - level) / 2, (1 + level) / 2])
    lo = np.full(means.shape[1:], np.nan)
    hi = np.full(means.shape[1:], np.nan)
    ok = np.isfinite(means).any(0)
    if ok.any():
        lo[ok], hi[ok] = np.nanpercentile(means[:, ok], q, axis=0)
    return lo, hi


def bootstrap_ci(
    samples: np.ndarray, n_boot: int = N_BOOT, level: float = LEVEL, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean of `samples` (NaNs dropped; one sample: lo = hi)."""
    x = np.asarray(samples, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan
    if x.size == 1:
        return float(x[0]), float(x[0])
    lo, hi = _percentiles(_boot_means(x[:, None], n_boot, seed), level)
    return float(lo[0]), float(hi[0])


def band(
    curves: Curves, n_boot: int = N_BOOT, level: float = LEVEL, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pointwise (mean, lo, hi) over seeds: one resampling of seeds applied to every step.

    At a step where some seeds are NaN each resample averages its defined seeds; where no
    seed is NaN the interval equals `bootstrap_ci` of that column with the same `seed`.
    """
    v = np.asarray(curves.values, dtype=float)
    ok = np.isfinite(v)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(ok, v, 0.0).sum(0) / ok.sum(0)
    if v.shape[0] <= 1:
        return mean, mean.copy(), mean.copy()
    lo, hi = _percentiles(_boot_means(v, n_boot, seed), level)
    return mean, lo, hi


# -------------------------------------------------------------------------- summaries


def auc(steps: np.ndarray, values: np.ndarray) -> float:
    """Average of a curve over env steps: trapezoid over its defined points / their range."""
    steps = np.asarray(steps, dtype=float)
    values = np.asarray(values, dtype=float)
    ok = np.isfinite(values)
    if not ok.any():
        return math.nan
    x, y = steps[ok], values[ok]
    if x[-1] == x[0]:
        return float(y.mean())
    return float(np.trapezoid(y, x) / (x[-1] - x[0]))


def threshold(reference: float) -> float:
    """The return that counts as reaching 90% of `reference` (see the module docstring)."""
    return reference - (1 - THRESHOLD_FRACTION) * abs(reference)


def seed_stats(per_seed: np.ndarray) -> dict[str, Any]:
    per_seed = np.asarray(per_seed, dtype=float)
    ok = np.isfinite(per_seed)
    lo, hi = bootstrap_ci(per_seed)
    return {
        "per_seed": [float(v) for v in per_seed],
        "mean": float(per_seed[ok].mean()) if ok.any() else math.nan,
        "lo": lo,
        "hi": hi,
    }


def from_step(curves: Curves, min_steps: int) -> Curves:
    """The curves from env step `min_steps` on. Early updates are biased: the first
    episodes to end are the short ones (in USAR the successful ones), so a return curve's
    first `num_envs x max_steps` steps overstate the policy."""
    keep = np.asarray(curves.steps) >= min_steps
    return curves._replace(steps=np.asarray(curves.steps)[keep],
                           values=np.asarray(curves.values)[:, keep])


def summarise(curves: Curves, reference: float | None = None) -> dict[str, Any]:
    """AUC, final return and steps to 90% of `reference`, per seed and as mean [95% CI].

    `final` is the mean over the last 10% of updates (at least one); `steps_to_threshold`
    is the first env step where a seed's curve reaches `threshold(reference)`, NaN for a
    seed that never does, its CI taken over the seeds that did (`reached` of `n_seeds`).
    """
    steps, values = np.asarray(curves.steps, float), np.asarray(curves.values, float)
    n_seeds, n_updates = values.shape
    n_final = max(1, math.ceil(FINAL_FRACTION * n_updates)) if n_updates else 0
    with np.errstate(invalid="ignore"):
        finals = [_nanmean(v[n_updates - n_final:]) for v in values]
    out: dict[str, Any] = {
        "seeds": list(curves.seeds),
        "n_seeds": n_seeds,
        "n_updates": n_updates,
        "auc": seed_stats(np.array([auc(steps, v) for v in values])),
        "final": seed_stats(np.array(finals)),
    }
    if reference is not None:
        goal = threshold(reference)
        hit = []
        for v in values:
            at = np.flatnonzero(np.isfinite(v) & (v >= goal))
            hit.append(float(steps[at[0]]) if at.size else math.nan)
        stat = seed_stats(np.array(hit))
        stat["reached"] = int(np.isfinite(hit).sum())
        stat["threshold"] = float(goal)
        out["steps_to_threshold"] = stat
        out["reference"] = float(reference)
    return out


def _nanmean(v: np.ndarray) -> float:
    ok = np.isfinite(v)
    return float(v[ok].mean()) if ok.any() else math.nan


# ---------------------------------------------------------------------------- tables


def summarise_compare(
    compare_dir: str | Path, methods: list[str], reference: float | None,
    smooth_episodes: int | None = 100, min_steps: int = 0,
) -> dict[str, dict[str, Any]]:
    """`summarise` of each method's smoothed return curve in `compare_dir/<method>/`, from
    env step `min_steps` on."""
    compare_dir = Path(compare_dir)
    return {
        m: summarise(from_step(load_metric(compare_dir / m, "return_mean", smooth_episodes),
                               min_steps), reference)
        for m in methods
    }


def _fmt(x: float, steps: bool = False) -> str:
    if x is None or not math.isfinite(x):
        return "n/a"
    return f"{x:,.0f}" if steps else f"{x:.3f}"


def cell(stat: dict[str, Any], steps: bool = False) -> str:
    if not math.isfinite(stat["mean"]):
        return "n/a"
    return (f"{_fmt(stat['mean'], steps)} [{_fmt(stat['lo'], steps)}, "
            f"{_fmt(stat['hi'], steps)}]")


def _table(summaries: dict[str, dict[str, Any]], reference: float | None,
           reference_label: str, smooth_episodes: int | None, min_steps: int = 0) -> str:
    ns = sorted({s["n_seeds"] for s in summaries.values()})
    n_text = f"n = {ns[0]} seeds" if len(ns) == 1 else "n = seeds per method (last column)"
    smooth = (f"mean return of the last {smooth_episodes} episodes" if smooth_episodes
              else "per-update mean return")
    head = (f"Mean over seeds with its 95% percentile bootstrap CI over seeds "
            f"[lo, hi] ({n_text}, {N_BOOT} resamples); curves: {smooth}; AUC = average "
            f"return over training; final = last {FINAL_FRACTION:.0%} of updates.")
    if min_steps:
        head += (f" Statistics from env step {min_steps:,} on (before it the first episodes "
                 "to end, the short ones, bias the returns).")
    cols = ["method", "AUC", "final return"]
    if reference is not None:
        goal = threshold(reference)
        head += (f" Reference: {reference_label} = {reference:.3f}; steps to 90% = first "
                 f"env step with return >= {goal:.3f}, CI over the seeds that reached it.")
        cols += [f"steps to 90% of {reference_label}", "seeds reached"]
    else:
        head += " No reference given, so no steps-to-threshold."
    cols += ["seeds"]
    lines = [head, "", "| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for m, s in summaries.items():
        cells = [m, cell(s["auc"]), cell(s["final"])]
        if reference is not None:
            st = s["steps_to_threshold"]
            cells += [cell(st, steps=True), f"{st['reached']}/{s['n_seeds']}"]
        cells += [str(s["n_seeds"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def results_table(
    compare_dir: str | Path, methods: list[str], reference: float | None,
    reference_label: str = "reference", smooth_episodes: int | None = 100, min_steps: int = 0,
) -> str:
    """A Markdown table: one row per method, AUC / final / steps to 90% as mean [lo, hi]."""
    summaries = summarise_compare(compare_dir, methods, reference, smooth_episodes, min_steps)
    return _table(summaries, reference, reference_label, smooth_episodes, min_steps)


def json_safe(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    return x


def write_results(
    compare_dir: str | Path, methods: list[str], reference: float | None,
    reference_label: str = "reference", extra_markdown: str = "",
    smooth_episodes: int | None = 100, min_steps: int = 0, name: str = "results",
    extra_json: dict | None = None,
) -> Path:
    """Write `NAME.md` (table + `extra_markdown`) and `NAME.json` (same numbers, NaN
    as null) into `compare_dir` (NAME default `results`); returns the path of the `.md`."""
    compare_dir = Path(compare_dir)
    summaries = summarise_compare(compare_dir, methods, reference, smooth_episodes, min_steps)
    table = _table(summaries, reference, reference_label, smooth_episodes, min_steps)
    md = "# Results\n\n" + table
    if extra_markdown:
        md += "\n" + extra_markdown.rstrip("\n") + "\n"
    path = compare_dir / f"{name}.md"
    path.write_text(md)
    payload = {
        "ci": {"kind": "percentile bootstrap of the mean over seeds", "level": LEVEL,
               "n_boot": N_BOOT},
        "metric": "return_mean",
        "smooth_episodes": smooth_episodes,
        "min_steps": min_steps,
        "final_fraction": FINAL_FRACTION,
        "reference": None if reference is None else {
            "label": reference_label, "value": float(reference),
            "threshold": threshold(reference)},
        "methods": summaries,
        **(extra_json or {}),
    }
    (compare_dir / f"{name}.json").write_text(json.dumps(json_safe(payload), indent=2) + "\n")
    return path
