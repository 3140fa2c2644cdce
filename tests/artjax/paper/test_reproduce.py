"""A tiny-scale `artjax reproduce` of two parts: the files it promises, the report, and a
rerun that skips what finished."""

import json

import pytest

from artjax import cli
from artjax.paper import reproduce, scales, table_d

pytestmark = pytest.mark.timeout(900)


class Args:
    scale = "tiny"
    only = "fig12,table_d"

    def __init__(self, out):
        self.out = str(out)


@pytest.mark.slow
def test_tiny_reproduce_writes_its_parts_and_skips_them_on_a_rerun(tmp_path, monkeypatch,
                                                                   capsys):
    monkeypatch.setenv("ARTJAX_TEACHERS", str(tmp_path / "teachers"))
    monkeypatch.setitem(scales.SCALES, "tiny", scales.Scale(
        episodes=8, seeds=2, envs={e: scales.EnvBudget(8192)
                                   for e in ("navigation", "usar", "pacman")}))
    monkeypatch.setitem(reproduce.COMPARE_PARTS, "fig12", (
        reproduce.Comparison("navigation", ("non_adaptive", "no_advice"), "fig12",
                             "fig12_advice", "fig12"),))
    monkeypatch.setattr(table_d, "ENVS", ("navigation",))
    monkeypatch.setattr(table_d, "measure", _small(table_d.measure))
    out = tmp_path / "results"
    assert cli.cmd_reproduce(Args(out)) == 0
    first = capsys.readouterr()
    once = json.loads((out / "reproduce_times.json").read_text())["fig12"]
    assert once["invocations"] == 1
    assert "2 runs planned, 2 to train" in first.out
    assert "fig12 navigation/non_adaptive, 0/2 runs done, job ETA" in first.err
    for name in ("navigation/fig12.png", "navigation/fig12_advice.png", "navigation/fig12.md",
                 "navigation/fig12.json", "table_d.md", "table_d.json", "REPORT.md"):
        assert (out / name).exists(), name
    report = (out / "REPORT.md").read_text()
    assert "## Against the paper" in report and "![fig12](navigation/fig12.png)" in report
    assert "not run yet" in report  # the parts not asked for say so
    capsys.readouterr()
    assert cli.cmd_reproduce(Args(out)) == 0
    log = capsys.readouterr().out
    assert log.count("finished earlier") == 2
    times = json.loads((out / "reproduce_times.json").read_text())
    # the second invocation's seconds added to the first's, not put in their place
    assert times["fig12"]["invocations"] == 2 and times["fig12"]["seconds"] >= once["seconds"]
    assert "| fig12 |" in (out / "REPORT.md").read_text()  # the sum over both invocations


def _small(measure):
    def small(name, runs=None, **kwargs):
        return measure(name, runs=runs, num_envs=8, steps=16)
    return small


def test_part_timings_add_up_over_invocations(tmp_path):
    path = tmp_path / "reproduce_times.json"
    assert reproduce.add_timings(path, {"fig12": 2.5, "table_d": 1.0}) == {
        "fig12": {"seconds": 2.5, "invocations": 1}, "table_d": {"seconds": 1.0, "invocations": 1}}
    got = reproduce.add_timings(path, {"fig12": 0.25})
    assert got == {"fig12": {"seconds": 2.75, "invocations": 2},
                   "table_d": {"seconds": 1.0, "invocations": 1}}
    assert json.loads(path.read_text()) == got
    path.write_text("not json")  # a damaged file starts the sums again
    assert reproduce.add_timings(path, {"fig12": 1.0}) == {
        "fig12": {"seconds": 1.0, "invocations": 1}}
