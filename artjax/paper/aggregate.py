"""Aggregates over seeds and environments: interquartile means with stratified bootstrap
confidence intervals (Agarwal et al. 2021), computed with their library, `rliable`.

With few seeds per env the mean is at the mercy of one seed and the median throws most of
them away; the interquartile mean (IQM: the mean of the middle 50% of the pooled scores,
`rliable.metrics.aggregate_iqm`, i.e. `scipy.stats.trim_mean(x, 0.25)`) is between the two.
Its CI (`rliable.library.get_interval_estimates`, percentile method) resamples seeds
*within* each env (stratified), so every resample keeps every env.

Scores from different envs are put on one scale first: `normalise` maps a method's score
to the share of the gap closed between learning alone (no advice, 0) and the ideal
teacher's return (1).

Reproducibility: rliable 1.2.0's bootstraps draw their resamples from NumPy's global
generator (`np.random.choice` in `StratifiedBootstrap.update_indices`), not from the
`random_state` they accept (that only reaches `arch`, which then warns it is deprecated).
So `seed` here seeds the global generator for the one call and restores its state after
(`_global_numpy_seed`): the same input gives the same CI, and the caller's global stream is
left as it was. Not thread-safe. rliable is imported inside the functions: it pulls in
arch, statsmodels and pandas (about 2 s), and every `artjax` command imports this module.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator, Sequence

import numpy as np

N_BOOT = 2000
LEVEL = 0.95


def iqm(x: np.ndarray) -> float:
    """Interquartile mean (`rliable.metrics.aggregate_iqm`: `scipy.stats.trim_mean(x, 0.25)`,
    int(0.25 n) cut from each end) of the finite values of `x`; NaN if there are none."""
    from rliable import metrics

    x = np.asarray(x, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan
    return float(metrics.aggregate_iqm(x))


@contextlib.contextmanager
def _global_numpy_seed(seed: int) -> Iterator[None]:
    """Seed `np.random`'s global generator inside the block; put its state back after."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def stratified_bootstrap_ci(
    per_task: Sequence[np.ndarray], stat: Callable[[np.ndarray], float] = iqm,
    n_boot: int = N_BOOT, level: float = LEVEL, seed: int = 0,
) -> tuple[float, float, float]:
    """`(point, lo, hi)`: `stat` of the pooled scores of all tasks (one array of seeds per
    task; non-finite seeds dropped, empty tasks too) and its percentile CI over `n_boot`
    resamples that draw each task's seeds with replacement from that task alone
    (`rliable.library.get_interval_estimates`). Tasks with the same number of seeds go in
    as rliable's (seeds x tasks) matrix (`StratifiedBootstrap`); a ragged set goes in as one
    (seeds x 1) array per task (`StratifiedIndependentBootstrap`), the same resampling."""
    from rliable import library

    tasks = [np.asarray(t, dtype=float).ravel() for t in per_task]
    tasks = [t[np.isfinite(t)] for t in tasks]
    tasks = [t for t in tasks if t.size]
    if not tasks:
        return math.nan, math.nan, math.nan

    scores: np.ndarray | list[np.ndarray]
    if len({t.size for t in tasks}) == 1:
        scores = np.stack(tasks, axis=1)  # (seeds, tasks)

        def func(s: np.ndarray) -> np.ndarray:
            return np.array([stat(s.ravel())])
    else:
        scores = [t[:, None] for t in tasks]

        def func(*s: np.ndarray) -> np.ndarray:
            return np.array([stat(np.concatenate([a.ravel() for a in s]))])

    with _global_numpy_seed(seed):
        points, intervals = library.get_interval_estimates(
            {"scores": scores}, func, method="percentile", reps=n_boot,
            confidence_interval_size=level)
    lo, hi = np.asarray(intervals["scores"], dtype=float).ravel()
    return float(np.ravel(points["scores"])[0]), float(lo), float(hi)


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
