"""The authors' shipped files travel with the package, so a bare clone or install has them."""

import subprocess
import sys
from pathlib import Path

import pytest

from artjax import authors_files

pytestmark = pytest.mark.timeout(120)

PACKAGE = Path(authors_files.__file__).resolve().parent
TEACHERS = ["14room_ignore_rubble", "14room_remove_rubble", "bidirection_br", "bidirection_tl",
            "more_rubble_10rubble_perfect", "pacman_avoider", "pacman_chaser", "random"]
REWARD_MODELS = ["pacman", "skiing", "usar10", "usar10_1", "usar_wgt10-15"]


def test_the_package_holds_every_shipped_file(monkeypatch):
    for var in authors_files.ENV_VARS.values():
        monkeypatch.delenv(var, raising=False)
    for kind, expected in ((authors_files.TEACHERS, TEACHERS),
                           (authors_files.REWARD_MODELS, REWARD_MODELS)):
        folder = authors_files.default_dir(kind)
        assert folder == PACKAGE / "data" / kind
        assert authors_files.names(kind) == expected
        for name in expected:
            assert (folder / f"{name}.json").stat().st_size > 1000
            assert (folder / f"{name}.npz").stat().st_size > 50_000
    assert authors_files.TEACHER_TASKS.keys() <= set(TEACHERS)
    assert "sophieyueguo" in (PACKAGE / "data" / "README.md").read_text()
    spec, arrays = authors_files.load("bidirection_tl")
    assert arrays and all(a.dtype.name == "float32" for a in arrays.values())
    assert spec


def test_the_variables_still_override(monkeypatch, tmp_path):
    monkeypatch.setenv("ARTJAX_AUTHORS_TEACHERS", str(tmp_path))
    assert authors_files.default_dir() == tmp_path
    assert authors_files.names() == []
    with pytest.raises(FileNotFoundError, match="ARTJAX_AUTHORS_TEACHERS"):
        authors_files.load("bidirection_tl")


def test_a_bare_copy_of_the_package_finds_them(tmp_path):
    """The package copied alone (no `shared/` anywhere above it) still has its files."""
    import shutil

    shutil.copytree(PACKAGE, tmp_path / "artjax",
                    ignore=shutil.ignore_patterns("__pycache__", "*.npz"))
    for kind in (authors_files.TEACHERS, authors_files.REWARD_MODELS):
        for npz in (PACKAGE / "data" / kind).glob("*.npz"):
            (tmp_path / "artjax" / "data" / kind / npz.name).symlink_to(npz)
    code = ("from artjax import authors_files as a; "
            "print(a.default_dir(), len(a.names(a.TEACHERS)), len(a.names(a.REWARD_MODELS)))")
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == [str(tmp_path / "artjax" / "data" / "authors-teachers"),
                   str(len(TEACHERS)), str(len(REWARD_MODELS))]
