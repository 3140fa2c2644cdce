"""The host loop: files, resume equals uninterrupted, Ctrl-C, bad checkpoints, NaN losses."""

import json

import chex
import jax
import numpy as np
import pytest

from artjax.run import launch, runner
from tests.artjax.helpers import crash_after, tiny_config


def _rows(run_dir):
    return [json.loads(line) for line in open(run_dir / "metrics.jsonl")]


def _strip(rows):
    return [{k: v for k, v in r.items()} for r in rows]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "run"
    state, _ = launch.train(tiny_config(out), progress=False)
    return state, out


def test_run_writes_its_files(uninterrupted):
    _, out = uninterrupted
    assert (out / "config.json").exists() and (out / "checkpoints" / "LATEST").exists()
    rows = _rows(out)
    assert len(rows) == 2 * 8
    assert {"seed", "update", "env_steps", "return_mean", "episode_length_mean",
            "total_loss", "policy_loss", "vf_loss", "entropy", "kl"} <= set(rows[0])
    assert [r["seed"] for r in rows[:2]] == [0, 1] and rows[-1]["update"] == 8


def test_crash_then_resume_equals_uninterrupted(tmp_path, monkeypatch, uninterrupted):
    full_state, full_dir = uninterrupted
    out = tmp_path / "run"
    cfg = tiny_config(out, checkpoint_every=2)
    # A hard crash after chunk 3: the last checkpoint is chunk 2, metrics hold chunk 3 too.
    crash_after(monkeypatch, 3, RuntimeError("killed"))
    with pytest.raises(RuntimeError, match="killed"):
        launch.train(cfg)
    assert (out / "checkpoints" / "LATEST").read_text() == "chunk_000002"
    assert len(_rows(out)) == 2 * 6
    monkeypatch.undo()
    state, _ = launch.train(cfg, resume=True, progress=False)
    chex.assert_trees_all_equal(state.params, full_state.params)
    assert _strip(_rows(out)) == _strip(_rows(full_dir))


def test_ctrl_c_saves_and_resumes(tmp_path, monkeypatch, uninterrupted):
    full_state, full_dir = uninterrupted
    out = tmp_path / "run"
    cfg = tiny_config(out, checkpoint_every=10)
    crash_after(monkeypatch, 1, KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        launch.train(cfg, log=lambda *a: None)
    assert (out / "checkpoints" / "LATEST").read_text() == "chunk_000001"
    monkeypatch.undo()
    state, _ = launch.train(cfg, resume=True, progress=False)
    chex.assert_trees_all_equal(state.params, full_state.params)
    assert _strip(_rows(out)) == _strip(_rows(full_dir))


def test_existing_run_needs_resume(uninterrupted):
    _, out = uninterrupted
    with pytest.raises(runner.RunError, match="--resume"):
        launch.train(tiny_config(out), progress=False)


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    out = tmp_path / "run"
    launch.train(tiny_config(out, total_steps=128 * 2), progress=False)
    latest = out / "checkpoints" / (out / "checkpoints" / "LATEST").read_text()
    for f in latest.rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.raises(runner.RunError, match="is corrupt: .* does not match its checksum"):
        launch.train(tiny_config(out, total_steps=128 * 4), resume=True, progress=False)


def test_mismatched_checkpoint_is_a_clear_error(tmp_path):
    out = tmp_path / "run"
    launch.train(tiny_config(out, total_steps=128 * 2), progress=False)
    cfg = json.loads((out / "config.json").read_text())
    cfg["ppo"]["network"]["hidden"] = [32, 32]
    (out / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(runner.RunError, match="could not be restored"):
        launch.open_run(out)


def test_resume_without_a_run(tmp_path):
    with pytest.raises(runner.RunError, match="no config.json"):
        launch.train(tiny_config(tmp_path / "none"), resume=True)


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    out = tmp_path / "run"
    real = runner.jax.device_get
    calls = {"n": 0}

    def poisoned(metrics):
        metrics = real(metrics)
        calls["n"] += 1
        if calls["n"] == 3 and isinstance(metrics, dict) and "total_loss" in metrics:
            metrics["total_loss"] = np.array(metrics["total_loss"])
            metrics["total_loss"][1, 1] = np.nan
        return metrics

    monkeypatch.setattr(runner.jax, "device_get", poisoned)
    with pytest.raises(runner.NonFiniteLoss, match=r"seed 1, update 6"):
        launch.train(tiny_config(out), progress=False)
    monkeypatch.undo()
    assert (out / "checkpoints" / "LATEST").read_text() == "chunk_000002"
    assert len(_rows(out)) == 2 * 4


def test_resumed_run_keeps_going_with_jax(tmp_path):
    """load_run gives back the stacked state of every seed where the run stopped, and a
    jitted chunk from it continues the run: the next updates' metrics are those the
    runner wrote for a run trained that far in one go."""
    short, long = tmp_path / "short", tmp_path / "long"
    launch.train(tiny_config(short, total_steps=128 * 2), progress=False)  # one chunk
    launch.train(tiny_config(long, total_steps=128 * 4), progress=False)  # two chunks
    cfg, trainer, env, state = launch.open_run(short)
    assert jax.tree.leaves(state.params)[0].shape[0] == 2
    np.testing.assert_array_equal(state.update, [2, 2])
    np.testing.assert_array_equal(state.env_steps, [256, 256])
    first = jax.tree.leaves(state.params)[0]
    assert not np.array_equal(first[0], first[1])  # two seeds, two students
    env_params = env.task(cfg.task)
    state, metrics = jax.jit(jax.vmap(trainer.run_chunk, in_axes=(0, None)))(state,
                                                                             env_params)
    np.testing.assert_array_equal(state.update, [4, 4])
    rows = [json.loads(line) for line in open(long / "metrics.jsonl")]
    later = {(r["seed"], r["update"]): r for r in rows if r.get("update", 0) > 2}
    assert len(later) == 4
    for seed in (0, 1):
        for i, update in enumerate((3, 4)):
            for name in ("total_loss", "entropy", "kl"):
                np.testing.assert_allclose(float(metrics[name][seed, i]),
                                           later[(seed, update)][name], rtol=1e-4, atol=1e-6)


def test_checkpoints_wait_for_their_minimum_interval_but_the_last_chunk_always_saves(tmp_path):
    out = tmp_path / "run"
    launch.train(tiny_config(out, checkpoint_min_interval_s=3600.0), progress=False)
    kept = sorted(p.name for p in (out / "checkpoints").glob("chunk_*"))
    assert kept == ["chunk_000004"]  # none of chunks 1-3 (within the hour), the last one


def test_a_non_finite_loss_keeps_the_last_good_state_however_long_ago_it_was_saved(
        tmp_path, monkeypatch):
    out = tmp_path / "run"
    cfg = tiny_config(out, checkpoint_min_interval_s=3600.0)
    real = runner._check_finite
    calls = {"n": 0}

    def third_chunk_diverges(metrics, labels, first_update):
        calls["n"] += 1
        if calls["n"] == 3:
            raise runner.RunError("non-finite loss (simulated)")
        return real(metrics, labels, first_update)

    monkeypatch.setattr(runner, "_check_finite", third_chunk_diverges)
    with pytest.raises(runner.RunError, match="simulated"):
        launch.train(cfg, progress=False)
    assert (out / "checkpoints" / "LATEST").read_text() == "chunk_000002"


def test_ctrl_c_stops_after_the_chunk_and_is_ignored_where_sigint_is(tmp_path, monkeypatch,
                                                                     uninterrupted,
                                                                     sigint_raises):
    # A real SIGINT (not a raised KeyboardInterrupt) in the middle of a run: the run stops
    # after that chunk with its checkpoint. A background job (SIGINT ignored) runs on.
    import os
    import signal

    full_state, full_dir = uninterrupted
    calls = {"n": 0}
    real = runner.Progress.show

    def show(self, *a, **k):
        real(self, *a, **k)
        calls["n"] += 1
        if calls["n"] == 1:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(runner.Progress, "show", show)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        launch.train(tiny_config(out, checkpoint_every=10), log=lambda *a: None)
    assert (out / "checkpoints" / "LATEST").read_text() == "chunk_000001"

    calls["n"] = 0
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        state, _ = launch.train(tiny_config(tmp_path / "bg"), log=lambda *a: None)
    finally:
        signal.signal(signal.SIGINT, previous)
    chex.assert_trees_all_equal(state.params, full_state.params)


def test_runs_of_two_tasks_lower_to_one_program():
    """The task's params are an argument of the run's programs, not a constant: a source
    and a target run lower to the same program (so the compile cache compiles it once),
    and the params still reach the env (one executable starts each task's own episodes)."""
    import envs
    from artjax.train import make_train

    env = envs.make("navigation")
    cfg = tiny_config(seeds=1)
    trainer = make_train(env, cfg)
    keys = runner.seed_keys(cfg)
    tasks = [env.task("source"), env.task("target")]
    inits = [runner.over_members(trainer.init, p, None, 1) for p in tasks]
    assert inits[0].lower(keys).as_text() == inits[1].lower(keys).as_text()
    chunks = [runner.over_members(trainer.run_chunk, p, None, 1) for p in tasks]
    state = inits[0](keys)
    assert chunks[0].lower(state).as_text() == chunks[1].lower(state).as_text()
    # One executable, two tasks: each episode gets its own task's goal.
    target = runner.MemberProgram(inits[0].jitted, tasks[1])(keys)
    np.testing.assert_array_equal(state.env_state.goal_pos[0, 0], tasks[0].goal_pos)
    np.testing.assert_array_equal(target.env_state.goal_pos[0, 0], tasks[1].goal_pos)
    assert not np.array_equal(tasks[0].goal_pos, tasks[1].goal_pos)
