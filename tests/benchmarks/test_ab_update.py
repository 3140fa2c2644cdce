"""benchmarks/ab_update.py: the rounds' summary and its refusals (the timed processes
themselves run in the benchmark, not here)."""

import pytest

from benchmarks import ab_update


def test_summary_is_per_round_medians_and_their_median():
    rounds = [{"before": {"update_s": [2.0, 9.0, 2.2]}, "after": {"update_s": [1.0, 1.1, 5.0]},
               "cores": {"before": 0, "after": 1}},
              {"before": {"update_s": [3.0, 3.0, 3.0]}, "after": {"update_s": [2.0, 2.0, 2.0]},
               "cores": {"before": 1, "after": 0}},
              {"before": {"update_s": [1.0, 1.0, 1.0]}, "after": {"update_s": [1.0, 1.0, 1.0]},
               "cores": {"before": 0, "after": 1}}]
    s = ab_update.summarize(rounds)
    assert [p["speedup"] for p in s["rounds"]] == pytest.approx([2.2 / 1.1, 1.5, 1.0])
    assert s["speedup"] == pytest.approx(1.5)
    assert s["before_s"] == pytest.approx(2.2) and s["after_s"] == pytest.approx(1.1)


def test_a_missing_or_wrong_checkout_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        ab_update.main(["--after", "."])
    assert "--before is required" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="not an artjax checkout"):
        ab_update.main(["--before", str(tmp_path), "--after", "."])
