"""benchmarks/xla_options.py: options parsed and checked before any update is compiled,
the rounds' order and summary, and one short run end to end on the compact network."""

import json
import math

import pytest

from benchmarks import xla_options


def test_options_parse_to_xla_values():
    assert xla_options.parse_option("xla_cpu_prefer_vector_width=512") == {
        "xla_cpu_prefer_vector_width": 512}
    assert xla_options.parse_option(
        "a=true,b=False,c=LIBRARY_FUSION_TYPE_DOT") == {"a": True, "b": False,
                                                      "c": "LIBRARY_FUSION_TYPE_DOT"}
    for bad in ("xla_cpu_prefer_vector_width", "=1", "a=1,b="):
        with pytest.raises(ValueError, match="NAME=VALUE"):
            xla_options.parse_option(bad)


def test_an_option_xla_does_not_take_is_refused_before_any_update(capsys):
    with pytest.raises(SystemExit, match="xla_cpu_no_such_option=1: XLA refused it"):
        xla_options.main(["--option", "xla_cpu_no_such_option=1"])
    with pytest.raises(SystemExit):
        xla_options.main([])
    assert "at least one --option" in capsys.readouterr().err


def test_rounds_rotate_and_ratios_are_against_the_defaults():
    names = ["defaults", "a", "b"]
    assert [xla_options.rotated(names, r) for r in range(4)] == [
        names, ["a", "b", "defaults"], ["b", "defaults", "a"], names]
    s = xla_options.summarize({"defaults": [2.0, 4.0, 3.0], "a": [1.0, 4.0, 6.0]})
    assert s["a"]["speedup_per_round"] == pytest.approx([2.0, 1.0, 0.5])
    assert s["a"]["speedup"] == pytest.approx(1.0) and s["a"]["median_s"] == pytest.approx(4.0)
    assert s["defaults"]["speedup"] == pytest.approx(1.0)


@pytest.mark.slow
def test_a_short_run_times_every_variant_from_the_same_state(tmp_path):
    """The compact network, one round: both variants timed, the scheduler option (which
    only reorders independent work) leaves the state as the defaults' to the bit."""
    out = tmp_path / "x.json"
    xla_options.main(["--network", "objects", "--rounds", "1", "--json", str(out), "--option",
                      "xla_cpu_enable_concurrency_optimized_scheduler=true"])
    result = json.loads(out.read_text())
    variants = result["variants"]
    assert list(variants) == ["defaults", "xla_cpu_enable_concurrency_optimized_scheduler=true"]
    option = variants["xla_cpu_enable_concurrency_optimized_scheduler=true"]
    assert option["options"] == {"xla_cpu_enable_concurrency_optimized_scheduler": True}
    # one timing per round (its value is not asserted: the machine is shared)
    assert len(option["update_s"]) == 1 and math.isfinite(option["update_s"][0])
    assert variants["defaults"]["largest_difference"] == 0.0
    assert option["largest_difference"] == 0.0
