"""The authors' shipped files: their teacher policies and reward models as plain float32
arrays (`NAME.npz`) with a JSON spec each (`NAME.json`: provenance, the layers to run,
test vectors), shipped in the package (`artjax/data/authors-teachers/`,
`artjax/data/authors-reward-models/`, provenance in `artjax/data/README.md`) so a bare
install has them; `ARTJAX_AUTHORS_TEACHERS` and `ARTJAX_AUTHORS_REWARD_MODELS` point
elsewhere."""

from __future__ import annotations

import json
import os
from importlib import resources
from pathlib import Path

import numpy as np

TEACHERS, REWARD_MODELS = "authors-teachers", "authors-reward-models"
ENV_VARS = {TEACHERS: "ARTJAX_AUTHORS_TEACHERS", REWARD_MODELS: "ARTJAX_AUTHORS_REWARD_MODELS"}
WHAT = {TEACHERS: "policy", REWARD_MODELS: "reward model"}
# The task each shipped teacher was trained on, in our env's task names.
TEACHER_TASKS = {
    "14room_ignore_rubble": "source", "14room_remove_rubble": "target",
    "bidirection_tl": "source", "bidirection_br": "target",
    "more_rubble_10rubble_perfect": "teacher",
    "pacman_chaser": "source", "pacman_avoider": "target",
}
PREFIX = "authors:"  # `--teacher authors:NAME`: a shipped policy as the teacher


def default_dir(kind: str = TEACHERS) -> Path:
    """The folder the kind's environment variable names, else the package's own copy
    (`artjax/data/KIND`)."""
    env = os.environ.get(ENV_VARS[kind])
    if env:
        return Path(env)
    return Path(str(resources.files("artjax") / "data" / kind))


def names(kind: str = TEACHERS, directory: str | Path | None = None) -> list[str]:
    directory = Path(directory) if directory is not None else default_dir(kind)
    return sorted(p.stem for p in directory.glob("*.json")) if directory.is_dir() else []


def spec(name: str, kind: str = TEACHERS, directory: str | Path | None = None) -> dict:
    """The JSON spec of a shipped file alone (its arrays not read); errors as `load`."""
    return load(name, kind, directory, arrays=False)[0]


def load(name: str, kind: str = TEACHERS,
         directory: str | Path | None = None,
         arrays: bool = True) -> tuple[dict, dict[str, np.ndarray]]:
    """`(spec, arrays)` of a shipped file; FileNotFoundError naming the folder, the known
    names and the variable to set when it is missing."""
    directory = Path(directory) if directory is not None else default_dir(kind)
    spec_path, arr_path = directory / f"{name}.json", directory / f"{name}.npz"
    if not spec_path.exists() or not arr_path.exists():
        raise FileNotFoundError(
            f"authors' {WHAT[kind]} {name!r} not found in {directory} (known: "
            f"{', '.join(names(kind, directory)) or 'none'}); set {ENV_VARS[kind]} to the "
            "folder holding NAME.json and NAME.npz"
        )
    spec = json.loads(spec_path.read_text())
    if not arrays:
        return spec, {}
    with np.load(arr_path) as data:
        return spec, {k: np.asarray(v, dtype=np.float32) for k, v in data.items()}
