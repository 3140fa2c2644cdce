"""benchmarks/seed_layouts.py: the summary, the refusals, and one real round."""

import json
import math
import subprocess
import sys

import pytest

from benchmarks import seed_layouts as sl


@pytest.mark.timeout(60)
def test_summary_reads_each_round_against_the_base():
    rounds = [{"pinned": 42.0, "devices": 35.0, "shared": 30.0},
              {"pinned": 45.0, "devices": 36.0, "shared": 45.0},
              {"pinned": 40.0, "devices": 40.0, "shared": 32.0}]
    s = sl.summarize(rounds)
    assert s["pinned"] == {"update_s": 42.0, "pinned_over_this": 1.0, "range": [1.0, 1.0]}
    assert s["devices"]["update_s"] == 36.0
    assert s["devices"]["pinned_over_this"] == pytest.approx(1.2)  # of 1.2, 1.25, 1.0
    assert s["devices"]["range"] == pytest.approx([1.0, 1.25])
    assert s["shared"]["pinned_over_this"] == pytest.approx(1.25)  # of 1.4, 1.0, 1.25


@pytest.mark.timeout(60)
def test_bad_layouts_are_refused_before_anything_starts(capsys):
    for bad in ("pinned,turbo", "devices,devices"):
        with pytest.raises(SystemExit):
            sl.main(["--layouts", bad])
        assert "--layouts: distinct names of pinned, devices, shared" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_one_round_of_the_shared_layouts_runs(tmp_path):
    # in a fresh process: the workers are forked, which a process holding JAX's threads
    # (this test worker's) must not do
    out = tmp_path / "out.json"
    subprocess.run([sys.executable, sl.__file__, "--network", "objects", "--seeds", "2",
                    "--rounds", "1", "--layouts", "shared,devices", "--json", str(out)],
                   check=True, timeout=280, capture_output=True)
    res = json.loads(out.read_text())
    assert set(res["summary"]) == {"shared", "devices"}
    # one timing per layout in the round (how long is not asserted: the machine is shared)
    assert set(res["rounds"][0]) == {"shared", "devices"}
    assert all(math.isfinite(t) for t in res["rounds"][0].values())
