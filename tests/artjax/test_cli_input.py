"""Config layering (preset < the fields `--config FILE` holds < flags), malformed values as
one-line errors naming the field before anything compiles, and `--help`."""

import json
from dataclasses import replace

import pytest

from artjax import cli, presets
from artjax import config as C
from tests.artjax.helpers import tiny_config

pytestmark = pytest.mark.timeout(120)


def _config(argv):
    return cli._train_config(cli.build_parser().parse_args(["train", *argv]))


def test_a_partial_config_file_sets_only_its_fields(tmp_path):
    (tmp_path / "partial.json").write_text(json.dumps({"env": "usar", "seeds": 2,
                                                       "ppo": {"lr": 5e-4}}))
    cfg = _config(["--config", str(tmp_path / "partial.json"), "--seed", "7"])
    usar = presets.preset("usar")
    assert cfg == C.validate(replace(usar, seeds=2, seed=7, ppo=replace(usar.ppo, lr=5e-4)))
    (tmp_path / "bad.json").write_text(json.dumps({"ppo": {"lrr": 1}}))
    with pytest.raises(C.ConfigError, match="ppo.lrr: unknown field"):
        _config(["--config", str(tmp_path / "bad.json")])
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(C.ConfigError, match="expected a mapping of fields"):
        _config(["--config", str(tmp_path / "list.json")])


@pytest.mark.parametrize("argv, match", [
    (["--seeds", "2.5"], "seeds: expected a whole number, got '2.5'"),
    (["--seeds", "inf"], "seeds: expected a whole number, got 'inf'"),
    (["--total-steps", "nan"], "total_steps: expected a whole number, got 'nan'"),
    (["--ppo.lr", "nan"], "ppo.lr: expected a finite number, got 'nan'"),
    (["--advice.iftp", "inf"], "advice.iftp: expected a finite number, got 'inf'"),
    (["--checkpoint-min-interval-s=-inf"], "checkpoint_min_interval_s: expected a finite"),
    (["--ppo.network.hidden", "64"], "ppo.network.hidden: expected a list such as [64, 64], "
                                     "got 64"),
    (["--ppo.lr-schedule", "[[0, 1e-3], [5]]"], "ppo.lr_schedule: expected a list such as "
                                                "[[0, 0.001], [100000, 0.0001]]"),
    (["--ppo.lr-schedule", "[[0, 1e-3"], "ppo.lr_schedule: not a well-formed list"),
    (["--ppo.lr-schedule", "[[0.5, 1e-3]]"], "ppo.lr_schedule: expected a list such as"),
    (["--ppo.network", "x"], "--ppo.network"),
])
def test_malformed_values_are_one_line_errors_naming_the_field(argv, match, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["train", *argv])
    message = str(e.value) if e.value.code != 2 else capsys.readouterr().err
    assert match in message
    assert "Traceback" not in message and (e.value.code == 2 or "\n" not in message)


def test_a_json_file_with_nan_is_refused(tmp_path):
    (tmp_path / "c.json").write_text('{"ppo": {"gamma": NaN}}')
    with pytest.raises(SystemExit, match="ppo.gamma: expected a finite number"):
        cli.main(["train", "--config", str(tmp_path / "c.json")])


def test_the_rounding_of_total_steps_is_said():
    cfg = tiny_config(total_steps=1000)  # 128-step updates, 2 per chunk
    note = cli._rounding_note(cfg)
    assert "total_steps 1,000 trains 1,024 steps per seed" in note
    assert "give a multiple of 256" in note
    assert cli._rounding_note(tiny_config(total_steps=1024)) == ""


def test_help_gives_every_flag_a_meaning_and_the_envs_preset(capsys):
    with pytest.raises(SystemExit):
        cli.main(["train", "--env", "usar", "--help"])
    text = capsys.readouterr().out
    parser = cli.build_parser(presets.preset("usar"))
    train = parser._subparsers._group_actions[0].choices["train"]
    for action in train._actions:
        if action.dest.startswith("cfg:"):
            assert action.help and not action.help.startswith("see ") and \
                not action.help.startswith("(default"), action.dest
    usar = presets.preset("usar")
    assert f"(default {usar.ppo.lr})" in " ".join(text.split())
    assert f"(default {usar.total_steps})" in " ".join(text.split())
    assert "Adam's learning rate" in text
