"""`results/REPORT.md`: every figure and table `artjax reproduce` made, an aggregate over
environments, Fig. 8, and "Against the paper": each reference of SPEC.md next to ours,
marked holds / does not hold / not comparable / not run yet, with the evidence.

Everything here reads the files the parts wrote (`OUT/ENV/*.json`, `OUT/table_d.json`,
`OUT/authors_teachers.json`); nothing trains, so the report can be rewritten at any time.
Verdicts follow fixed rules stated next to each claim, decided on the 95% bootstrap CIs of
the compare tables (a difference "holds" only when the CIs do not overlap).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from artjax.paper import aggregate, diagnosis, plots
from artjax.paper.diagnosis import fmt_stat

ENVS = ("usar", "pacman", "skiing", "navigation")
# (env, figure stem, what it shows); the table of the same stem is OUT/ENV/STEM.md
FIGURES = (
    ("navigation", "fig11", "Fig. 11 (left): navigation, the four methods"),
    ("navigation", "fig11_baselines", "Fig. 11 (right): navigation, the transfer baselines"),
    ("usar", "fig3", "Fig. 3/4: USAR, the four methods"),
    ("pacman", "fig3", "Fig. 3/4: Pacman, the four methods"),
    ("skiing", "fig3", "Fig. 3/4: Skiing, the four methods"),
    ("usar", "fig5", "Fig. 5: USAR, ART vs the transfer baselines"),
    ("pacman", "fig5", "Fig. 5: Pacman, ART vs the transfer baselines"),
    ("skiing", "fig5", "Fig. 5: Skiing, ART vs the transfer baselines"),
    ("usar", "fig12", "Fig. 12: USAR, the joint-data reward model"),
    ("pacman", "fig12", "Fig. 12: Pacman, the joint-data reward model"),
    ("navigation", "fig12", "Fig. 12: navigation, the joint-data reward model"),
    ("skiing", "fig12", "Fig. 12: Skiing, the joint-data reward model"),
    ("usar10", "fig6", "Fig. 6/7: USAR with 10 rubble, students at four rubble rewards"),
)
# The figure drawn beside each (advice probability; Fig. 7's evaluation beside Fig. 6).
COMPANIONS = {"fig3": "fig4", "fig11": "fig11_advice", "fig5": "fig5_advice",
              "fig12": "fig12_advice", "fig11_baselines": "fig11_baselines_advice",
              "fig6": "fig7"}
HOLDS, FAILS, NA, NOT_RUN = "holds", "does not hold", "not comparable", "not run yet"


def _load(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _four_methods(out: Path, env: str):
    """The env's four-method table (navigation's is Fig. 11 left, the others' Fig. 3)."""
    return _load(out / env / ("fig11.json" if env == "navigation" else "fig3.json"))


def _auc(table: dict, method: str):
    s = table.get("methods", {}).get(method)
    return None if s is None else s["auc"]


def _below(a, b) -> bool:
    """a's CI entirely below b's."""
    return a is not None and b is not None and a["hi"] < b["lo"]


def _overlap(a, b) -> bool:
    return a is not None and b is not None and not (a["hi"] < b["lo"] or b["hi"] < a["lo"])


# --- claims ----------------------------------------------------------------------------------
ADAPTING = (("art", "ART", "non_adaptive"), ("art_authors", "the authors' variant of ART",
                                            "non_adaptive_authors"))


def _adaptation_claims(env: str, table: dict | None) -> list[tuple[str, str, str, str]]:
    """Per adapting line of the env's four-method table (ART, and the authors' variant
    where it ran): whether its teacher ends no worse than it started on the true target
    reward, and whether its student beats the non-adaptive one (with the same teacher)."""
    rows = []
    if table is None:
        return rows
    diags = table.get("adaptation_diagnostics", {})
    for method, label, non_method in ADAPTING:
        if method not in table.get("methods", {}):
            continue
        d = diags.get(method) or []
        before = d[0]["teacher_target_return_before"] if d else None
        after = d[-1]["teacher_target_return_after"] if d else None
        rows.append((f"{env}: {label}'s adapted teacher no worse on the true target reward",
                     f"before {fmt_stat(before)}, after {fmt_stat(after)}",
                     NOT_RUN if not d else (FAILS if _below(after, before) else HOLDS),
                     "holds unless the CI after the last adaptation is entirely below the "
                     "one before the first"))
        non = _auc(table, non_method) if non_method in table.get("methods", {}) else \
            _auc(table, "non_adaptive")
        art = _auc(table, method)
        rows.append((f"{env}: {label}'s student beats the non-adaptive teacher's",
                     f"AUC {fmt_stat(art)}, non-adaptive {fmt_stat(non)}",
                     HOLDS if _below(non, art) else FAILS,
                     "holds if the non-adaptive AUC CI is entirely below"))
    return rows

def hinges(out: Path) -> list[str]:
    """One sentence per adapting line that fails a claim of `_adaptation_claims`, naming
    the ingredient it hinges on (`diagnosis.hinge`)."""
    sentences = []
    for env in ENVS:
        table = _four_methods(out, env)
        if table is None:
            continue
        diags = table.get("adaptation_diagnostics", {})
        for method, label, non_method in ADAPTING:
            d = diags.get(method) or []
            if method not in table.get("methods", {}) or not d:
                continue
            worse = _below(d[-1]["teacher_target_return_after"],
                           d[0]["teacher_target_return_before"])
            non = _auc(table, non_method if non_method in table["methods"] else "non_adaptive")
            art = _auc(table, method)
            s = diagnosis.hinge(label, d, worse, _below(non, art), art, non)
            if s:
                sentences.append(f"{env}: {s}")
    return sentences


def _after_advice_claim(out: Path) -> tuple[str, str, str, str] | None:
    """Navigation (appendix C): once the non-adaptive teacher stops advising, its student
    recovers to no advice's level."""
    table = _four_methods(out, "navigation")
    cfg = _load(out / "navigation" / "non_adaptive" / "config.json")
    if table is None or cfg is None:
        return None
    claim = ("navigation: after advice stops, the non-adaptive teacher's student recovers "
             "to no advice's level (Fig. 11)")
    rule = "holds unless non-adaptive's final-return CI lies entirely below no advice's"
    cutoff, total = cfg["advice"]["cutoff"], cfg["total_steps"]
    if cutoff >= total:
        return (claim, f"advice lasts the whole run ({total:,} steps)", NA, rule)
    non, none = (table["methods"].get(m, {}).get("final") for m in ("non_adaptive",
                                                                    "no_advice"))
    return (claim, f"final return non-adaptive {fmt_stat(non)}, no advice {fmt_stat(none)} "
            f"(advice stops at {cutoff:,} of {total:,} steps)",
            NOT_RUN if non is None or none is None else (FAILS if _below(non, none) else HOLDS),
            rule)


def claims(out: Path) -> list[tuple[str, str, str, str]]:
    """`(claim, ours, verdict, rule)` rows."""
    rows = []
    fig3 = {e: _four_methods(out, e) for e in ENVS}
    fig5 = {e: _load(out / e / ("fig11_baselines.json" if e == "navigation" else "fig5.json"))
            for e in ENVS}
    fig12 = {e: _load(out / e / "fig12.json") for e in ENVS}

    for env in ENVS:
        t = fig3[env]
        if t is None:
            rows.append((f"{env}: ART near the ideal teacher's student", "-", NOT_RUN, ""))
            continue
        art, ideal, non, none = (_auc(t, m) for m in ("art", "ideal", "non_adaptive",
                                                       "no_advice"))
        verdict = HOLDS if (_overlap(art, ideal) or not _below(art, ideal)) else FAILS
        rows.append((f"{env}: ART near the ideal teacher's student (Fig. 3)",
                     f"AUC ART {fmt_stat(art)}, ideal {fmt_stat(ideal)}", verdict,
                     "holds if ART's AUC CI is not entirely below ideal's"))
        verdict = HOLDS if _below(none, art) else FAILS
        rows.append((f"{env}: ART better than no advice", f"AUC ART {fmt_stat(art)}, no "
                     f"advice {fmt_stat(none)}", verdict,
                     "holds if no advice's AUC CI is entirely below ART's"))
        if env in ("navigation", "pacman"):
            verdict = HOLDS if _below(non, none) else FAILS
            rows.append((f"{env}: the non-adaptive teacher harms the student",
                         f"AUC non-adaptive {fmt_stat(non)}, no advice {fmt_stat(none)}",
                         verdict, "holds if non-adaptive's AUC CI is entirely below no "
                         "advice's"))
    after_advice = _after_advice_claim(out)
    if after_advice:
        rows.append(after_advice)
    for env in ENVS:
        rows += _adaptation_claims(env, fig3[env])
    for env in ENVS:
        t = fig5[env]
        if t is None:
            rows.append((f"{env}: ART best of the transfer baselines (Fig. 5)", "-", NOT_RUN,
                         ""))
            continue
        aucs = {m: s["auc"] for m, s in t["methods"].items()}
        best = max(aucs, key=lambda m: aucs[m]["mean"])
        beaten = [m for m in aucs if m != "art" and _below(aucs["art"], aucs[m])]
        verdict = HOLDS if not beaten else FAILS
        ours = ", ".join(f"{m} {aucs[m]['mean']:.3f}" for m in
                         sorted(aucs, key=lambda m: -aucs[m]["mean"]))
        rows.append((f"{env}: ART best of the transfer baselines (Fig. 5)",
                     f"AUC ranking: {ours} (best: {best})", verdict,
                     "holds if no baseline's AUC CI lies entirely above ART's"
                     + (f"; above it: {', '.join(beaten)}" if beaten else "")))
    for env in ENVS:
        t = fig12[env]
        if t is None:
            rows.append((f"{env}: joint-data model only slightly better than non-adaptive, "
                         "worse than ART (Fig. 12)", "-", NOT_RUN, ""))
            continue
        art, joint, non = (_auc(t, m) for m in ("art", "art_joint", "non_adaptive"))
        ok = joint is not None and not _below(art, joint) and not _below(joint, non)
        rows.append((f"{env}: joint-data model between non-adaptive and ART (Fig. 12)",
                     f"AUC non-adaptive {fmt_stat(non)}, art_joint {fmt_stat(joint)}, "
                     f"ART {fmt_stat(art)}", HOLDS if ok else FAILS,
                     "holds if art_joint's CI is not entirely above ART's nor entirely "
                     "below non-adaptive's"))
    rows += _rubble_claims(out)
    rows += _teacher_claims(out)
    gain = fig8_points(out)
    if len(gain) >= 3:
        d = np.array([g[1] for g in gain])
        y = np.array([g[2] for g in gain])
        rho = _spearman(d, y)
        rows.append(("ART's gain over its teacher grows with D_norm (Fig. 8)",
                     ", ".join(f"{e}: D_norm {dn:.2g}, gain {g:.2f}" for e, dn, g in gain)
                     + f"; Spearman {rho:.2f}", HOLDS if rho > 0 else FAILS,
                     "holds if the rank correlation over envs is positive"))
    else:
        rows.append(("ART's gain over its teacher grows with D_norm (Fig. 8)",
                     f"{len(gain)} env(s) with both numbers", NOT_RUN,
                     "needs Fig. 3 and table_d for at least 3 envs"))
    return rows


def _rubble_claims(out: Path) -> list:
    """Section 5.3 (Fig. 6, 7): USAR with 10 rubble, students at four rubble rewards."""
    t = _load(out / "usar10" / "fig6.json")
    name = "USAR 10 rubble"
    if t is None:
        return [(f"{name}: ART speeds up the students at rubble 0.5 and 0.25 (Fig. 6)", "-",
                 NOT_RUN, "")]
    per = t["per_task"]
    moderate = [k for k in ("rubble_0.5", "rubble_0.25") if k in per]
    rows = []
    for other, what in (("no_advice", "no advice"), ("non_adaptive", "the non-adaptive teacher")):
        ok = all(_below(per[k][other]["auc"], per[k]["art"]["auc"]) for k in moderate)
        ours = "; ".join(f"{k.split('_')[1]}: ART {fmt_stat(per[k]['art']['auc'])}, {other} "
                         f"{fmt_stat(per[k][other]['auc'])}" for k in moderate)
        rows.append((f"{name}: ART's students learn faster than with {what} at rubble 0.5 "
                     "and 0.25 (Fig. 6)", f"AUC {ours}", HOLDS if ok else FAILS,
                     f"holds if {other}'s AUC CI is entirely below ART's at both"))
    if all("victim_found" in per[k]["art"] for k in per):
        beaten = [k for k in per for m in ("no_advice", "non_adaptive")
                  if _below(per[k]["art"]["victim_found"], per[k][m]["victim_found"])]
        at_half = "rubble_0.5" in per and all(
            _below(per["rubble_0.5"][m]["victim_found"], per["rubble_0.5"]["art"]["victim_found"])
            for m in ("no_advice", "non_adaptive"))
        ours = "; ".join(
            f"{k.split('_')[1]}: " + ", ".join(f"{m} {per[k][m]['victim_found']['mean']:.1f}%"
                                               for m in ("art", "non_adaptive", "no_advice"))
            for k in per)
        rows.append((f"{name}: ART's students find the victim more often than the others' "
                     "(Fig. 7 right)", ours, HOLDS if at_half and not beaten else FAILS,
                     "holds if at rubble 0.5 both others' CIs lie entirely below ART's and at "
                     "no reward does one lie entirely above it"
                     + (f"; above it at {', '.join(sorted(set(beaten)))}" if beaten else "")))
        removed = [per[k]["no_advice"]["rubble_removed"]["mean"] for k in t["tasks"]]
        ok = all(a >= b for a, b in zip(removed, removed[1:], strict=False))
        rows.append((f"{name}: less rubble removed as its reward falls (Fig. 7 left)",
                     "no advice: " + ", ".join(f"{k.split('_')[1]} {v:.1f}%"
                                               for k, v in zip(t["tasks"], removed, strict=True)),
                     HOLDS if ok else FAILS,
                     "holds if the students without advice remove no more rubble at each "
                     "lower reward (means)"))
    return rows


def _spearman(x, y) -> float:
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    if np.std(rx) == 0 or np.std(ry) == 0:
        return 0.0
    return float(np.corrcoef(rx, ry)[0, 1])


def _teacher_claims(out: Path) -> list:
    """The authors' shipped teachers in our envs against SPEC.md's measured references."""
    rows = _load(out / "authors_teachers.json")
    if rows is None:
        return [("The authors' teachers behave in our envs as in theirs", "-", NOT_RUN, "")]
    refs = {  # (env, policy, task) -> (low, high) of SPEC.md's measured/paper return
        ("usar", "14room_ignore_rubble", "target"): (0.95, 0.97),
        ("usar", "14room_remove_rubble", "target"): (1.04, 1.04),
        ("usar", "random", "target"): (0.17, 0.17),
        ("navigation", "bidirection_tl", "source"): (0.89, 0.89),
        ("navigation", "bidirection_tl", "target"): (0.14, 0.14),
        ("navigation", "bidirection_br", "target"): (0.86, 0.86),
        ("pacman", "pacman_avoider", "target"): (1712 - 26, 1712 + 26),
        ("pacman", "pacman_chaser", "target"): (754 - 20, 754 + 20),
    }
    out_rows = []
    for r in rows:
        key = (r["env"], r["policy"], r["task"])
        if key not in refs:
            continue
        lo, hi = refs[key]
        ours, se = r["episode_return"], r.get("episode_return_se", 0.0)
        tol = max(0.05 * max(abs(lo), abs(hi)), 2 * se)
        verdict = HOLDS if lo - tol <= ours <= hi + tol else FAILS
        out_rows.append((f"{r['env']}: the authors' {r['policy']} on {r['task']} "
                         f"(SPEC.md: {r['reference']})", f"{ours:.3f} ± {se:.3f}", verdict,
                         "holds within 5% of the reference or 2 standard errors"))
    return out_rows


def fig8_points(out: Path) -> list[tuple[str, float, float]]:
    """(env, D_norm, gain) where gain = (ART student's final return - its source teacher's
    return on the target task) / |ideal teacher's return|: the improvement over the teacher
    in units of the task's best return, comparable across envs."""
    table = {r["env"]: r for r in (_load(out / "table_d.json") or [])}
    points = []
    for env in ENVS:
        t = _four_methods(out, env)
        if t is None or env not in table or "teachers" not in t or "art" not in t["methods"]:
            continue
        ideal, source = t["teachers"]["ideal"], t["teachers"]["source"]
        final = t["methods"]["art"]["final"]["mean"]
        if not ideal:
            continue
        points.append((env, table[env]["D_norm"], (final - source) / abs(ideal)))
    return points


def plot_fig8(out: Path) -> Path | None:
    points = fig8_points(out)
    if not points:
        return None

    fig, ax = plots.axes("ART's improvement over its teacher vs reward difference",
                          "(ART final - teacher) / |ideal|")
    for env, d, g in points:
        ax.scatter([d], [g], s=40)
        ax.annotate(env, (d, g), textcoords="offset points", xytext=(5, 5))
    ax.set_xlabel("D_norm")
    ax.set_xscale("log")
    return plots.save(fig, out / "fig8.png")


def _table_body(path: Path) -> str:
    """A part's markdown table without its '# Results' title."""
    if not path.exists():
        return ""
    lines = path.read_text().splitlines()
    return "\n".join(line for line in lines if line.strip() != "# Results").strip()


def write(out: Path, scale: str = "cpu", timings: dict | None = None) -> Path:
    out = Path(out)
    fig8 = plot_fig8(out)
    parts = [f"# artjax reproduce --scale {scale}: report", "",
             "Every figure and table of the run in this directory, regenerated from its files "
             "(`artjax plot DIR` redraws a figure alone). Means over 5 seeds with 95% "
             "percentile bootstrap CIs unless stated; the aggregate uses interquartile means "
             "with stratified bootstrap CIs.", ""]
    if timings:
        parts += ["Wall time per part, summed over the `artjax reproduce` invocations that "
                  "wrote this directory (a rerun skips finished runs in seconds):", "",
                  "| part | wall time (s) | invocations |", "|---|---|---|"]
        for p, t in timings.items():
            seconds, count = (t["seconds"], t["invocations"]) if isinstance(t, dict) else (t, 1)
            parts.append(f"| {p} | {seconds:.0f} | {count} |")
        parts.append("")
    parts += ["## Against the paper", "",
              "| claim / reference | ours | verdict | rule |", "|---|---|---|---|"]
    parts += [f"| {c} | {o} | {v} | {r} |" for c, o, v, r in claims(out)]
    why = hinges(out)
    if why:
        parts += ["", "What each failing adaptation claim hinges on, read from the adapting "
                  "teacher's diagnostics (`artjax/paper/diagnosis.py`; "
                  "`benchmarks/art_ablation.py` separates the authors' ingredients one by "
                  "one):", ""] + [f"- {s}" for s in why]
    parts += ["", "## Aggregate over environments", "",
              "Each method's area under the return curve, normalised per env (no advice = 0, "
              "the ideal teacher's return = 1), pooled over envs and seeds: interquartile mean "
              "with a 95% stratified bootstrap CI (seeds resampled within each env).", ""]
    for label, stems in (("the four methods (Fig. 3 / 11 left)", ("fig3", "fig11")),
                         ("the transfer baselines (Fig. 5 / 11 right)",
                          ("fig5", "fig11_baselines"))):
        per_env = {}
        for env in ENVS:
            for stem in stems:
                t = _load(out / env / f"{stem}.json")
                if t is not None:
                    per_env[env] = t
        if label.startswith("the transfer"):  # no_advice lives in the four-method table
            for env, t in list(per_env.items()):
                four = _four_methods(out, env)
                if four and "no_advice" in four["methods"]:
                    t = {**t, "methods": {**t["methods"],
                                          "no_advice": four["methods"]["no_advice"]}}
                    per_env[env] = t
        parts += [f"### {label}", "", aggregate.aggregate_table(per_env), ""]
    if fig8 is not None:
        parts += ["## Fig. 8: improvement over the teacher vs D_norm", "",
                  f"![fig8]({fig8.name})", "",
                  "| env | D_norm | (ART final - teacher on target) / abs(ideal) |",
                  "|---|---|---|"]
        parts += [f"| {e} | {d:.3g} | {g:.3f} |" for e, d, g in fig8_points(out)] + [""]
    parts += ["## Reward difference (D, D_norm, EPIC)", "",
              _table_body(out / "table_d.md").replace(
                  "# Reward difference: D, D_norm (paper section 5.4) and EPIC", "").strip(),
              "", "## The authors' teachers in our environments", "",
              _table_body(out / "authors_teachers.md").replace(
                  "# The authors' shipped teachers in artjax's environments", "").strip(), ""]
    for env, stem, what in FIGURES:
        if not (out / env / f"{stem}.png").exists():
            continue
        parts += [f"## {what}", "", f"![{stem}]({env}/{stem}.png)"]
        adv = COMPANIONS.get(stem)
        if adv and (out / env / f"{adv}.png").exists():
            parts += ["", f"![{adv}]({env}/{adv}.png)"]
        parts += ["", _table_body(out / env / f"{stem}.md"), ""]
    path = out / "REPORT.md"
    path.write_text("\n".join(parts) + "\n")
    return path
