"""The command line: bad input is rejected before anything compiles, with a clear message."""

import pytest

from artjax import cli


@pytest.mark.parametrize(
    "argv, match",
    [
        (["train", "--env", "nowhere"], "env: unknown env 'nowhere'"),
        (["train", "--env", "usar", "--task", "x"], "task: unknown task 'x' for env 'usar'"),
        (["train", "--method", "dagger"], "method: unknown method 'dagger'; known: no_advice"),
        (["train", "--ppo.minibatch-size", "300"], "ppo.minibatch_size: 300 does not divide"),
        (["train", "--total-steps", "-5"], "total_steps: must be positive"),
        (["train", "--seeds", "many"], "seeds: expected a whole number"),
        (["train", "--config", "/nonexistent.json"], "does not exist"),
        (["reproduce", "--only", "fig99"], "unknown part"),
        (["compare", "--methods", "art,dagger"], "unknown method(s) dagger"),
        (["compare", "--advice.decay", "cosine"], "advice.decay: unknown value 'cosine'"),
        (["teacher", "--env", "nowhere"], "env: no preset for 'nowhere'"),
        (["evaluate", "/nonexistent", "--episodes", "0"], "--episodes must be positive"),
    ],
)
def test_bad_input_is_a_clear_error(argv, match, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert match in str(e.value)


def test_resume_of_a_missing_run(tmp_path):
    with pytest.raises(SystemExit, match="does not exist"):
        cli.main(["train", "--resume", str(tmp_path / "nope")])


def test_existing_run_directory_is_not_overwritten(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"seed": 0}\n')
    with pytest.raises(SystemExit, match="already holds a run"):
        cli.main(["train", "--total-steps", "1024", "--out", str(tmp_path)])
    assert (tmp_path / "metrics.jsonl").read_text() == '{"seed": 0}\n'


def test_envs_lists_tasks(capsys):
    cli.main(["envs"])
    out = capsys.readouterr().out
    assert "usar10" in out and "rubble_0.0625" in out


@pytest.mark.timeout(300)
def test_plot_redraws_from_metric_files_alone(tmp_path):
    from artjax.run import launch
    from tests.artjax.helpers import tiny_config

    launch.train(tiny_config(tmp_path / "cmp" / "no_advice"), progress=False)
    launch.train(tiny_config(tmp_path / "cmp" / "random", method="random"), progress=False)
    assert cli.main(["plot", str(tmp_path / "cmp"), "--figure", "fig5"]) == 0
    assert (tmp_path / "cmp" / "fig5.png").read_bytes()[:4] == b"\x89PNG"
    assert cli.main(["plot", str(tmp_path / "cmp" / "no_advice")]) == 0
    assert (tmp_path / "cmp" / "no_advice" / "return.png").exists()
    with pytest.raises(SystemExit, match="holds no run of art"):
        cli.main(["plot", str(tmp_path / "cmp"), "--methods", "art"])
