"""Which of the authors' ingredients decides whether ART's teacher adaptation helps.

Per env, one `artjax compare` directory per row with its ART run, beside one directory of
the reference lines (no advice, the ideal teacher); the `art` row and the `teacher` row
also train the non-adaptive teacher's student, which the rows with the same teacher are
compared with. Rows add the authors'
ingredients one after another (SPEC.md, "How the authors' code actually adapts the
teacher"):

- `art`: ART as the env's preset has it;
- `loss`: + the authors' targets and loss (binarised targets, the rounding-aware weights,
  E fit to M - r, M refit on D_T + D_S, their fit lengths, the teacher's time limit);
- `recipe`: + rounding (gridworlds) or ReLU'd heads (Pacman): the whole `authors` recipe;
- `shipped_m`: + the authors' shipped M in place of ours (where one exists);
- `teacher`: today's ART with the authors' shipped source teacher (and their ideal one);
- `authors`: everything together, "the authors' variant".

Writes `OUT/ENV/ablation.md` and `.json`: per row the teacher's true target return before
the first and after the last adaptation (the `adapt.eval_episodes` evaluation), its KL
from the original teacher, the spurious adapted reward an episode, and the students' AUC
and final return (95% bootstrap CIs over seeds).

    python benchmarks/art_ablation.py --env navigation --out runs/ablation
    python benchmarks/art_ablation.py --env usar --rows art,loss,recipe,shipped_m --seeds 5
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from artjax import config as C  # noqa: E402
from artjax.paper import compare, curves, scales, variants  # noqa: E402
from artjax.run import parallel  # noqa: E402

ROWS = ("art",) + variants.INGREDIENTS


def rows_for(env: str, asked: list[str]) -> list[str]:
    """The rows that exist for `env` (no `shipped_m` without a shipped M)."""
    return [r for r in asked if r == "art" or variants.has(env, r)]


# The row whose non-adaptive run a row compares with: the rows that keep our teacher share
# the `art` row's, those with the authors' teacher the `teacher` row's.
def non_adaptive_row(row: str) -> str:
    return "teacher" if row in ("teacher", "authors") else "art"


def _stat(results: dict, method: str, key: str) -> dict | None:
    s = results.get("methods", {}).get(method)
    return s.get(key) if s else None


def summarise(where: Path, env: str, rows: list[str], extra: dict | None = None) -> dict:
    """Each row's diagnostics and students, read from its compare directory; `extra`:
    the `--set` overrides per row, recorded with the row's own."""
    table = {}
    for row in rows:
        path = where / row / "results.json"
        if not path.exists():
            continue
        res = json.loads(path.read_text())
        diags = res.get("adaptation_diagnostics", {}).get("art", [])
        entry = {"overrides": {**variants.overrides(env, row), **(extra or {}).get(row, {})},
                 "teachers": res.get("teachers"), "teacher_dirs": res.get("teacher_dirs")}
        if diags:
            entry["before"] = diags[0]["teacher_target_return_before"]
            entry["after"] = diags[-1]["teacher_target_return_after"]
            for key in ("teacher_kl_from_start", "spurious_reward", "spurious_reward_m",
                        "spurious_reward_e", "teacher_adapted_return"):
                entry[key] = diags[-1][key]
            entry["adaptations"] = len(diags)
        entry["art"] = {k: _stat(res, "art", k) for k in ("auc", "final")}
        own = where / non_adaptive_row(row) / "results.json"
        non = json.loads(own.read_text()) if own.exists() else {}
        entry["non_adaptive"] = {k: _stat(non, "non_adaptive", k) for k in ("auc", "final")}
        table[row] = entry
    return table


def _versus(a: dict | None, b: dict | None, above: str, below: str) -> str:
    """`above` if a's CI lies entirely above b's, `below` if entirely below."""
    if not a or not b:
        return "n/a"
    if a["lo"] > b["hi"]:
        return above
    return below if a["hi"] < b["lo"] else "within CI"


def verdicts(entry: dict) -> tuple[str, str]:
    """(the teacher after against before, ART's student against the non-adaptive one)."""
    return (_versus(entry.get("after"), entry.get("before"), "better", "worse"),
            _versus(entry["art"]["auc"], entry["non_adaptive"]["auc"], "ART better",
                    "ART worse"))


def markdown(env: str, table: dict, reference: dict, seeds: int, steps: int) -> str:
    def c(stat):
        return curves.cell(stat) if stat else "n/a"

    lines = [f"# {env}: ART's adaptation, ingredient by ingredient", "",
             f"{seeds} seeds x {steps:,} student steps (the cpu scale's budgets); mean [95% "
             "bootstrap CI] over seeds. Teacher columns: the adapting teacher evaluated on "
             "the student's true target reward (fresh episodes, evaluation only) before the "
             "first and after the last adaptation; its mean KL from the original teacher and "
             "the adapted reward an episode collects where the true reward is 0 (spurious), "
             "after the last adaptation.", "",
             "| row | teacher before | teacher after | KL from start | spurious (M, E) | "
             "ART AUC | non-adaptive AUC | ART final | non-adaptive final | teacher | "
             "student |", "|---|" + "---|" * 10]
    for row, e in table.items():
        t, s = verdicts(e)
        sp = (f"{c(e.get('spurious_reward'))} ({c(e.get('spurious_reward_m'))}, "
              f"{c(e.get('spurious_reward_e'))})")
        lines.append(f"| {row} | {c(e.get('before'))} | {c(e.get('after'))} | "
                     f"{c(e.get('teacher_kl_from_start'))} | {sp} | {c(e['art']['auc'])} | "
                     f"{c(e['non_adaptive']['auc'])} | {c(e['art']['final'])} | "
                     f"{c(e['non_adaptive']['final'])} | {t} | {s} |")
    def what(overrides):
        return ", ".join(f"{k}={v}" for k, v in overrides.items()) or "the preset"

    lines += ["", "Reference lines (our teachers): " + ", ".join(
        f"{k} AUC {c(v)}" for k, v in reference.items()), "",
        "Rows: " + "; ".join(f"`{r}`: {what(e['overrides'])}" for r, e in table.items()), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", required=True, choices=tuple(variants.SHIPPED))
    ap.add_argument("--out", default="runs/ablation")
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--seeds", type=int, default=0, help="0: the cpu scale's")
    ap.add_argument("--steps", type=int, default=0, help="student steps; 0: the cpu scale's")
    ap.add_argument("--episodes", type=int, default=100,
                    help="episodes to evaluate the teachers on the student's task")
    ap.add_argument("--no-reference", action="store_true",
                    help="skip the reference lines (no advice, the ideal teacher)")
    ap.add_argument("--set", action="append", default=[], metavar="ROW:FIELD=VALUE",
                    help="an extra override for one row (e.g. teacher:adapt.iterations=10)")
    args = ap.parse_args(argv)
    asked = [r.strip() for r in args.rows.split(",") if r.strip()]
    unknown = [r for r in asked if r not in ROWS]
    if unknown:
        ap.error(f"--rows: unknown {', '.join(unknown)}; known: {', '.join(ROWS)}")
    rows = rows_for(args.env, asked)
    parallel.configure_host_devices(scales.CPU.devices)  # before JAX starts its backend
    extra: dict[str, dict] = {}
    for item in args.set:
        row, _, kv = item.partition(":")
        field, _, value = kv.partition("=")
        extra.setdefault(row, {})[field] = value
    where = Path(args.out) / args.env
    base = scales.base_config(scales.CPU, args.env, where)
    base = replace(base, seeds=args.seeds or base.seeds, total_steps=args.steps or base.total_steps)
    configs = {}
    for row in rows:  # every row checked before anything trains
        changes = {**variants.overrides(args.env, row), **extra.get(row, {})}
        configs[row] = C.validate(C.override(replace(base, out=str(where / row)), changes))
    refs_dir = where / "reference"
    t0 = time.perf_counter()
    if not args.no_reference:
        compare.run_methods(C.validate(replace(base, out=str(refs_dir))),
                            ["no_advice", "ideal"], refs_dir,
                            log=lambda s: print(f"[reference] {s}", flush=True))
        compare.report(base, ["no_advice", "ideal"], refs_dir, episodes=args.episodes)
    for row, cfg in configs.items():
        t_row = time.perf_counter()
        methods = ["art", "non_adaptive"] if non_adaptive_row(row) == row else ["art"]
        compare.run_methods(cfg, methods, Path(cfg.out),
                            log=lambda s, r=row: print(f"[{r}] {s}", flush=True))
        compare.report(cfg, methods, Path(cfg.out), episodes=args.episodes)
        print(f"[{row}] done in {time.perf_counter() - t_row:.0f} s", flush=True)
    ref_file = refs_dir / "results.json"
    ref = json.loads(ref_file.read_text()) if ref_file.exists() else {}
    reference = {m: _stat(ref, m, "auc") for m in ("no_advice", "ideal")}
    table = summarise(where, args.env, rows, extra)
    (where / "ablation.json").write_text(json.dumps(
        {"env": args.env, "seeds": base.seeds, "total_steps": base.total_steps,
         "reference": reference, "rows": table, "wall_s": time.perf_counter() - t0},
        indent=1, default=str))
    (where / "ablation.md").write_text(markdown(args.env, table, reference, base.seeds,
                                                base.total_steps))
    print(f"wrote {where / 'ablation.md'} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
