"""Figures: valid PNGs from synthetic compare directories, clear errors for missing runs."""

import re

import pytest

from artjax.paper import plots
from tests.artjax.paper.test_curves import make_compare, write_run

PNG = b"\x89PNG\r\n\x1a\n"


def _is_png(path):
    data = path.read_bytes()
    return data[:8] == PNG and len(data) > 5000


def test_plot_returns_writes_png(tmp_path):
    make_compare(tmp_path / "cmp")
    out = plots.plot_returns(tmp_path / "cmp", ["art", "non_adaptive", "no_advice"],
                             tmp_path / "figs" / "returns.png", "USAR (synthetic)",
                             reference={"ideal teacher": 1.04, "source teacher": 0.6},
                             labels={"art": "ART"})
    assert out == tmp_path / "figs" / "returns.png" and _is_png(out)


def test_plot_advice_skips_methods_without_the_column(tmp_path):
    make_compare(tmp_path / "cmp")
    out = plots.plot_advice(tmp_path / "cmp", ["art", "non_adaptive", "no_advice"],
                            tmp_path / "advice.png", "advice probability (synthetic)")
    assert _is_png(out)
    only_none = plots.plot_advice(tmp_path / "cmp", ["no_advice"], tmp_path / "none.png", "x")
    assert _is_png(only_none)


def test_missing_run_names_the_path(tmp_path):
    make_compare(tmp_path)
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "ideal"))):
        plots.plot_returns(tmp_path, ["art", "ideal"], tmp_path / "r.png", "t")
    (tmp_path / "ideal").mkdir()
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "ideal" / "metrics.jsonl"))):
        plots.plot_advice(tmp_path, ["ideal"], tmp_path / "a.png", "t")
    assert not (tmp_path / "r.png").exists() and not (tmp_path / "a.png").exists()


def test_single_seed_and_colours(tmp_path):
    write_run(tmp_path / "art", {0: [None, 0.2, 0.4, 0.6]})
    assert _is_png(plots.plot_returns(tmp_path, ["art"], tmp_path / "one.png", "one seed"))
    assert plots.colour("art") == "#d62728" and plots.colour("ideal") == "#2ca02c"
    # An unknown method's colour is PALETTE[crc32(name) % 6], worked out here: the same in
    # every figure and every process (no salted hash()), and not the same for every name.
    assert plots.colour("my_method") == "#e377c2"  # crc32 % 6 = 3
    assert plots.colour("other_method") == "#8c564b"  # crc32 % 6 = 2


def test_step_labels():
    got = [plots.format_steps(x) for x in (0, 500, 200_000, 400_000, 1_000_000, 1_500_000)]
    assert got == ["0", "500", "200k", "400k", "1M", "1.5M"]
