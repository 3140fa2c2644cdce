"""Interquartile means and stratified bootstrap CIs (the rliable method)."""

import numpy as np
import pytest
from scipy import stats

from artjax.paper import aggregate

pytestmark = pytest.mark.timeout(120)


def test_iqm_is_scipys_trimmed_mean():
    rng = np.random.default_rng(0)
    for n in (4, 5, 8, 13):
        x = rng.normal(size=n)
        assert aggregate.iqm(x) == pytest.approx(stats.trim_mean(x, 0.25))
    assert aggregate.iqm([1.0, 2.0, 3.0, 4.0, 1000.0]) == pytest.approx(3.0)
    assert np.isnan(aggregate.iqm([]))


def test_stratified_bootstrap_keeps_every_task():
    # Task A's seeds are all 0, task B's all 10: any resample that keeps both tasks pools
    # half zeros and half tens, so the IQM never leaves 5 (an unstratified one would).
    a, b = np.zeros(4), np.full(4, 10.0)
    point, lo, hi = aggregate.stratified_bootstrap_ci([a, b])
    assert point == lo == hi == pytest.approx(5.0)
    rng = np.random.default_rng(1)
    x = rng.normal(size=50)
    point, lo, hi = aggregate.stratified_bootstrap_ci([x], stat=np.mean)
    assert lo < point < hi
    assert hi - lo == pytest.approx(2 * 1.96 * x.std() / np.sqrt(50), rel=0.25)


def test_normalised_scores_put_no_advice_at_zero_and_the_reference_at_one():
    res = {"reference": {"label": "ideal", "value": 2.0},
           "methods": {"no_advice": {"auc": {"per_seed": [1.0, 1.0]}},
                       "art": {"auc": {"per_seed": [2.0, 1.5]}}}}
    s = aggregate.normalised_scores(res)
    np.testing.assert_allclose(s["no_advice"], [0.0, 0.0])
    np.testing.assert_allclose(s["art"], [1.0, 0.5])
    table = aggregate.aggregate_table({"usar": res})
    assert "| art |" in table and "usar" in table
