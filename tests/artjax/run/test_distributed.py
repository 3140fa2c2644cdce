"""Two processes on loopback, joined by `jax.distributed`, each training its share of the
seeds: the merged metrics equal a single process's run of all seeds, and the run reads back
(evaluation) as one."""

import json
import socket
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np
import pytest

from artjax import config as C
from artjax.run import launch, parallel
from tests.artjax.helpers import child_env, tiny_config

pytestmark = pytest.mark.timeout(600)
ROOT = Path(__file__).resolve().parents[3]
DIAGNOSTICS = {"total_loss", "policy_loss", "vf_loss", "kl", "grad_norm", "entropy",
               "clip_fraction"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rows(path):
    return [json.loads(line) for line in open(path)]


def test_two_processes_give_the_single_process_run(tmp_path):
    cfg = tiny_config(tmp_path / "multi", seeds=3)
    C.save(cfg, tmp_path / "tiny.json")
    port = free_port()
    env = child_env()
    procs = [subprocess.Popen(
        [sys.executable, "-m", "artjax", "train", "--config", str(tmp_path / "tiny.json"),
         "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for i in range(2)]
    outs = [p.communicate(timeout=400)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-2000:] for o in outs)
    multi = tmp_path / "multi"
    # Process 0 trains seeds 0 and 1, process 1 seed 2 (and a padding seed it never reports).
    assert {r["seed"] for r in rows(multi / "metrics.process-0.jsonl")} == {0, 1}
    assert {r["seed"] for r in rows(multi / "metrics.process-1.jsonl")} == {2}
    assert (multi / "checkpoints" / "process-1" / "LATEST").exists()

    single = replace(cfg, out=str(tmp_path / "single"))
    state, _ = launch.train(single, progress=False)
    merged, alone = rows(multi / "metrics.jsonl"), rows(tmp_path / "single" / "metrics.jsonl")
    assert [(r["seed"], r["update"]) for r in merged] == [(r["seed"], r["update"]) for r in alone]
    for a, b in zip(merged, alone, strict=True):
        for k, v in b.items():
            if k in DIAGNOSTICS and v is not None:
                np.testing.assert_allclose(a[k], v, rtol=1e-5, atol=1e-7, err_msg=k)
            else:
                assert a[k] == v, k
    from artjax.run import teachers

    assert teachers.is_complete(multi)
    _, _, _, restored = launch.open_run(multi)
    for x, y in zip(jax.tree.leaves(restored.params), jax.tree.leaves(state.params),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(x)[:3], np.asarray(y)[:3])


def test_member_slices_cover_every_member_once():
    for members, devices, count in ((5, 1, 2), (5, 2, 2), (20, 2, 3), (3, 1, 3)):
        seen = []
        for index in range(count):
            start, size = parallel.member_slice(members, devices, (index, count))
            assert size % devices == 0
            seen += [m for m in range(start, start + size) if m < members]
        assert seen == list(range(members))


def test_incomplete_distributed_settings_are_refused():
    with pytest.raises(ValueError, match="--process-id"):
        parallel.init_distributed("127.0.0.1:1234", 2, None)
    with pytest.raises(ValueError, match="must be in"):
        parallel.init_distributed("127.0.0.1:1234", 2, 5)
    assert parallel.init_distributed(None, None, None) is False
