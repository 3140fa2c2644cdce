"""`aggregate` on rliable: the IQM against a hand computation, its stratified bootstrap CI
against the hand-written bootstrap it replaced, and the same CI for the same input."""

import math
import re

import numpy as np
import pytest
from scipy import stats

from artjax.paper import aggregate

pytestmark = pytest.mark.timeout(120)

# The sample: method "art"'s normalised AUC on 4 envs x 4 seeds (0 = no advice's mean,
# 1 = the ideal teacher's return). Pooled and sorted, the 16 values are
#   -0.20 0.05 0.10 0.15 | 0.20 0.30 0.35 0.40 0.45 0.50 0.55 0.60 | 0.65 0.70 0.90 1.20
# so the IQM (drop the lowest and the highest quarter, 4 each, mean the middle 8) is
# (0.20 + 0.30 + 0.35 + 0.40 + 0.45 + 0.50 + 0.55 + 0.60) / 8 = 3.35 / 8 = 0.41875.
ART = {"usar": [0.10, 0.35, 0.60, 0.90], "nav": [0.05, 0.20, 0.45, 0.70],
       "rubble": [0.30, 0.50, 0.55, 1.20], "skiing": [-0.20, 0.15, 0.40, 0.65]}
HAND_IQM = 3.35 / 8
# Each env's own raw scale: (no advice's mean, the ideal teacher's return).
SCALE = {"usar": (1.0, 3.0), "nav": (-2.0, 6.0), "rubble": (10.0, 30.0), "skiing": (0.0, 1.0)}
NO_ADVICE = [-0.1, 0.1, -0.05, 0.05]  # normalised; mean 0


def _per_env() -> dict[str, dict]:
    """Compare table JSONs (the shape `aggregate_table` reads) with raw scores that
    normalise to `ART` and `NO_ADVICE`."""
    def raw(env, xs):
        zero, one = SCALE[env]
        return [zero + x * (one - zero) for x in xs]
    return {env: {"reference": {"label": "ideal", "value": SCALE[env][1]},
                  "methods": {"no_advice": {"auc": {"per_seed": raw(env, NO_ADVICE)}},
                              "art": {"auc": {"per_seed": raw(env, ART[env])}}}}
            for env in ART}


def _tasks() -> list[np.ndarray]:
    return [np.asarray(aggregate.normalised_scores(res)["art"]) for res in _per_env().values()]


# The hand-written code this module had before rliable (artjax/paper/aggregate.py until
# this change), copied as the reference.
def _old_iqm(x):
    x = np.sort(np.asarray(x, dtype=float).ravel())
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan
    cut = int(0.25 * x.size)
    return float(x[cut:x.size - cut].mean())


def _old_stratified_bootstrap_ci(per_task, stat=_old_iqm, n_boot=2000, level=0.95, seed=0):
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


def _endpoint_tolerance(lo: float, hi: float) -> float:
    """Four standard errors of the difference of two independent Monte Carlo estimates of
    a 2.5% (or 97.5%) bootstrap quantile from N_BOOT resamples each. One estimate's SE is
    sqrt(p (1 - p) / B) / f(q_p); for a roughly normal bootstrap distribution with sd
    sigma = (hi - lo) / (2 * 1.96), f(q_p) = phi(1.96) / sigma, so SE ~= 0.060 sigma at
    B = 2000 (0.0047 on the sample here: over 100 seeds the old code's endpoints spread
    0.0048 and 0.0045). The difference: sqrt(2) SE; 4 of those ~= 0.34 sigma ~= 0.026."""
    p, b = (1 - aggregate.LEVEL) / 2, aggregate.N_BOOT
    sigma = (hi - lo) / (2 * stats.norm.ppf(1 - p))
    se = math.sqrt(p * (1 - p) / b) / stats.norm.pdf(stats.norm.ppf(p)) * sigma
    return 4 * math.sqrt(2) * se


def test_the_sample_normalises_to_the_table_above():
    for env, t in zip(ART, _tasks(), strict=True):
        np.testing.assert_allclose(t, ART[env], atol=1e-12)


def test_iqm_is_the_hand_computation():
    pooled = np.concatenate(_tasks())
    assert aggregate.iqm(pooled) == pytest.approx(HAND_IQM, abs=1e-12)
    assert aggregate.iqm(np.append(pooled, [np.nan, np.inf])) == pytest.approx(HAND_IQM)
    point, lo, hi = aggregate.stratified_bootstrap_ci(_tasks())
    assert point == pytest.approx(HAND_IQM, abs=1e-12)
    assert lo < point < hi


def test_same_input_same_ci_and_the_global_generator_is_left_alone():
    np.random.seed(123)
    expected_next = np.random.random()
    np.random.seed(123)
    first = aggregate.stratified_bootstrap_ci(_tasks())
    second = aggregate.stratified_bootstrap_ci(_tasks())
    assert first == second
    assert np.random.random() == expected_next
    assert aggregate.stratified_bootstrap_ci(_tasks(), seed=1) != first  # the seed is used


@pytest.mark.parametrize("ragged", [False, True])
def test_ci_agrees_with_the_hand_written_bootstrap_to_monte_carlo_noise(ragged):
    tasks = _tasks()
    if ragged:  # rliable's other path: one array per task (a seed lost, a NaN seed)
        tasks = [tasks[0], tasks[1][:3], tasks[2], np.append(tasks[3], np.nan)]
    point, lo, hi = aggregate.stratified_bootstrap_ci(tasks)
    old_point, old_lo, old_hi = _old_stratified_bootstrap_ci(tasks)
    assert point == pytest.approx(old_point, abs=1e-12)
    tol = _endpoint_tolerance(old_lo, old_hi)
    assert lo == pytest.approx(old_lo, abs=tol)
    assert hi == pytest.approx(old_hi, abs=tol)


def test_aggregate_table_reports_the_rliable_numbers():
    table = aggregate.aggregate_table(_per_env())
    lines = table.splitlines()
    assert lines[0] == "| method | IQM of normalised auc [95% CI] | envs |"
    row = next(line for line in lines if line.startswith("| art |"))
    m = re.fullmatch(r"\| art \| (\S+) \[(\S+), (\S+)\] \| (.+) \|", row)
    assert m is not None, row
    point, lo, hi = aggregate.stratified_bootstrap_ci(_tasks())
    assert [float(g) for g in m.groups()[:3]] == [round(v, 3) for v in (point, lo, hi)]
    assert m.group(4) == "nav, rubble, skiing, usar"
    assert table == aggregate.aggregate_table(_per_env())
