"""Tiny configs for trainer tests, and the environment for the processes they start."""

import os
from dataclasses import replace
from pathlib import Path

from artjax import config as C
from artjax import presets
from artjax.run import parallel, runner


def tiny_config(out="runs/tiny", **run) -> C.RunConfig:
    """Navigation, 2 seeds, 4 chunks of 2 updates of 8 envs x 16 steps: compiles in seconds."""
    base = presets.preset("navigation")
    ppo = replace(base.ppo, num_envs=8, rollout_length=16, minibatch_size=64, num_epochs=2,
                  network=C.NetworkConfig(kind="objects", hidden=(16,)))
    cfg = replace(base, seeds=2, total_steps=8 * 16 * 8, chunk_updates=2, out=str(out), ppo=ppo,
                  checkpoint_min_interval_s=0.0)  # every chunk: the tests count them
    return C.validate(replace(cfg, **run))


def crash_after(monkeypatch, chunks, exc):
    """Make the runner raise `exc` after its `chunks`-th chunk (as a crash or Ctrl-C)."""
    calls = {"n": 0}
    real = runner.Progress.show

    def show(self, *a, **k):
        real(self, *a, **k)
        calls["n"] += 1
        if calls["n"] == chunks:
            raise exc

    monkeypatch.setattr(runner.Progress, "show", show)


def child_env(host_devices: int | None = None) -> dict:
    """The environment for a process a test starts: this one's, with the repository on
    PYTHONPATH and XLA's flags kept (the tests' optimisation level, tests/conftest.py, so
    that parent and child compile alike), `host_devices` CPU devices if given."""
    root = Path(__file__).resolve().parents[2]
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(parallel.FLAG)]
    if host_devices:
        flags.append(f"{parallel.FLAG}={host_devices}")
    return {**os.environ, "PYTHONPATH": str(root), "XLA_FLAGS": " ".join(flags)}
