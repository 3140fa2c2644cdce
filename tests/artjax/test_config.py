"""Config: presets, validation that names the field, JSON round trip, dotted overrides."""

from dataclasses import replace

import pytest

from artjax import config as C
from artjax import presets


def test_presets_validate_and_match_spec():
    for env in ("navigation", "usar", "usar10"):
        C.validate(presets.preset(env))
    usar = presets.preset("usar").ppo
    assert usar.batch_size == 8192 and usar.minibatch_size == 256 and usar.num_epochs == 4
    assert usar.lr == 2e-3 and usar.gae_lambda == 0.8 and usar.kl_coeff == 0.5
    assert usar.vf_clip == 10.0 and usar.gamma == 0.99 and usar.entropy_coef == 0.01
    nav = presets.preset("navigation").ppo
    assert nav.batch_size == 512 and nav.minibatch_size == 256 and nav.num_epochs == 3
    assert presets.preset("usar10").ppo.lr_schedule == ((0, 2e-3), (3_000_000, 1e-4))


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(env="usr"), "env: unknown env 'usr'; known envs: usar"),
        (dict(task="nope"), "task: unknown task 'nope' for env 'navigation'; known tasks"),
        (dict(method="dagger"), "method: unknown method 'dagger'; known: no_advice, random"),
        (dict(total_steps=0), "total_steps: must be positive"),
        (dict(total_steps=100), "total_steps: 100 is less than one batch"),
        (dict(seeds=-1), "seeds: must be positive"),
        (dict(member_loop="pmap"), "member_loop: use one of auto, vmap, map"),
    ],
)
def test_bad_run_fields_are_named(change, match):
    with pytest.raises(C.ConfigError, match=match):
        C.validate(replace(presets.preset("navigation"), **change))


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(minibatch_size=300), "ppo.minibatch_size: 300 does not divide the batch"),
        (dict(microbatch_size=100), "ppo.microbatch_size: 100 must be 0 .automatic. or a "
                                    "positive divisor of minibatch_size 256"),
        (dict(microbatch_size=-64), "ppo.microbatch_size: -64 must be 0"),
        (dict(num_envs=0), "ppo.num_envs: must be positive"),
        (dict(lr=-1.0), "ppo.lr: must be positive"),
        (dict(lr_schedule=((5, 1e-3), (0, 1e-4))), "ppo.lr_schedule: give"),
        (dict(network=C.NetworkConfig(kind="transformer")), "ppo.network.kind: unknown"),
        (dict(network=C.NetworkConfig(conv_algorithm="fft")),
         "ppo.network.conv_algorithm: unknown algorithm 'fft'; known: auto, im2col, winograd"),
    ],
)
def test_bad_ppo_fields_are_named(change, match):
    cfg = presets.preset("navigation")
    with pytest.raises(C.ConfigError, match=match):
        C.validate(replace(cfg, ppo=replace(cfg.ppo, **change)))


def test_json_round_trip(tmp_path):
    cfg = presets.preset("usar10")
    C.save(cfg, tmp_path / "saved.json")
    assert C.load(tmp_path / "saved.json") == cfg
    # a run's own config.json: `out` is the folder holding it, wherever it has moved
    C.save(cfg, tmp_path / "config.json")
    assert C.load(tmp_path / "config.json") == replace(cfg, out=str(tmp_path))


def test_load_errors(tmp_path):
    with pytest.raises(C.ConfigError, match="does not exist"):
        C.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(C.ConfigError, match="not valid JSON"):
        C.load(tmp_path / "bad.json")
    (tmp_path / "extra.json").write_text('{"ppo": {"lrr": 1}}')
    with pytest.raises(C.ConfigError, match="ppo.lrr: unknown field"):
        C.load(tmp_path / "extra.json")


def test_overrides_parse_strings():
    cfg = C.override(presets.preset("navigation"), {
        "ppo.lr": "3e-4", "seeds": "5", "ppo.network.hidden": "[128, 32]",
        "ppo.normalize_advantages": "false",
    })
    assert cfg.ppo.lr == 3e-4 and cfg.seeds == 5 and cfg.ppo.network.hidden == (128, 32)
    assert cfg.ppo.normalize_advantages is False
    with pytest.raises(C.ConfigError, match="seeds: expected a whole number"):
        C.override(cfg, {"seeds": "many"})
    with pytest.raises(C.ConfigError, match="ppo.nope: unknown field"):
        C.override(cfg, {"ppo.nope": 1})


@pytest.mark.parametrize(
    "section, change, match",
    [
        ("reward_model", dict(rounding="floor"), "reward_model.rounding"),
        ("reward_model", dict(holdout=1.0), "reward_model.holdout"),
        ("reward_model", dict(teacher_steps=0), "reward_model.teacher_steps"),
        ("reward_model", dict(network="cnn"), "reward_model.network"),
        ("adapt", dict(iterations=0), "adapt.iterations"),
        ("adapt", dict(start=-5), "adapt.start"),
        ("adapt", dict(teacher_ppo=C.PPOConfig(num_envs=3, rollout_length=5, minibatch_size=4)),
         "adapt.teacher_ppo.minibatch_size: 4 does not divide"),
    ],
)
def test_bad_teaching_fields_are_named(section, change, match):
    base = presets.preset("navigation")
    cfg = replace(base, method="art", **{section: replace(getattr(base, section), **change)})
    with pytest.raises(C.ConfigError, match=match):
        C.validate(cfg)


def test_teaching_checks():
    base = replace(presets.preset("usar"), method="art")
    with pytest.raises(C.ConfigError, match="reward_model.buffer_size: 100 is smaller"):
        C.validate(replace(base, reward_model=replace(base.reward_model, buffer_size=100)))
    with pytest.raises(C.ConfigError, match="teacher_task: unknown task 'x'"):
        C.validate(replace(base, teacher_task="x"))
    assert C.from_dict(C.to_dict(C.validate(base))) == base  # the new sections round-trip


def test_every_preset_validates_and_pacman_follows_spec():
    for env in presets.PRESET_ENVS:
        C.validate(replace(presets.preset(env), method="art"))
    p = presets.preset("pacman")
    assert (p.ppo.batch_size, p.ppo.minibatch_size, p.ppo.num_epochs, p.ppo.gae_lambda) == (
        1000, 100, 10, 0.7)
    assert p.adapt.teacher_ppo.batch_size == 5000 and p.advice.cutoff == 40_000


def test_the_authors_recipe_sets_its_fields_and_flags_refine_it():
    from artjax import cli

    usar = presets.with_recipe(presets.preset("usar"), "authors")
    rm = usar.reward_model
    assert (rm.recipe, rm.binarize, rm.rounding, rm.error_target, rm.refit_m) == (
        "authors", True, "round", "m_minus_r", True)
    assert (rm.m_loss.wrong, rm.m_loss.over, rm.e_loss.positive) == (10.0, 15.0, 10.0)
    assert (rm.epochs, rm.e_epochs, usar.adapt.time_limit) == (1000, 100, 250)
    assert presets.with_recipe(presets.preset("navigation"), "authors").adapt.time_limit == 90
    pac = presets.with_recipe(presets.preset("pacman"), "authors").reward_model
    assert pac.nonnegative and not pac.binarize and pac.rounding == "none"
    assert presets.with_recipe(presets.preset("usar"), "") == presets.preset("usar")
    with pytest.raises(C.ConfigError, match="no 'authors' recipe for skiing"):
        presets.with_recipe(presets.preset("skiing"), "authors")
    with pytest.raises(C.ConfigError, match="unknown recipe 'mine'"):
        presets.with_recipe(presets.preset("usar"), "mine")
    args = cli.build_parser().parse_args(
        ["train", "--env", "usar", "--reward-model.recipe", "authors",
         "--reward-model.e-loss.over", "3", "--adapt.time-limit", "300"])
    cfg = cli._train_config(args)
    assert cfg.reward_model.binarize and cfg.reward_model.e_loss.over == 3.0
    assert cfg.reward_model.e_loss.wrong == 10.0 and cfg.adapt.time_limit == 300
