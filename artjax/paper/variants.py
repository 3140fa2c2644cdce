"""ART with the authors' ingredients, as named variants of a comparison.

A variant is ART (or the non-adaptive teacher) with config overrides per env; in a compare
directory it trains under its own name (`OUT/art_authors/`) beside plain ART. The
ingredients (SPEC.md, "How the authors' code actually adapts the teacher"):

- `loss`: the authors' targets and loss (binarised targets, the rounding-aware weights,
  E fit to M - r, M refit on D_T + D_S, their fit lengths, the teacher's time limit);
- `recipe`: + rounding (gridworlds) or ReLU'd heads (Pacman): the `authors` recipe;
- `shipped_m`: + their shipped M in place of ours (USAR, USAR 10 rubble, Pacman);
- `teacher`: their shipped source teacher (and ideal teacher) in place of ours;
- `authors`: all of them together.
"""

from __future__ import annotations

from artjax import presets

# The authors' shipped files per env: (source teacher, ideal teacher, reward model M).
SHIPPED = {
    "usar": ("14room_ignore_rubble", "14room_remove_rubble", "usar_wgt10-15"),
    "usar10": ("more_rubble_10rubble_perfect", "", "usar10"),
    "navigation": ("bidirection_tl", "bidirection_br", ""),
    "pacman": ("pacman_chaser", "pacman_avoider", "pacman"),
}
INGREDIENTS = ("loss", "recipe", "shipped_m", "teacher", "authors")
# The recipe's keys that are the `recipe` step beyond `loss`.
SHAPE_KEYS = ("reward_model.rounding", "reward_model.nonnegative")
# Comparison methods that are variants: name -> (method, ingredient).
VARIANTS = {"art_authors": ("art", "authors"), "non_adaptive_authors": ("non_adaptive",
                                                                         "teacher")}
LABELS = {"art_authors": "ART, the authors' variant",
          "non_adaptive_authors": "non-adaptive, the authors' teacher"}


def has(env: str, ingredient: str) -> bool:
    """Whether `ingredient` exists for `env` (a shipped M, a shipped teacher)."""
    if env not in SHIPPED:
        return False
    return bool(SHIPPED[env][2]) if ingredient == "shipped_m" else True


def overrides(env: str, ingredient: str) -> dict:
    """The dotted config overrides of `ingredient` on `env` ({} for plain ART)."""
    if ingredient in ("", "art"):
        return {}
    if env not in SHIPPED:
        raise ValueError(f"no authors' variant for {env}; known: {', '.join(SHIPPED)}")
    recipe = dict(presets.RECIPES["authors"][env])
    source, ideal, model = SHIPPED[env]
    teacher = {"teacher": f"authors:{source}"}
    if ideal:
        teacher["ideal_teacher"] = f"authors:{ideal}"
    full = {**recipe, "reward_model.recipe": "authors"}
    shipped = {"reward_model.pretrained": model} if model else {}
    table = {
        "loss": {k: v for k, v in recipe.items() if k not in SHAPE_KEYS},
        "recipe": full,
        "shipped_m": {**full, **shipped},
        "teacher": teacher,
        "authors": {**full, **shipped, **teacher},
    }
    if ingredient not in table:
        raise ValueError(f"unknown ingredient {ingredient!r}; known: {', '.join(table)}")
    return table[ingredient]
