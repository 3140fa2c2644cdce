"""The job progress line of `artjax reproduce`: runs counted once, the ETA from each env's
own measured speed."""

import pytest

from artjax.run import launch, progress

pytestmark = pytest.mark.timeout(300)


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


def test_a_run_of_uneven_total_steps_counts_as_done_at_its_end(tmp_path, capsys):
    """A run's steps are its updates rounded to whole chunks (1,100 steps at batch 128 in
    chunks of 2: 1,024), and the job plans with those, so a finished run counts as done."""
    from tests.artjax.helpers import tiny_config

    cfg = tiny_config(tmp_path / "run", total_steps=1_100)
    assert cfg.run_steps == 1_024
    job = progress.Job()
    job.add(tmp_path / "run", "test navigation/no_advice", "navigation",
            cfg.seeds * cfg.run_steps, finished=False)
    progress.start(job)
    try:
        launch.train(cfg, progress=True)
    finally:
        progress.start(None)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "1,024/1,024 steps/seed" in last and "1/1 runs done" in last, last


def test_reproduce_plans_each_run_at_the_steps_it_takes(tmp_path):
    from artjax.paper import reproduce, scales

    scale = scales.SCALES["cpu"]
    job = reproduce.plan(["fig11", "fig3"], scale, tmp_path)
    uneven = 0
    variants = 0
    for run in job.runs.values():
        env, method = run.label.split()[1].split("/")
        base = scales.base_config(scale, env, tmp_path / env)
        seeds = base.seeds
        if method.endswith("_authors"):  # the authors' variant: the scale's own seeds
            seeds = scale.budget(env).variant_overrides.get("seeds", seeds)
            variants += seeds != base.seeds
        assert run.member_steps == seeds * base.run_steps, run.label
        uneven += base.run_steps != base.total_steps
    assert uneven  # at least one run whose total steps are not whole chunks
    assert variants  # and one with fewer seeds than its comparison
