"""Curve statistics against hand-worked cases: smoothing, AUC, final, threshold, CIs, tables."""

import json
import math
import random
import re

import numpy as np
import pytest

from artjax.paper import curves

STEP = 1000  # env steps per update in the synthetic runs


def write_run(run_dir, returns, episodes=10, advice=True, shuffle=True):
    """A run directory from `returns[seed] = [return_mean or None per update]`."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text("{}")
    rows = []
    for seed, rets in returns.items():
        for u, r in enumerate(rets, start=1):
            eps = episodes(seed, u) if callable(episodes) else episodes
            row = {"seed": seed, "update": u, "env_steps": STEP * u, "return_mean": r,
                   "episode_length_mean": None if r is None else 50.0,
                   "episodes": 0 if r is None else eps}
            if advice:
                row["advice_prob"] = max(0.0, 0.8 - 0.1 * u)
                row["advised_fraction"] = max(0.0, 0.8 - 0.1 * u) * 0.9
            rows.append(row)
    if shuffle:  # the reader must not rely on the order
        random.Random(0).shuffle(rows)
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return run_dir


def linear(slope, n, nulls=0):
    return [None if u <= nulls else slope * u for u in range(1, n + 1)]


def make_compare(root):
    """Three methods, 3 seeds (ids 3, 7, 11); seed 11 of `art` stopped two updates early."""
    write_run(root / "art", {3: linear(0.10, 20, 2), 7: linear(0.12, 20, 2),
                             11: linear(0.11, 18, 2)})
    write_run(root / "non_adaptive", {3: linear(0.05, 20, 1), 7: linear(0.06, 20, 1),
                                      11: linear(0.04, 20, 1)})
    write_run(root / "no_advice", {3: linear(0.01, 20), 7: linear(0.02, 20),
                                   11: linear(0.015, 20)}, advice=False)
    return root


# ------------------------------------------------------------------ loading, smoothing


def test_smoothing_hand_worked():
    # Episodes 50, 50, 100 with means 1, 2, 4 and a window of 100 episodes:
    # u1: only 50 so far -> 1; u2: 50 + 50 -> 1.5; u3: its own 100 suffice -> 4.
    got = curves.smooth_returns(np.array([1.0, 2.0, 4.0]), np.array([50, 50, 100]), 100)
    np.testing.assert_allclose(got, [1.0, 1.5, 4.0])
    # Leading update with no episode -> NaN; an empty update later carries the last window.
    got = curves.smooth_returns(np.array([np.nan, 1.0, 3.0, np.nan]),
                                np.array([0, 60, 60, 0]), 100)
    np.testing.assert_allclose(got, [np.nan, 1.0, 2.0, 2.0])
    # Whole updates: 30 + 30 + 30 < 100, so the fourth window reaches back to the first.
    got = curves.smooth_returns(np.array([1.0, 2.0, 3.0, 4.0, 5.0]), np.full(5, 30), 100)
    np.testing.assert_allclose(got, [1.0, 1.5, 2.0, 2.5, 3.5])


def test_load_metric_smoothed_and_raw(tmp_path):
    eps = {1: 50, 2: 50, 3: 100}
    write_run(tmp_path / "r", {0: [1.0, 2.0, 4.0], 5: [2.0, 2.0, 2.0]},
              episodes=lambda s, u: eps[u])
    c = curves.load_metric(tmp_path / "r", smooth_episodes=100)
    assert c.seeds == [0, 5]
    np.testing.assert_array_equal(c.steps, [1000, 2000, 3000])
    np.testing.assert_allclose(c.values, [[1.0, 1.5, 4.0], [2.0, 2.0, 2.0]])
    raw = curves.load_metric(tmp_path / "r", smooth_episodes=None)
    np.testing.assert_allclose(raw.values, [[1.0, 2.0, 4.0], [2.0, 2.0, 2.0]])
    # Non-episode metrics are never smoothed.
    adv = curves.load_metric(tmp_path / "r", "advice_prob", smooth_episodes=100)
    np.testing.assert_allclose(adv.values[0], [0.7, 0.6, 0.5])


def test_load_metric_nulls_and_ragged_seeds(tmp_path):
    make_compare(tmp_path)
    c = curves.load_metric(tmp_path / "art", smooth_episodes=None)
    assert c.seeds == [3, 7, 11]
    assert c.values.shape == (3, 18)  # the updates all seeds have
    np.testing.assert_array_equal(c.steps, STEP * np.arange(1, 19))
    assert np.isnan(c.values[:, :2]).all() and np.isfinite(c.values[:, 2:]).all()
    np.testing.assert_allclose(c.values[1, 2:], 0.12 * np.arange(3, 19))
    # Smoothing keeps NaN before the first episode and is defined after it.
    s = curves.load_metric(tmp_path / "art")
    assert np.isnan(s.values[:, :2]).all() and np.isfinite(s.values[:, 2:]).all()


def test_reader_errors_name_the_path(tmp_path):
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "nope"))):
        curves.load_metric(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "empty" / "metrics.jsonl"))):
        curves.load_metric(tmp_path / "empty")
    write_run(tmp_path / "r", {0: [1.0, 2.0]}, advice=False)
    with pytest.raises(ValueError, match="advice_prob"):
        curves.load_metric(tmp_path / "r", "advice_prob")


def test_partial_last_line_ignored_bad_middle_line_fails(tmp_path):
    run = write_run(tmp_path / "r", {0: [1.0, 2.0]}, shuffle=False)
    path = run / "metrics.jsonl"
    path.write_text(path.read_text() + '{"seed": 0, "upda')
    assert curves.load_metric(run, smooth_episodes=None).values.shape == (1, 2)
    path.write_text("not json\n" + path.read_text())
    with pytest.raises(ValueError, match=re.escape(f"{path}:1")):
        curves.load_metric(run)


# ------------------------------------------------------------------------ bootstrap


def test_bootstrap_ci():
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    lo, hi = curves.bootstrap_ci(x)
    assert lo < x.mean() < hi
    assert (lo, hi) == curves.bootstrap_ci(x)  # seeded
    assert curves.bootstrap_ci([2.0, 2.0, 2.0]) == (2.0, 2.0)
    assert curves.bootstrap_ci([0.1, 0.1, 0.1])[0] == curves.bootstrap_ci([0.1, 0.1, 0.1])[1]
    assert curves.bootstrap_ci([7.5]) == (7.5, 7.5)
    assert curves.bootstrap_ci([1.0, np.nan, 3.0]) == curves.bootstrap_ci([1.0, 3.0])
    assert all(math.isnan(v) for v in curves.bootstrap_ci([np.nan]))
    rng = np.random.default_rng(1)
    wide = np.subtract(*curves.bootstrap_ci(rng.normal(size=5))[::-1])
    narrow = np.subtract(*curves.bootstrap_ci(rng.normal(size=500))[::-1])
    assert narrow < wide


def test_band_matches_columnwise_bootstrap():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(4, 6))
    v[1, 0] = np.nan
    c = curves.Curves(steps=np.arange(6.0), values=v, seeds=[0, 1, 2, 3])
    mean, lo, hi = curves.band(c)
    np.testing.assert_allclose(mean, np.nanmean(v, 0))
    assert (lo <= mean).all() and (mean <= hi).all()
    for u in range(1, 6):  # columns without NaN: the same interval as bootstrap_ci
        assert (lo[u], hi[u]) == pytest.approx(curves.bootstrap_ci(v[:, u]))
    same = curves.Curves(steps=np.arange(3.0), values=np.tile([0.1, 0.2, np.nan], (3, 1)),
                         seeds=[0, 1, 2])
    mean, lo, hi = curves.band(same)
    np.testing.assert_array_equal(lo[:2], hi[:2])
    np.testing.assert_array_equal(lo[:2], mean[:2])
    assert np.isnan([mean[2], lo[2], hi[2]]).all()


# ------------------------------------------------------------------------ summaries


def test_auc_of_linear_curve_ignores_undefined_steps():
    steps = STEP * np.arange(1, 12.0)
    values = np.array(linear(0.01, 11, nulls=2), dtype=float)
    # Defined from update 3 (0.03) to 11 (0.11): a line, so its average is the midpoint.
    assert curves.auc(steps, values) == pytest.approx(0.07)
    assert curves.auc(steps, np.full(11, np.nan)) != curves.auc(steps, np.full(11, np.nan))
    assert curves.auc(steps, np.r_[np.full(10, np.nan), 0.5]) == 0.5
    # A gap in the middle is bridged linearly.
    assert curves.auc([0, 1, 2], [0.0, np.nan, 2.0]) == pytest.approx(1.0)


def test_summarise_auc_final_threshold(tmp_path):
    # Seed 0: u/10 reaches 0.9 * 0.95 = 0.855 at update 9; seed 1: u/5 at update 5;
    # seed 2: u/100 never does.
    write_run(tmp_path / "r", {0: [u / 10 for u in range(1, 21)],
                               1: [u / 5 for u in range(1, 21)],
                               2: [u / 100 for u in range(1, 21)]})
    c = curves.load_metric(tmp_path / "r", smooth_episodes=None)
    s = curves.summarise(c, reference=0.95)
    assert s["n_seeds"] == 3 and s["n_updates"] == 20 and s["seeds"] == [0, 1, 2]
    # AUC of u*k over steps 1000..20000 is k * 10.5.
    np.testing.assert_allclose(s["auc"]["per_seed"], [1.05, 2.1, 0.105])
    assert s["auc"]["mean"] == pytest.approx((1.05 + 2.1 + 0.105) / 3)
    assert s["auc"]["lo"] <= s["auc"]["mean"] <= s["auc"]["hi"]
    # Final: the last 10% = updates 19 and 20.
    np.testing.assert_allclose(s["final"]["per_seed"], [1.95, 3.9, 0.195])
    st = s["steps_to_threshold"]
    assert st["threshold"] == pytest.approx(0.855)
    assert st["per_seed"][:2] == [9000.0, 5000.0] and math.isnan(st["per_seed"][2])
    assert st["reached"] == 2
    assert st["mean"] == 7000.0
    assert 5000.0 <= st["lo"] <= st["mean"] <= st["hi"] <= 9000.0
    assert "steps_to_threshold" not in curves.summarise(c, reference=None)


def test_threshold_within_ten_percent_of_either_sign():
    assert curves.threshold(2.0) == pytest.approx(1.8)
    assert curves.threshold(-100.0) == pytest.approx(-110.0)


# --------------------------------------------------------------------------- tables


def _table_rows(md):
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    assert all(len(c) == len(cells[0]) for c in cells)
    assert set("".join(cells[1])) <= set("-:")  # the separator row
    return cells[0], {c[0]: dict(zip(cells[0], c, strict=True)) for c in cells[2:]}


def test_results_table_and_files(tmp_path):
    make_compare(tmp_path)
    methods = ["art", "non_adaptive", "no_advice"]
    md = curves.results_table(tmp_path, methods, reference=1.4, reference_label="ideal teacher")
    assert "95% percentile bootstrap" in md and "ideal teacher" in md and "n = 3 seeds" in md
    header, rows = _table_rows(md)
    assert header == ["method", "AUC", "final return", "steps to 90% of ideal teacher",
                      "seeds reached", "seeds"]
    assert list(rows) == methods
    assert rows["art"]["seeds"] == "3"
    assert rows["no_advice"]["seeds reached"] == "0/3"
    assert rows["no_advice"]["steps to 90% of ideal teacher"] == "n/a"

    path = curves.write_results(tmp_path, methods, 1.4, "ideal teacher",
                                extra_markdown="Notes: synthetic.")
    assert path == tmp_path / "results.md"
    text = path.read_text()
    assert text.rstrip().endswith("Notes: synthetic.")
    assert _table_rows(text) == (header, rows)
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["reference"] == {"label": "ideal teacher", "value": 1.4,
                                 "threshold": pytest.approx(1.26)}
    assert data["ci"]["level"] == 0.95 and data["ci"]["n_boot"] == 2000
    # The expectations worked out from make_compare's curves, not read off the code: 10
    # episodes an update, so a 100-episode window is the last 10 updates with episodes;
    # the updates every seed has (art's seed 11 stopped at 18); AUC the trapezoid over
    # the defined points over their range; final the mean of the last ceil(10%) updates.
    slopes = {"art": ((0.10, 0.12, 0.11), 2, 18), "non_adaptive": ((0.05, 0.06, 0.04), 1, 20),
              "no_advice": ((0.01, 0.02, 0.015), 0, 20)}
    for m in methods:
        got = data["methods"][m]
        seed_slopes, nulls, n = slopes[m]
        per_seed = {"auc": [], "final": []}
        for slope in seed_slopes:
            u = np.arange(1, n + 1)
            smooth = np.array([np.nan if k <= nulls else
                               np.mean(slope * np.arange(max(nulls + 1, k - 9), k + 1))
                               for k in u])
            ok = np.isfinite(smooth)
            x, y = STEP * u[ok], smooth[ok]
            per_seed["auc"].append(np.sum((y[1:] + y[:-1]) / 2 * np.diff(x)) / (x[-1] - x[0]))
            per_seed["final"].append(smooth[-2:].mean())  # ceil(0.1 x 18 or 20) = 2
        for key in ("auc", "final"):
            assert got[key]["mean"] == pytest.approx(np.mean(per_seed[key]), rel=1e-9)
            # a percentile bootstrap CI of the mean lies within the seeds' own values
            assert (min(per_seed[key]) - 1e-12 <= got[key]["lo"] <= got[key]["mean"]
                    <= got[key]["hi"] <= max(per_seed[key]) + 1e-12)
            assert got[key]["lo"] < got[key]["hi"]
            assert rows[m][{"auc": "AUC", "final": "final return"}[key]] == (
                f"{got[key]['mean']:.3f} [{got[key]['lo']:.3f}, {got[key]['hi']:.3f}]")
        st = got["steps_to_threshold"]
        assert rows[m]["seeds reached"] == f"{st['reached']}/3"
    assert data["methods"]["no_advice"]["steps_to_threshold"]["mean"] is None  # NaN -> null
    assert data["methods"]["art"]["steps_to_threshold"]["reached"] == 3


def test_results_without_reference(tmp_path):
    make_compare(tmp_path)
    md = curves.results_table(tmp_path, ["art", "no_advice"], reference=None)
    header, rows = _table_rows(md)
    assert header == ["method", "AUC", "final return", "seeds"]
    curves.write_results(tmp_path, ["art"], None)
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["reference"] is None and "steps_to_threshold" not in data["methods"]["art"]
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "ideal"))):
        curves.results_table(tmp_path, ["art", "ideal"], reference=None)


def test_from_step_drops_the_biased_start():
    c = curves.Curves(steps=np.array([100, 200, 300, 400]),
                      values=np.array([[0.9, 0.1, 0.2, 0.3], [0.8, 0.2, 0.3, 0.4]]), seeds=[0, 1])
    cut = curves.from_step(c, 250)
    np.testing.assert_array_equal(cut.steps, [300, 400])
    s = curves.summarise(cut, reference=0.4)
    assert math.isnan(s["steps_to_threshold"]["per_seed"][0])  # seed 0 never reaches 0.4 - 0.04
    assert s["steps_to_threshold"]["per_seed"][1] == 400  # not 100: the biased start is gone
