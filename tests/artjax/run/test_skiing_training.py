"""Skiing in the trainer: the preset, runs whose emulators live on the host, checkpoints
that carry those emulators (resume equals uninterrupted), evaluation with Skiing's
statistics."""

import json
from dataclasses import replace

import chex
import jax
import numpy as np
import pytest

pytest.importorskip("ale_py")

import envs  # noqa: E402
from artjax import config as C  # noqa: E402
from artjax import presets
from artjax.run import evaluate, host_state, launch, runner  # noqa: E402
from artjax.train import make_train  # noqa: E402
from envs import skiing as sk  # noqa: E402
from tests.artjax.helpers import crash_after  # noqa: E402

pytestmark = pytest.mark.timeout(120)


def tiny_skiing(out, **run) -> C.RunConfig:
    """1 seed, 4 chunks of 1 update of 2 envs x 32 steps, a 16-unit MLP."""
    base = presets.preset("skiing")
    ppo = replace(base.ppo, num_envs=2, rollout_length=32, minibatch_size=32, num_epochs=1,
                  network=C.NetworkConfig(kind="mlp", hidden=(16,)))
    cfg = replace(base, method="no_advice", task="target", seeds=1, total_steps=2 * 32 * 4,
                  chunk_updates=1, out=str(out), ppo=ppo, checkpoint_min_interval_s=0.0)
    return C.validate(replace(cfg, **run))


def _rows(run_dir):
    return [json.loads(line) for line in open(run_dir / "metrics.jsonl")]


def test_preset_follows_the_spec():
    cfg = C.validate(presets.preset("skiing"))
    assert "skiing" in presets.PRESET_ENVS
    p = cfg.ppo
    assert (p.lr, p.gae_lambda, p.network.kind) == (1e-3, 1.0, "mlp")
    assert abs(p.batch_size - 4196) < 10 and p.batch_size % p.minibatch_size == 0
    t = cfg.adapt.teacher_ppo
    assert (t.lr, t.clip, t.entropy_coef) == (5e-4, 0.1, 0.005)
    a = cfg.advice
    assert (a.initial_rate, a.burn_in, a.iftp, a.adr, a.cutoff) == (
        1.0, 100_000, 1.0, 0.999999, 2_000_000)
    assert cfg.reward_model.scale_targets
    # One adaptation, just after TTST (the authors' 4196 batch: at 100,704 steps).
    trainer = make_train(envs.make("skiing"), replace(cfg, method="no_advice"))
    art = replace(trainer, method=type("M", (), {"adapts": True})())
    assert [u * p.batch_size for u in art.adaptation_updates()] == [100_608]


def test_host_state_finds_every_env_state_and_restores_it_exactly():
    env = envs.make("skiing")
    params = env.task("target")
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))

    def play(state, key, n):
        rams = []
        for k in jax.random.split(key, n):
            act = jax.random.randint(k, (state.slot.shape[0],), 0, 3)
            _, state, *_ = step(jax.random.split(k, state.slot.shape[0]), state, act, params)
            rams.append(np.asarray(state.ram))
        return state, np.stack(rams)

    _, student = reset(jax.random.split(jax.random.PRNGKey(0), 2), params)
    _, teacher = reset(jax.random.split(jax.random.PRNGKey(1), 3), params)
    student, _ = play(student, jax.random.PRNGKey(2), 10)
    teacher, _ = play(teacher, jax.random.PRNGKey(3), 15)
    tree = {"env_state": student, "method_state": {"teacher": teacher, "other": np.zeros(2)}}
    host = host_state.HostState(env, sk.SkiingState)
    assert [p for p, _ in host.env_states(tree)] == [
        "['env_state']", "['method_state']['teacher']"]
    saved = host.capture(tree)
    _, want_s = play(student, jax.random.PRNGKey(4), 12)
    _, want_t = play(teacher, jax.random.PRNGKey(5), 12)
    # A fresh env (another pool, as after a restart) continues the same trajectories.
    env2 = envs.make("skiing")
    restored = host_state.HostState(env2, sk.SkiingState).restore(tree, saved)
    assert int(restored["env_state"].handle[0]) == env2.pool.handle
    _, got_s = play(restored["env_state"], jax.random.PRNGKey(4), 12)
    _, got_t = play(restored["method_state"]["teacher"], jax.random.PRNGKey(5), 12)
    np.testing.assert_array_equal(got_s, want_s)
    np.testing.assert_array_equal(got_t, want_t)
    env.close()
    env2.close()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("ski") / "run"
    state, _ = launch.train(tiny_skiing(out), progress=False)
    return state, out


@pytest.mark.slow
def test_crash_then_resume_equals_uninterrupted(tmp_path, monkeypatch, uninterrupted):
    full_state, full_dir = uninterrupted
    out = tmp_path / "run"
    cfg = tiny_skiing(out, checkpoint_every=2)
    # Crash after chunk 3: the checkpoint is chunk 2's, the emulators ran on to chunk 3's
    # end, so only the saved emulators can give back chunks 3 and 4 as they were.
    crash_after(monkeypatch, 3, RuntimeError("killed"))
    with pytest.raises(RuntimeError, match="killed"):
        launch.train(cfg)
    ckpts = out / "checkpoints"
    assert (ckpts / "LATEST").read_text() == "chunk_000002"
    assert (ckpts / "chunk_000002.host.npz").exists()
    monkeypatch.undo()
    logs = []
    state, _ = launch.train(cfg, resume=True, progress=False, log=logs.append)
    assert "emulators restored" in logs[-1]
    chex.assert_trees_all_equal(state.params, full_state.params)
    chex.assert_trees_all_equal(state.env_state.ram, full_state.env_state.ram)
    assert _rows(out) == _rows(full_dir)
    # Pruned with their checkpoints: host files only next to the kept ones.
    dirs = {p.name for p in ckpts.glob("chunk_*") if p.is_dir()}
    files = {p.name.split(".")[0] for p in ckpts.glob("chunk_*.host.npz")}
    assert files == dirs
    # A checkpoint without its emulators cannot resume, and says so.
    (ckpts / "chunk_000004.host.npz").unlink()
    with pytest.raises(runner.RunError, match="no host-state file"):
        launch.train(cfg, resume=True, progress=False)


def test_evaluate_reports_skiing_statistics(uninterrupted, tmp_path):
    _, out = uninterrupted
    result = evaluate.evaluate_run(out, episodes=3, task="source")
    agg = result["aggregate"]
    assert {"gates_passed_fraction", "falls", "native_return", "episode_return"} <= set(agg)
    assert 0.0 <= agg["gates_passed_fraction"] <= 1.0
    assert (out / "eval_source.json").exists() and result["trained_on"] == "target"


def test_evaluation_batches_stay_within_the_emulator_pool():
    env = envs.make("skiing", max_emulators=4)
    params = env.task("target")

    def policy(key, obs, mask):
        return jax.random.randint(key, obs.shape[:1], 0, 3)

    stats = evaluate.evaluate_policy(env, params, policy, jax.random.PRNGKey(0), 5,
                                     max_steps=20)
    assert stats["episode_return"].shape == (5,)
    assert env.pool.allocate_calls == 3  # 3 batches of 2 (half the pool), one dropped
    env.close()


def test_training_through_the_pipelined_rollout_is_deterministic(tmp_path):
    # The trainer's rollouts step Skiing as two half-batches in turn (the default where the
    # workers leave a core free): same key, same run; every emulator stepped once per step.
    cfg = tiny_skiing(tmp_path / "run")
    env = envs.make("skiing", num_workers=2, pipeline=True)
    try:
        trainer = make_train(env, cfg)
        init, chunk = jax.jit(trainer.init), jax.jit(trainer.run_chunk)

        def two_chunks():
            state = init(jax.random.PRNGKey(4))
            state, m1 = chunk(state)
            state, m2 = chunk(state)
            return state, jax.tree.map(np.asarray, (m1, m2))

        a, ma = two_chunks()
        b, mb = two_chunks()
        chex.assert_trees_all_equal(a.params, b.params)
        chex.assert_trees_all_equal(ma, mb)
        slots = np.asarray(a.env_state.slot).reshape(-1)
        assert not np.array_equal(slots, np.asarray(b.env_state.slot).reshape(-1))
        np.testing.assert_array_equal(env.pool.emulator_steps(slots),
                                      2 * cfg.ppo.rollout_length)
    finally:
        env.close()


@pytest.mark.slow
def test_ctrl_c_inside_the_emulators_callback_still_saves(tmp_path, monkeypatch, uninterrupted,
                                                          sigint_raises):
    # A Ctrl-C in the middle of a chunk (here from inside the emulators' callback, during
    # the first chunk) stops the run when the chunk ends, with that chunk saved: it is
    # neither thrown away nor surfaced as a JaxRuntimeError where the callback runs on
    # the main thread.
    import os
    import signal

    from envs import ale_pool

    full_state, full_dir = uninterrupted
    out = tmp_path / "run"
    cfg = tiny_skiing(out, checkpoint_every=10)
    calls = []
    collect = ale_pool.AlePool._collect

    def collect_then_ctrl_c(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 5:  # inside the first chunk's rollout
            os.kill(os.getpid(), signal.SIGINT)
        return collect(self, *args, **kwargs)

    monkeypatch.setattr(ale_pool.AlePool, "_collect", collect_then_ctrl_c)
    logs = []
    with pytest.raises(KeyboardInterrupt):
        launch.train(cfg, progress=False, log=logs.append)
    assert any("stopping when this chunk ends" in line for line in logs)
    assert (out / "checkpoints" / "LATEST").read_text() == "chunk_000001"
    monkeypatch.undo()
    state, _ = launch.train(cfg, resume=True, progress=False)
    chex.assert_trees_all_equal(state.params, full_state.params)
    assert _rows(out) == _rows(full_dir)
