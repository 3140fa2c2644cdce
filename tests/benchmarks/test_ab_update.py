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


def test_persistent_rounds_alternate_the_first_side_and_take_a_sides_slowest_process():
    calls = []
    times = {"before": [[2.0, 3.0], [4.0, 1.0]], "after": [[1.0, 1.5], [2.0, 2.0]]}

    def step(side):
        calls.append(side)
        return times[side][sum(c == side for c in calls) - 1]

    rounds = ab_update.persistent_rounds(step, 2, pause_s=0.0)
    assert calls == ["before", "after", "after", "before"]
    assert [r["order"] for r in rounds] == [["before", "after"], ["after", "before"]]
    s = ab_update.summarize(rounds)
    assert [p["speedup"] for p in s["rounds"]] == pytest.approx([3.0 / 1.5, 4.0 / 2.0])


def test_persistent_mode_refuses_a_checkout_without_lockstep_workers(tmp_path):
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "ppo_throughput.py").write_text("X = 1\n")
    with pytest.raises(SystemExit, match="no lockstep workers"):
        ab_update.checkout_module(str(tmp_path), "before")
