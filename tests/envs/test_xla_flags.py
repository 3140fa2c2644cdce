"""`envs.xla_flags`: an env's process-wide XLA flags, asked for before JAX starts."""

import os
import subprocess
import sys
import textwrap
import warnings

import pytest

from envs import xla_flags

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FLAG = "xla_cpu_enable_concurrency_optimized_scheduler"


@pytest.fixture
def fresh(monkeypatch):
    """XLA_FLAGS unset and JAX not started, as in a new process."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setattr(xla_flags, "_backends_started", lambda: False)
    monkeypatch.setattr(xla_flags, "_warned", set())
    return monkeypatch


def test_a_flag_is_added_before_jax_starts(fresh):
    fresh.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert xla_flags.request(FLAG, "false", "why")
    assert os.environ["XLA_FLAGS"] == (
        f"--xla_force_host_platform_device_count=2 --{FLAG}=false")
    assert xla_flags.request(FLAG, "false", "why")  # asked again: there already
    assert os.environ["XLA_FLAGS"].count(FLAG) == 1


def test_the_users_own_setting_is_kept(fresh):
    fresh.setenv("XLA_FLAGS", f"--{FLAG}=false --{FLAG}=true")  # the last one wins
    assert not xla_flags.request(FLAG, "false", "why")
    assert os.environ["XLA_FLAGS"] == f"--{FLAG}=false --{FLAG}=true"
    fresh.setenv("XLA_FLAGS", f"{FLAG}=false")  # XLA also reads it without the dashes
    assert xla_flags.request(FLAG, "false", "why")


def test_too_late_warns_once_with_the_fix(fresh):
    fresh.setattr(xla_flags, "_backends_started", lambda: True)
    with pytest.warns(RuntimeWarning, match=rf"(?s)because-reasons.*XLA_FLAGS=--{FLAG}=false"):
        assert not xla_flags.request(FLAG, "false", "because-reasons")
    assert "XLA_FLAGS" not in os.environ
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert not xla_flags.request(FLAG, "false", "because-reasons")
    assert not seen, [str(w.message) for w in seen]


@pytest.mark.timeout(120)
def test_importing_the_library_does_not_start_jax_and_skiing_asks_for_its_flag():
    """The env can only set a process-wide flag if nothing started JAX before it: no JAX
    work at import anywhere in envs/ or artjax/ (a jnp constant at module level would do it)."""
    pytest.importorskip("ale_py")
    code = textwrap.dedent(f"""
        import os, warnings
        warnings.simplefilter("error")
        from jax._src import xla_bridge
        import envs, artjax.cli, artjax.run.runner, artjax.paper.compare, artjax.paper.report
        assert not xla_bridge.backends_are_initialized(), "an import started JAX"
        env = envs.make("skiing", num_workers=1)
        assert env.sequential_schedule
        assert os.environ["XLA_FLAGS"].split() == ["--{FLAG}=false"], os.environ["XLA_FLAGS"]
        env.close()
        print("ok")
    """)
    environ = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=environ,
                         capture_output=True, text=True, timeout=100)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
