"""Optional metric sinks beside `metrics.jsonl`: every metric row, as the runner writes it,
also goes to `--log tensorboard` (TensorBoard scalars `METRIC/seed_S` at step = update,
in `RUN_DIR/tensorboard/`) and `--log wandb` (Weights & Biases in offline mode, one W&B
run per run directory and session, in `RUN_DIR/wandb/`; `wandb sync` uploads it).

The CLI turns them on for a command (`logging_to`), so every run it trains (a compare's
methods, a reproduction's parts, the teachers trained on the way) logs alike without the
runner's callers passing anything. `metrics.jsonl` stays the record; a sink only mirrors it.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
from pathlib import Path

from artjax.config import ConfigError

KINDS = {"tensorboard": ("tensorboardX", "pip install 'artjax[log]' (tensorboardX)"),
         "wandb": ("wandb", "pip install 'artjax[wandb]'")}

_active: tuple[str, ...] = ()
_writers: dict[tuple[str, str], object] = {}


def parse(text: str) -> tuple[str, ...]:
    """`--log a,b` as a tuple of sink names; ConfigError naming an unknown one or the
    package a known one lacks (checked before anything compiles)."""
    kinds = tuple(dict.fromkeys(k.strip() for k in (text or "").split(",") if k.strip()))
    for kind in kinds:
        if kind not in KINDS:
            raise ConfigError(f"--log: unknown sink {kind!r}; known: {', '.join(KINDS)}")
        module, install = KINDS[kind]
        if importlib.util.find_spec(module) is None:
            raise ConfigError(f"--log {kind}: needs the {module} package; {install}")
    return kinds


@contextlib.contextmanager
def logging_to(kinds: tuple[str, ...]):
    """Mirror the metric rows of every run trained inside to the sinks `kinds`."""
    global _active
    previous, _active = _active, tuple(kinds)
    try:
        yield
    finally:
        _active = previous
        close()


def write(run_dir: Path, rows: list[dict]) -> None:
    """Mirror `rows` (the runner's metric rows of one chunk) of the run in `run_dir`."""
    for kind in _active:
        _writer(kind, run_dir).write(rows)


def close(run_dir: Path | None = None) -> None:
    """Close the writers of `run_dir` (default: all)."""
    for key in list(_writers):
        if run_dir is None or key[1] == str(Path(run_dir)):
            _writers.pop(key).close()


def scalars(rows: list[dict]) -> dict[int, dict[str, float]]:
    """`{update: {"METRIC/seed_S": value}}` of metric rows (a sweep's `METRIC/task_T/seed_S`);
    the identity fields, nulls (non-finite values) and non-numbers are left out."""
    out: dict[int, dict[str, float]] = {}
    for row in rows:
        member = "/".join(f"{k}_{row[k]}" for k in ("task", "seed") if k in row)
        step = out.setdefault(int(row["update"]), {})
        for name, value in row.items():
            if name in ("seed", "task", "update") or isinstance(value, bool) or \
                    not isinstance(value, int | float):
                continue
            step[f"{name}/{member}"] = value
    return out


class _TensorBoard:
    def __init__(self, run_dir: Path):
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(logdir=str(Path(run_dir) / "tensorboard"))

    def write(self, rows: list[dict]) -> None:
        for update, values in scalars(rows).items():
            for tag, value in values.items():
                self.writer.add_scalar(tag, value, global_step=update)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class _Wandb:
    def __init__(self, run_dir: Path):
        import wandb

        run_dir = Path(run_dir)
        config = run_dir / "config.json"
        self.run = wandb.init(
            mode="offline", dir=str(run_dir), project="artjax", name=run_dir.name,
            config=json.loads(config.read_text()) if config.exists() else None,
            reinit="create_new", settings=wandb.Settings(silent=True, console="off"))

    def write(self, rows: list[dict]) -> None:
        for update, values in scalars(rows).items():
            self.run.log(values, step=update)

    def close(self) -> None:
        self.run.finish()


WRITERS = {"tensorboard": _TensorBoard, "wandb": _Wandb}


def _writer(kind: str, run_dir: Path):
    key = (kind, str(Path(run_dir)))
    if key not in _writers:
        _writers[key] = WRITERS[kind](run_dir)
    return _writers[key]
