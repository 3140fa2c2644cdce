"""The job progress line of `artjax reproduce`: runs counted once, the ETA from each env's
own measured speed."""

import pytest

from artjax import progress

pytestmark = pytest.mark.timeout(60)


def test_eta_uses_each_envs_speed_and_counts_shared_runs_once(tmp_path):
    job = progress.Job()
    job.add(tmp_path / "usar/art", "fig3 usar/art", "usar", 1_000_000, finished=False)
    job.add(tmp_path / "usar/art", "fig5 usar/art", "usar", 1_000_000, finished=False)
    job.add(tmp_path / "usar/done", "fig3 usar/done", "usar", 500_000, finished=True)
    job.add(tmp_path / "ski/art", "fig3 skiing/art", "skiing", 10_000, finished=False)
    assert len(job.runs) == 3 and job.eta() == "?"
    line = job.update(tmp_path / "usar/art", 500_000, 10_000.0)
    assert "fig3 usar/art" in line and "1/3 runs done" in line
    # Skiing not measured yet: the mean speed (10,000/s) -> 50 s + 1 s.
    assert job.eta() == "~51 s"
    job.update(tmp_path / "ski/art", 0, 100.0)
    assert job.eta() == "~2 min"  # 50 s of USAR + 100 s of Skiing
    assert job.update(tmp_path / "elsewhere", 10, 1.0) == ""  # a teacher on the way
    assert progress.format_seconds(2 * 3600) == "~2.0 h"
