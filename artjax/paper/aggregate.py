"""Aggregates over seeds and environments: interquartile means with stratified bootstrap
confidence intervals (Agarwal et al. 2021, the `rliable` method, written out here).

With few seeds per env the mean is at the mercy of one seed and the median throws most of
them away; the interquartile mean (IQM: the mean of the middle 50% of the pooled scores,
`scipy.stats.trim_mean(x, 0.25)`) is between the two. Its CI resamples seeds *within* each
env (stratified), so every resample keeps every env.

Scores from different envs are put on one scale first: `normalise` maps a method's score
to the share of the gap closed between learning alone (no advice, 0) and the ideal
teacher's return (1).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

N_BOOT = 2000
LEVEL = 0.95


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean after cutting the lowest and highest 25% (as
    `scipy.stats.trim_mean(x, 0.25)`: int(0.25 n) from each end), NaNs dropped."""
    x = np.sort(np.asarray(x, dtype=float).ravel())
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan
    cut = int(0.25 * x.size)
    return float(x[cut:x.size - cut].mean())


def stratified_bootstrap_ci(
    per_task: Sequence[np.ndarray], stat: Callable[[np.ndarray], float] = iqm,
    n_boot: int = N_BOOT, level: float = LEVEL, seed: int = 0,
) -> tuple[float, float, float]:
    """`(point, lo, hi)`: `stat` of the pooled scores of all tasks (one array of seeds per
    task) and its percentile CI over resamples that draw each task's seeds with replacement
    from that task alone."""
    tasks = [np.asarray(t, dtype=float).ravel() for t in per_task]
    tasks = [t[np.isfinite(t)] for t in tasks]
    tasks = [t for t in tasks if t.size]
    if not tasks:
        return math.nan, math.nan, math.nan
    point = stat(np.concatenate(tasks))
    rng = np.random.default_rng(seed)
    boots = np.empty(n_boot)
    for b in range(n_boot):
        boots[b] = stat(np.concatenate([t[rng.integers(0, t.size, t.size)] for t in tasks]))
    lo, hi = np.percentile(boots, [100 * (1 - level) / 2, 100 * (1 + level) / 2])
    return point, float(lo), float(hi)


def normalise(scores: np.ndarray, zero: float, one: float) -> np.ndarray:
    """(scores - zero) / (one - zero); NaN where the scale is degenerate."""
    scale = one - zero
    if not math.isfinite(scale) or abs(scale) < 1e-12:
        return np.full(np.shape(scores), math.nan)
    return (np.asarray(scores, dtype=float) - zero) / scale


def normalised_scores(results: dict, metric: str = "auc", zero_method: str = "no_advice"):
    """From a compare table's JSON (`curves.write_results`): per method, its seeds' `metric`
    normalised so that `zero_method`'s mean is 0 and the table's reference (the ideal
    teacher's return) is 1. Methods missing the zero method or a reference: {}."""
    methods = results.get("methods", {})
    ref = results.get("reference")
    if zero_method not in methods or not ref:
        return {}
    zero = np.nanmean(np.asarray(methods[zero_method][metric]["per_seed"], dtype=float))
    return {m: normalise(np.asarray(s[metric]["per_seed"], dtype=float), zero, ref["value"])
            for m, s in methods.items()}


def aggregate_table(per_env: dict[str, dict], metric: str = "auc",
                    zero_method: str = "no_advice") -> str:
    """Markdown: per method, the IQM [95% stratified bootstrap CI] of its normalised
    `metric` over the envs of `per_env` (env -> compare table JSON) that ran it."""
    scores: dict[str, dict[str, np.ndarray]] = {}
    for env, res in per_env.items():
        for m, s in normalised_scores(res, metric, zero_method).items():
            scores.setdefault(m, {})[env] = s
    if not scores:
        return "(no comparison with a `no_advice` run and a reference yet)\n"
    lines = [f"| method | IQM of normalised {metric} [95% CI] | envs |", "|---|---|---|"]
    for m, by_env in scores.items():
        point, lo, hi = stratified_bootstrap_ci(list(by_env.values()))
        lines.append(f"| {m} | {point:.3f} [{lo:.3f}, {hi:.3f}] | "
                     f"{', '.join(sorted(by_env))} |")
    return "\n".join(lines) + "\n"
