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


def _diag(before, after, spurious=(0.0, 0.0, 0.0), m=0.0, e=0.0, kl=0.1):
    return [{"teacher_target_return_before": _stat(*before),
             "teacher_target_return_after": _stat(*after),
             "spurious_reward": _stat(*spurious), "spurious_reward_m": _stat(m, m, m),
             "spurious_reward_e": _stat(e, e, e), "teacher_kl_from_start": _stat(kl, kl, kl)}]


def test_each_failing_adaptation_names_the_ingredient_it_hinges_on():
    from artjax.paper import diagnosis

    farms = _diag((0.98, 0.97, 0.99), (0.4, 0.36, 0.48), (10.9, 9.1, 12.7), m=21.0, e=-10.1)
    assert "reward model, whose M pays" in diagnosis.hinge("ART", farms, True, False)
    e_farms = _diag((0.9, 0.8, 1.0), (0.3, 0.2, 0.4), (2.0, 1.0, 3.0), m=-0.5, e=2.5)
    assert "whose E pays" in diagnosis.hinge("ART", e_farms, True, False)
    misses = _diag((0.9, 0.8, 1.0), (0.3, 0.2, 0.4), (0.0, -0.1, 0.1))
    assert "false negatives" in diagnosis.hinge("ART", misses, True, False)
    blind = _diag((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.47, 0.2, 0.8), kl=1.24)
    assert "the source teacher, which never reaches" in diagnosis.hinge("ART", blind, False,
                                                                        False)
    drifts = _diag((0.5, 0.4, 0.6), (0.45, 0.3, 0.6), kl=2.0)
    assert "hinges on the adaptation" in diagnosis.hinge("ART", drifts, False, False)
    late = _diag((0.1, 0.05, 0.15), (0.6, 0.3, 0.8))
    assert "hinges on the schedule" in diagnosis.hinge("ART", late, False, False)
    one_farms = _diag((0.11, 0.08, 0.17), (0.63, 0.34, 0.80), (1.1, 0.0, 3.0))
    one_farms[0]["teacher_target_return_before"]["per_seed"] = [0.23, 0.10, 0.08, 0.07, 0.10]
    one_farms[0]["teacher_target_return_after"]["per_seed"] = [0.06, 0.75, 0.84, 0.76, 0.76]
    said = diagnosis.hinge("ART", one_farms, False, False, _stat(0.73, 0.63, 0.79),
                           _stat(0.63, 0.62, 0.65))
    assert "1 of 5 seeds' teachers end below" in said and "ahead, within the CIs" in said
    assert diagnosis.hinge("ART", late, False, True) is None  # both claims hold
    assert diagnosis.hinge("ART", [], True, False) is None  # nothing ran


def _write_table(out, env, methods, diagnostics=None, name="fig3.json"):
    import json

    (out / env).mkdir(parents=True, exist_ok=True)
    table = {"methods": {m: {"auc": a, "final": f} for m, (a, f) in methods.items()},
             "adaptation_diagnostics": diagnostics or {}}
    (out / env / name).write_text(json.dumps(table))


def test_the_report_states_the_hinges_and_the_claim_after_advice_stops(tmp_path):
    import json

    from artjax.paper import report

    farms = _diag((0.98, 0.97, 0.99), (0.4, 0.36, 0.48), (10.9, 9.1, 12.7), m=21.0, e=-10.1)
    holds = _diag((0.98, 0.97, 0.99), (0.94, 0.86, 1.0))
    _write_table(tmp_path, "usar", {
        "art": (_stat(0.79, 0.78, 0.80), None), "non_adaptive": (_stat(0.94, 0.93, 0.94), None),
        "art_authors": (_stat(0.95, 0.94, 0.96), None),
        "non_adaptive_authors": (_stat(0.90, 0.89, 0.91), None)},
        {"art": farms, "art_authors": holds})
    why = report.hinges(tmp_path)
    assert len(why) == 1 and why[0].startswith("usar: ART's teacher goes 0.980")
    assert "reward model" in why[0]
    # navigation: the claim needs steps after the cut-off
    nav = {"non_adaptive": (_stat(0.5, 0.4, 0.6), _stat(0.85, 0.80, 0.88)),
           "no_advice": (_stat(0.89, 0.88, 0.90), _stat(0.90, 0.89, 0.91))}
    _write_table(tmp_path, "navigation", nav, name="fig11.json")
    (tmp_path / "navigation" / "non_adaptive").mkdir()
    config = tmp_path / "navigation" / "non_adaptive" / "config.json"
    config.write_text(json.dumps({"advice": {"cutoff": 300_000}, "total_steps": 300_000}))
    claim = report._after_advice_claim(tmp_path)
    assert claim[2] == report.NA and "whole run" in claim[1]
    config.write_text(json.dumps({"advice": {"cutoff": 300_000}, "total_steps": 450_000}))
    assert report._after_advice_claim(tmp_path)[2] == report.FAILS  # 0.88 < 0.89
    nav["non_adaptive"] = (_stat(0.5, 0.4, 0.6), _stat(0.90, 0.88, 0.92))
    _write_table(tmp_path, "navigation", nav, name="fig11.json")
    assert report._after_advice_claim(tmp_path)[2] == report.HOLDS


def test_reproduce_runs_the_authors_variant_where_they_shipped_teachers(tmp_path):
    from artjax.paper import reproduce, scales

    by_env = {c.env: c.methods for part in ("fig3", "fig11")
              for c in reproduce.COMPARE_PARTS[part] if c.figure in ("fig3", "fig11")}
    for env in ("usar", "pacman", "navigation"):
        assert by_env[env][-2:] == ("art_authors", "non_adaptive_authors"), env
    assert "art_authors" not in by_env["skiing"]
    # as the cpu scale runs them: USAR's variant left out (its cost), navigation's kept
    usar3 = next(c for c in reproduce.COMPARE_PARTS["fig3"] if c.env == "usar")
    assert "art_authors" not in reproduce.methods_at(usar3, scales.CPU)
    assert "art_authors" in reproduce.methods_at(usar3, scales.PAPER)
    nav = reproduce.COMPARE_PARTS["fig11"][0]
    assert reproduce.methods_at(nav, scales.CPU)[-1] == "non_adaptive_authors"
    # the scale's cost cuts apply to the variants only, on top of the variant's overrides
    cuts = scales.CPU.budget("navigation").variant_overrides
    assert cuts == {"adapt.iterations": 100, "seeds": 3}
    base = scales.base_config(scales.CPU, "navigation", tmp_path)
    assert base.total_steps > base.advice.cutoff  # the students go on after advice stops
    variant = compare.method_config(base, "art_authors", tmp_path, cuts)
    assert variant.adapt.iterations == 100 and variant.reward_model.recipe == "authors"
    assert variant.seeds == 3 and base.seeds == 5
    assert compare.method_config(base, "art", tmp_path, cuts).adapt.iterations == 500
