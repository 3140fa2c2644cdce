"""Figures in the paper's style from metric files alone: returns (Fig. 3) and advice (Fig. 4).

Each method keeps one colour in every figure (ART red, non-adaptive blue, ideal green, no
advice grey, random init dark grey; other names get a palette colour fixed by their name).
"""

from __future__ import annotations

import zlib
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from artjax.paper import curves  # noqa: E402

COLOURS = {
    "art": "#d62728",
    "non_adaptive": "#1f77b4",
    "ideal": "#2ca02c",
    "no_advice": "#7f7f7f",
    "random": "#3b3b3b",
    "art_joint": "#ff7f0e",
    "finetune": "#9467bd",
    "kickstarting": "#8c564b",
    "distill_reward": "#e377c2",
    "iaa": "#17becf",
}
PALETTE = ("#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf")
LABELS = {
    "art": "ART (adaptive teacher)",
    "non_adaptive": "non-adaptive teacher",
    "ideal": "ideal teacher",
    "no_advice": "no advice",
    "random": "random init (no advice)",
    "art_joint": "ART, joint-data reward model",
    "finetune": "finetune",
    "kickstarting": "kickstarting",
    "distill_reward": "distillation reward",
    "iaa": "IAA",
}
FIGSIZE = (6.0, 4.0)
DPI = 150
REFERENCE_STYLES = ("--", "-.", ":")


def colour(method: str) -> str:
    """The method's colour, the same in every figure."""
    if method in COLOURS:
        return COLOURS[method]
    return PALETTE[zlib.crc32(method.encode()) % len(PALETTE)]


def format_steps(x: float, _pos: int | None = None) -> str:
    """Axis label for an env-step count: 0, 500, 200k, 1M, 1.5M."""
    if x == 0:
        return "0"
    if abs(x) >= 1e6:
        return f"{x / 1e6:g}M"
    if abs(x) >= 1e3:
        return f"{x / 1e3:g}k"
    return f"{x:g}"


def _rows(compare_dir: Path, method: str) -> list[dict]:
    """Rows of one method's run; ValueError naming the missing directory or file."""
    run_dir = compare_dir / method
    if not run_dir.is_dir():
        raise ValueError(f"no run directory for method {method!r}: {run_dir} does not exist")
    return curves.read_rows(run_dir)


def axes(title: str, ylabel: str):
    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    ax.set_title(title)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.xaxis.set_major_formatter(FuncFormatter(format_steps))
    ax.grid(True, alpha=0.3)
    return fig, ax


def save(fig, out_png: str | Path) -> Path:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


def plot_returns(
    compare_dir: str | Path, methods: list[str], out_png: str | Path, title: str,
    reference: dict[str, float] | None = None, labels: dict[str, str] | None = None,
    smooth_episodes: int | None = 100, min_steps: int = 0,
) -> Path:
    """Student return vs env steps per method: mean over seeds, shaded 95% bootstrap band,
    dashed horizontal lines at the `reference` returns (label -> value). Fig. 3 style.
    Curves start at env step `min_steps` (see `curves.from_step`)."""
    compare_dir = Path(compare_dir)
    names = {**LABELS, **(labels or {})}
    data = {m: _rows(compare_dir, m) for m in methods}  # check every path before drawing
    fig, ax = axes(title, "student return")
    for m in methods:
        c = curves.curves_from_rows(data[m], "return_mean", smooth_episodes,
                                        source=str(compare_dir / m / "metrics.jsonl"))
        c = curves.from_step(c, min_steps)
        mean, lo, hi = curves.band(c)
        col = colour(m)
        ax.plot(c.steps, mean, color=col, lw=1.8, label=f"{names.get(m, m)} (n={len(c.seeds)})")
        ax.fill_between(c.steps, lo, hi, color=col, alpha=0.2, lw=0)
    for i, (label, value) in enumerate((reference or {}).items()):
        ax.axhline(value, color="black", lw=1.0, alpha=0.7,
                   ls=REFERENCE_STYLES[i % len(REFERENCE_STYLES)], label=f"{label} ({value:.3g})")
    ax.set_xlim(left=0)
    ax.legend(fontsize=8, loc="best", framealpha=0.85)
    return save(fig, out_png)


def plot_advice(
    compare_dir: str | Path, methods: list[str], out_png: str | Path, title: str,
    labels: dict[str, str] | None = None,
) -> Path:
    """Advice probability (solid) and the fraction of actions advised (dotted) vs env steps,
    mean over seeds, per advising method (methods without `advice_prob` are skipped). Fig. 4."""
    compare_dir = Path(compare_dir)
    names = {**LABELS, **(labels or {})}
    data = {m: _rows(compare_dir, m) for m in methods}
    fig, ax = axes(title, "advice probability")
    drawn = 0
    for m in methods:
        rows = data[m]
        if not curves.has_metric(rows, "advice_prob"):
            continue
        source = str(compare_dir / m / "metrics.jsonl")
        col = colour(m)
        lw = max(1.0, 2.8 - 0.6 * drawn)  # thinner in turn, so identical schedules stay visible
        prob = curves.curves_from_rows(rows, "advice_prob", None, source=source)
        ax.plot(prob.steps, _seed_mean(prob.values), color=col, lw=lw, label=names.get(m, m))
        if curves.has_metric(rows, "advised_fraction"):
            frac = curves.curves_from_rows(rows, "advised_fraction", None, source=source)
            ax.plot(frac.steps, _seed_mean(frac.values), color=col, lw=lw * 0.8, ls=":")
        drawn += 1
    if drawn:
        ax.plot([], [], color="black", lw=1.8, label="advice probability")
        ax.plot([], [], color="black", lw=1.4, ls=":", label="advised fraction")
        ax.legend(fontsize=8, loc="best", framealpha=0.85)
    else:
        ax.text(0.5, 0.5, "no method logged advice_prob", transform=ax.transAxes,
                ha="center", va="center")
    ax.set_xlim(left=0)
    ax.set_ylim(-0.02, 1.05)
    return save(fig, out_png)


def _seed_mean(values: np.ndarray) -> np.ndarray:
    ok = np.isfinite(values)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok, values, 0.0).sum(0) / ok.sum(0)
