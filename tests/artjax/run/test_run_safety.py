"""Run directories survive anything: moved runs resume, damaged metric files and corrupt
checkpoints are named (never silently truncated), a run killed before its first checkpoint
restarts, and SIGTERM / SIGINT stop cleanly. Every refusal leaves the directory as it was."""

import json
import os
import shutil
import signal

import pytest

from artjax import cli
from artjax import config as C
from artjax.paper import compare
from artjax.run import launch, runner, teachers
from artjax.run.checkpoints import Checkpoints
from tests.artjax.helpers import crash_after, tiny_config

pytestmark = pytest.mark.timeout(300)


def _files(run_dir):
    """Every file of a run directory and its bytes: what a refusal must leave unchanged."""
    return {str(p.relative_to(run_dir)): p.read_bytes()
            for p in sorted(run_dir.rglob("*")) if p.is_file()}


def _rows(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def stopped(tmp_path_factory):
    """A tiny run stopped by a crash after chunk 2 of 4 (checkpoints 1 and 2, 8 rows)."""
    out = tmp_path_factory.mktemp("stopped") / "run"
    mp = pytest.MonkeyPatch()
    crash_after(mp, 2, RuntimeError("killed"))
    try:
        with pytest.raises(RuntimeError, match="killed"):
            launch.train(tiny_config(out), log=lambda *a: None)
    finally:
        mp.undo()
    return out


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished") / "run"
    launch.train(tiny_config(out), progress=False, log=lambda *a: None)
    return out


def _copy(run_dir, where):
    shutil.copytree(run_dir, where)
    return where


def test_a_moved_run_resumes_where_it_is_from_any_folder(stopped, finished, tmp_path,
                                                        monkeypatch, capsys):
    moved = _copy(stopped, tmp_path / "elsewhere" / "moved")
    config_before = (moved / "config.json").read_bytes()
    original = _files(stopped)  # the folder config.json's `out` names
    monkeypatch.chdir(tmp_path)  # not where the run was started
    assert cli.main(["train", "--resume", str(moved)]) == 0
    said = capsys.readouterr()
    assert f"resuming {moved} at update 4" in said.out
    assert "compiling a chunk of 2 update(s)" in said.err  # nothing looks hung
    assert _files(stopped) == original
    assert (moved / "config.json").read_bytes() == config_before
    assert _rows(moved) == _rows(finished)
    assert Checkpoints(moved).latest().name == "chunk_000004"


def test_a_teacher_reference_resolves_after_the_project_moved(tmp_path, monkeypatch):
    project = tmp_path / "project"
    (project / "teachers" / "navigation-source-abc").mkdir(parents=True)
    (project / "teachers" / "navigation-source-abc" / "config.json").write_text("{}")
    (project / "runs" / "art").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ARTJAX_TEACHERS", str(tmp_path / "no-store"))
    ref = "teachers/navigation-source-abc"  # as recorded, relative to the old folder
    found = teachers.locate(ref, project / "runs" / "art")
    assert found == str(project.absolute() / ref)
    monkeypatch.setenv("ARTJAX_TEACHERS", str(project / "teachers"))  # the store moved
    assert teachers.locate("/old/place/navigation-source-abc", tmp_path) == \
        str(project / "teachers" / "navigation-source-abc")
    with pytest.raises(runner.RunError, match=r"teacher 'teachers/gone' \(named in .*"
                       r"config.json\) is not there .*set ARTJAX_TEACHERS"):
        teachers.locate("teachers/gone", project / "runs" / "art")
    assert teachers.locate("authors:bidirection_tl", None) == "authors:bidirection_tl"


def test_compare_reuses_a_moved_compare_directory(tmp_path):
    cfg = tiny_config(tmp_path / "old" / "cmp" / "no_advice")
    moved = tmp_path / "new" / "cmp" / "no_advice"
    moved.mkdir(parents=True)
    C.save(cfg, moved / "config.json")  # `out` names the old place
    compare._check_same_config(C.validate(C.RunConfig(**{
        **{f: getattr(cfg, f) for f in cfg.__dataclass_fields__}, "out": str(moved)})), moved)
    with pytest.raises(runner.RunError, match=r"different config \(fields seeds\)"):
        compare._check_same_config(tiny_config(moved, seeds=3), moved)


def test_resume_refuses_flags_that_change_the_run(stopped, tmp_path):
    run = _copy(stopped, tmp_path / "run")
    before = _files(run)
    with pytest.raises(SystemExit, match=r"these flags would change it: --total-steps \(1024 "
                       r"-> 2048\), --ppo.lr \(0.001 -> 0.5\)\. Drop them"):
        cli.main(["train", "--resume", str(run), "--ppo.lr", "0.5", "--total-steps", "2048"])
    with pytest.raises(SystemExit, match="--config: a resumed run keeps its own"):
        cli.main(["train", "--resume", str(run), "--config", str(run / "config.json")])
    assert _files(run) == before
    # the same values, and when checkpoints are written, may be given
    args = cli.build_parser().parse_args(["train", "--resume", str(run), "--ppo.lr", "1e-3",
                                          "--checkpoint-every", "3", "--out", str(run)])
    cfg = cli._resume_config(args)
    assert cfg.checkpoint_every == 3 and cfg.ppo.lr == 1e-3 and cfg.out == str(run)


def test_a_cut_last_line_is_repaired_and_said(stopped, finished, tmp_path):
    run = _copy(stopped, tmp_path / "run")
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"seed": 0, "update": 5, "env_st')  # the crash cut this row short
    said = []
    launch.train(tiny_config(run), resume=True, progress=False, log=said.append)
    assert any("a last line cut short" in s and "writes again" in s for s in said), said
    assert _rows(run) == _rows(finished)


def test_damaged_metric_rows_the_checkpoint_covers_are_refused(stopped, tmp_path):
    for damage, match in (
            (lambda lines: lines[:2] + ["#garbage"] + lines[3:], "line 3 is not a metric row"),
            (lambda lines: lines[1:], r"lacks rows the checkpoint covers \(update\(s\) 1")):
        run = _copy(stopped, tmp_path / f"run{len(match)}")
        lines = (run / "metrics.jsonl").read_text().splitlines()
        (run / "metrics.jsonl").write_text("\n".join(damage(lines)) + "\n")
        before = _files(run)
        with pytest.raises(runner.RunError, match=match + ".*nothing was changed"):
            launch.train(tiny_config(run), resume=True, progress=False, log=lambda *a: None)
        assert _files(run) == before


def test_a_corrupt_checkpoint_is_named_and_the_older_one_resumes(finished, tmp_path):
    run = _copy(finished, tmp_path / "run")
    newest = run / "checkpoints" / "chunk_000004"
    victim = max((f for f in newest.rglob("*") if f.is_file()), key=lambda f: f.stat().st_size)
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: orbax alone would restore garbage
    victim.write_bytes(bytes(data))
    before = _files(run)
    with pytest.raises(runner.RunError, match=r"chunk_000004 is corrupt: .* does not match its "
                       r"checksum; delete .* older complete checkpoint chunk_000003"):
        launch.open_run(run)
    assert _files(run) == before
    shutil.rmtree(newest)  # as advised
    said = []
    launch.train(tiny_config(run), resume=True, progress=False, log=said.append)
    assert any("resuming" in s and "update 6" in s for s in said), said
    assert _rows(run) == _rows(finished)


def test_a_save_cut_short_falls_back_to_the_previous_checkpoint(finished, tmp_path):
    run = _copy(finished, tmp_path / "run")
    ckpts = Checkpoints(run)
    ckpts.manifest_path(run / "checkpoints" / "chunk_000004").unlink()  # killed mid-save
    assert ckpts.latest().name == "chunk_000003"
    assert (run / "checkpoints" / "LATEST").read_text() == "chunk_000004"  # stale: unused


def test_a_run_killed_before_its_first_checkpoint_restarts(finished, tmp_path, monkeypatch):
    run = tmp_path / "run"
    cfg = tiny_config(run, checkpoint_min_interval_s=3600.0)  # the first save: the last chunk
    crash_after(monkeypatch, 1, RuntimeError("killed"))
    with pytest.raises(RuntimeError, match="killed"):
        launch.train(cfg, log=lambda *a: None)
    monkeypatch.undo()
    assert not Checkpoints(run).chunks() and len(_rows(run)) == 4
    before = _files(run)
    with pytest.raises(runner.RunError, match="stopped before its first checkpoint, and "
                       "--resume starts it afresh"):
        launch.train(cfg, progress=False)
    assert _files(run) == before
    said = []
    launch.train(cfg, resume=True, progress=False, log=said.append)
    assert any("no checkpoint yet" in s and "afresh" in s for s in said), said
    assert _rows(run) == _rows(finished)


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_at_the_chunk_end_with_a_checkpoint(tmp_path, monkeypatch, signum, code,
                                                           sigint_raises):
    real = runner.Progress.show
    monkeypatch.setattr(runner.Progress, "show", lambda self, *a, **k: (
        real(self, *a, **k), os.kill(os.getpid(), signum)))
    run = tmp_path / "run"
    (tmp_path / "cfg.json").write_text(json.dumps(C.to_dict(tiny_config(
        run, checkpoint_every=10)), indent=1))
    assert cli.main(["train", "--config", str(tmp_path / "cfg.json")]) == code
    assert Checkpoints(run).latest().name == "chunk_000001"
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # put back


def test_a_second_signal_stops_at_once_keeping_the_checkpoint(tmp_path, monkeypatch,
                                                              sigint_raises):
    real = runner.Progress.show

    def twice(self, *a, **k):
        real(self, *a, **k)
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(runner.Progress, "show", twice)
    said = []
    with pytest.raises(runner.Stopped) as e:
        launch.train(tiny_config(tmp_path / "run"), log=said.append)
    assert e.value.at_once and e.value.exit_code == 143
    assert any("stopped at once" in s for s in said), said
    assert Checkpoints(tmp_path / "run").latest().name == "chunk_000001"
    launch.open_run(tmp_path / "run")  # the checkpoint is whole


def test_a_second_signal_during_a_save_waits_for_it(tmp_path, monkeypatch, sigint_raises):
    real = Checkpoints.save

    def interrupted_save(self, state, chunk, host=None):
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)  # during the save: deferred until it is written
        return real(self, state, chunk, host)

    monkeypatch.setattr(Checkpoints, "save", interrupted_save)
    said = []
    with pytest.raises(runner.Stopped) as e:
        launch.train(tiny_config(tmp_path / "run"), progress=False, log=said.append)
    assert e.value.at_once and e.value.exit_code == 130
    assert any("as soon as the checkpoint being written is complete" in s for s in said), said
    ckpts = Checkpoints(tmp_path / "run")
    assert ckpts.latest().name == "chunk_000001" and not ckpts.verify(ckpts.latest())
