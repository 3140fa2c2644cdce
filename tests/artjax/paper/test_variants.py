"""ART's named variants: the authors' ingredients as config overrides of a comparison."""

from dataclasses import replace

import pytest

from artjax import authors_files, presets
from artjax import config as C
from artjax.paper import compare, variants


def test_the_ingredients_add_up_to_the_authors_variant():
    usar = {i: variants.overrides("usar", i) for i in variants.INGREDIENTS}
    assert "reward_model.rounding" not in usar["loss"]
    assert usar["recipe"]["reward_model.rounding"] == "round"
    assert set(usar["loss"]) < set(usar["recipe"]) < set(usar["shipped_m"])
    assert usar["shipped_m"]["reward_model.pretrained"] == "usar_wgt10-15"
    assert usar["teacher"] == {"teacher": "authors:14room_ignore_rubble",
                               "ideal_teacher": "authors:14room_remove_rubble"}
    assert usar["authors"] == {**usar["shipped_m"], **usar["teacher"]}
    assert not variants.has("navigation", "shipped_m") and variants.has("pacman", "shipped_m")
    assert "reward_model.nonnegative" not in variants.overrides("pacman", "loss")
    assert variants.overrides("usar", "art") == {}
    with pytest.raises(ValueError, match="no authors' variant for skiing"):
        variants.overrides("skiing", "authors")


def test_a_variant_trains_under_its_own_name_as_its_method(tmp_path):
    if "bidirection_tl" not in authors_files.names(authors_files.TEACHERS):
        pytest.skip(f"the authors' teachers are not in {authors_files.default_dir()}")
    base = replace(presets.preset("navigation"), out=str(tmp_path))
    cfg = compare.method_config(base, "art_authors", tmp_path)
    assert cfg.method == "art" and cfg.out == str(tmp_path / "art_authors")
    assert cfg.teacher == "authors:bidirection_tl" and cfg.reward_model.recipe == "authors"
    assert cfg.adapt.time_limit == 90 and cfg.reward_model.binarize
    non = compare.method_config(base, "non_adaptive_authors", tmp_path)
    assert non.method == "non_adaptive" and non.teacher == "authors:bidirection_tl"
    assert non.reward_model == base.reward_model
    assert "art_authors" in compare.known_methods()
    with pytest.raises(C.ConfigError, match="art_authors does not exist for skiing"):
        compare.method_config(replace(base, env="skiing"), "art_authors", tmp_path)


def _stat(mean, lo, hi):
    return {"mean": mean, "lo": lo, "hi": hi, "per_seed": [mean]}


def test_the_report_judges_each_adapting_line_by_its_teacher_and_student():
    from artjax.paper import report

    diag = [{"teacher_target_return_before": _stat(0.9, 0.85, 0.95),
             "teacher_target_return_after": _stat(0.3, 0.2, 0.4)}]
    ok = [{"teacher_target_return_before": _stat(0.2, 0.1, 0.3),
           "teacher_target_return_after": _stat(0.5, 0.25, 0.7)}]
    table = {"methods": {m: {"auc": a} for m, a in (
        ("art", _stat(0.3, 0.2, 0.4)), ("non_adaptive", _stat(0.5, 0.45, 0.55)),
        ("art_authors", _stat(0.8, 0.7, 0.9)), ("non_adaptive_authors", _stat(0.6, 0.5, 0.65)))},
        "adaptation_diagnostics": {"art": diag, "art_authors": ok}}
    rows = {r[0]: r[2] for r in report._adaptation_claims("usar", table)}
    assert rows["usar: ART's adapted teacher no worse on the true target reward"] == report.FAILS
    assert rows["usar: ART's student beats the non-adaptive teacher's"] == report.FAILS
    variant = "usar: the authors' variant of ART"
    assert rows[f"{variant}'s adapted teacher no worse on the true target reward"] == \
        report.HOLDS
    assert rows[f"{variant}'s student beats the non-adaptive teacher's"] == report.HOLDS
    assert report._adaptation_claims("usar", None) == []
