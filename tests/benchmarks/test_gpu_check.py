"""benchmarks/gpu_check.sh and scale_throughput.py, the GPU readiness check: it must work
on a GPU image as it is (no network, no gymnasium, the project not installed), report a
failing part and go on, and stop starting parts past its deadline. Run here on the CPU
(`GPU_CHECK_ALLOW_CPU=1`) at tiny sizes."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import scale_throughput
from tests.artjax.helpers import child_env

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "gpu_check.sh"


def _blocked_gymnasium(tmp_path: Path) -> Path:
    """A folder whose `gymnasium` fails to import: put first on PYTHONPATH, any import of
    gymnasium on the checked path breaks the run."""
    block = tmp_path / "block"
    block.mkdir()
    (block / "gymnasium.py").write_text('raise ImportError("gymnasium is blocked here")\n')
    return block


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_gpu_check_runs_end_to_end_without_gymnasium(tmp_path):
    env = child_env()
    env.update(
        PYTHON=sys.executable, GPU_CHECK_ALLOW_CPU="1", OUT=str(tmp_path),
        PYTHONPATH=f"{_blocked_gymnasium(tmp_path)}",  # the script adds the checkout
        GPU_CHECK_ARGS="--envs usar --num-envs 8 --seeds 2 --steps 5 --ppo-envs 8 "
                       "--cnn-seeds 1 --cnn-envs 4 --cnn-algorithms im2col --updates 1",
    )
    out = subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True,
                         timeout=280)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "| part | network | envs in total | steps/s |" in out.stdout
    data = json.loads((tmp_path / "gpu_check.json").read_text())
    assert data["platform"] == "cpu"
    rows = {r["part"]: r for r in data["rows"]}
    assert list(rows) == ["env usar", "ppo usar", "cnn im2col"]
    for r in rows.values():
        # each part measured (a number; how fast is not asserted)
        assert "error" not in r and math.isfinite(r["steps_per_s"])
    assert rows["env usar"]["envs"] == 16 and rows["cnn im2col"]["envs"] == 4
    assert math.isfinite(rows["cnn im2col"]["nominal_gflops_per_s"])


@pytest.mark.timeout(120)
def test_gpu_check_without_a_gpu_says_so(tmp_path):
    env = child_env()
    env.pop("PYTHON", None)
    env.pop("GPU_CHECK_ALLOW_CPU", None)
    out = subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True,
                         timeout=100, cwd=tmp_path)
    assert out.returncode == 2
    assert "no Python here has a JAX with a GPU backend" in out.stderr
    assert "GPU_CHECK_ALLOW_CPU=1" in out.stderr


def test_parts_past_the_deadline_are_skipped_and_listed(tmp_path, capsys):
    path = tmp_path / "rows.json"
    rows = scale_throughput.main(["--envs", "usar,pacman", "--deadline-s", "-1",
                                  "--json", str(path)])
    assert [r["part"] for r in rows] == ["env usar", "env pacman", "ppo usar",
                                         "cnn im2col", "cnn winograd", "ppo pacman"]
    assert all(r["skipped"].startswith("skipped") for r in rows)
    assert json.loads(path.read_text())["rows"] == rows
    assert capsys.readouterr().out.count("skipped:") == 6


def test_a_failing_part_is_reported_and_the_rest_still_run(tmp_path, monkeypatch):
    def broken(*a, **k):
        raise RuntimeError("no such kernel")

    def fine(name, *a):
        return {"what": "env", "env": name, "envs": 1, "steps_per_s": 1.0, "compile_s": 0.0}

    monkeypatch.setattr(scale_throughput, "env_steps", fine)
    monkeypatch.setattr(scale_throughput, "ppo_steps", broken)
    path = tmp_path / "rows.json"
    with pytest.raises(SystemExit) as e:
        scale_throughput.main(["--envs", "usar,navigation", "--cnn-algorithms", "",
                               "--json", str(path)])
    assert e.value.code == 1
    rows = json.loads(path.read_text())["rows"]
    assert [r["part"] for r in rows] == ["env usar", "env navigation", "ppo usar",
                                         "ppo navigation"]
    assert rows[2]["error"] == rows[3]["error"] == "RuntimeError: no such kernel"
    assert rows[1]["steps_per_s"] == 1.0


def test_an_unknown_conv_algorithm_is_refused_before_any_part():
    with pytest.raises(SystemExit):
        scale_throughput.main(["--cnn-algorithms", "fft", "--deadline-s", "-1"])
