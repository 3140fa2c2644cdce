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


def test_rounds_in_turn_keep_their_order_in_the_summary():
    rounds = [{"before": {"update_s": [2.0]}, "after": {"update_s": [1.0]},
               "order": ["before", "after"]},
              {"before": {"update_s": [3.0]}, "after": {"update_s": [2.0]},
               "order": ["after", "before"]}]
    s = ab_update.summarize(rounds)
    assert [p["order"] for p in s["rounds"]] == [["before", "after"], ["after", "before"]]
    assert "cores" not in s["rounds"][0]
    assert s["speedup"] == pytest.approx((2.0 + 1.5) / 2)


def test_a_side_on_host_devices_gets_the_flag_once(monkeypatch):
    """`--devices D`: the side's process starts with XLA's host device count D, replacing
    a count the driver's environment had and keeping its other flags; one device leaves
    the environment as it is."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_foo=1 --xla_force_host_platform_device_count=2")
    env = ab_update.side_env(5)
    assert env["XLA_FLAGS"] == "--xla_cpu_foo=1 --xla_force_host_platform_device_count=5"
    assert ab_update.side_env(1) is None


def test_bad_seed_or_device_counts_are_refused(capsys):
    with pytest.raises(SystemExit):
        ab_update.main(["--before", ".", "--after", ".", "--devices", "0"])
    assert "--devices 0: both must be at least 1" in capsys.readouterr().err
