"""Teaching methods end to end on tiny configs: the schedule, advice, ART's adaptation."""

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from artjax import config as C
from artjax import methods, ppo, presets
from artjax.paper import compare
from artjax.run import launch, runner, teachers
from artjax.train import UpdateFlags, make_train
from tests.artjax.helpers import tiny_config

pytestmark = pytest.mark.timeout(600)


def _rows(run_dir):
    return [json.loads(line) for line in open(run_dir / "metrics.jsonl")]


def tiny_art(out, teacher_dir, **run):
    """ART on the tiny navigation config: one adaptation, after update 2 (steps 256)."""
    small = tiny_config().ppo
    return tiny_config(
        out, method="art", teacher=str(teacher_dir),
        reward_model=C.RewardModelConfig(teacher_steps=512, buffer_size=1024, epochs=2,
                                         minibatch_size=64, hidden=(16,)),
        adapt=C.AdaptConfig(start=200, window=100, every=100, iterations=2, teacher_ppo=small),
        advice=C.AdviceConfig(iftp=0.8, adr=0.999, cutoff=10**6), **run,
    )


@pytest.fixture(scope="module")
def teacher_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("teachers")
    dirs = {}
    for task in ("source", "target"):
        cfg = tiny_config(root / task, task=task, seeds=1)
        launch.train(cfg, progress=False)
        dirs[task] = root / task
    return dirs


def test_adaptation_schedule_matches_the_authors_trigger():
    env = envs.make("usar")
    cfg = replace(presets.preset("usar"), method="art", total_steps=400_000, chunk_updates=5)
    trainer = make_train(env, cfg, _fake_teacher(env, cfg))
    # ILTF 5000 < batch 8192: every update in (100k, 130k) adapts: 106k, 115k, 123k (SPEC.md).
    assert [u * 8192 for u in trainer.adaptation_updates()] == [106_496, 114_688, 122_880]
    assert trainer.chunk_plan(2) == (
        (UpdateFlags(advise=True, record=True, adapt=False), 2),
        (UpdateFlags(advise=True, record=True, adapt=True), 3),
    )
    assert trainer.chunk_plan(3) == ((UpdateFlags(advise=True), 5),)  # D_S no longer kept
    nav = make_train(envs.make("navigation"),
                     replace(presets.preset("navigation"), method="art"),
                     _fake_teacher(envs.make("navigation"), presets.preset("navigation")))
    assert [u * 512 for u in nav.adaptation_updates()] == [40_960]  # once, as the authors


def test_advice_stops_at_the_cutoff_and_no_teacher_runs_after_it():
    env = envs.make("usar")
    cfg = replace(presets.preset("usar"), method="non_adaptive", total_steps=1_400_000)
    trainer = make_train(env, cfg, _fake_teacher(env, cfg))
    last_advising = max(u for u in range(1, trainer.total_updates + 1) if trainer.flags(u).advise)
    assert (last_advising - 1) * 8192 < 1_200_000 <= last_advising * 8192


def _fake_teacher(env, cfg):
    net = make_train(env, replace(cfg, method="no_advice")).network
    obs, state = env.reset(jax.random.PRNGKey(0), env.default_params)
    params = net.init(jax.random.PRNGKey(1), obs[None])
    return methods.Teacher(network=net, params=params, task=cfg.teacher_task)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["no_advice", "random", "non_adaptive", "ideal"])
def test_each_method_runs_end_to_end(method, teacher_dirs, tmp_path):
    teacher = "" if method in ("no_advice", "random") else str(
        teacher_dirs["target" if method == "ideal" else "source"])
    field = "ideal_teacher" if method == "ideal" else "teacher"
    cfg = tiny_config(tmp_path / method, method=method, **{field: teacher})
    launch.train(cfg, progress=False)
    rows = _rows(tmp_path / method)
    assert len(rows) == 2 * 8
    if method in ("non_adaptive", "ideal"):
        fractions = [r["advised_fraction"] for r in rows]
        assert all(0.5 < f < 1.0 for f in fractions[:2])  # p = 0.8 at the start
        assert json.loads((tmp_path / method / "config.json").read_text())[field] == teacher
    else:
        assert "advised_fraction" not in rows[0]


def test_ideal_rejects_a_source_teacher(teacher_dirs, tmp_path):
    cfg = tiny_config(tmp_path / "bad", method="ideal",
                      ideal_teacher=str(teacher_dirs["source"]))
    with pytest.raises(runner.RunError, match="ideal teacher must be trained"):
        launch.train(cfg, progress=False)
    assert not (tmp_path / "bad" / "metrics.jsonl").exists()


def test_iftp_one_without_decay_advises_every_step(teacher_dirs, tmp_path):
    cfg = tiny_config(tmp_path / "all", method="non_adaptive", teacher=str(teacher_dirs["source"]),
                      advice=C.AdviceConfig(iftp=1.0, adr=1.0, cutoff=10**9))
    launch.train(cfg, progress=False)
    rows = _rows(tmp_path / "all")
    assert len(rows) == 2 * 8
    assert all(r["advised_fraction"] == 1.0 and r["advice_prob"] == 1.0 for r in rows)


@pytest.mark.slow
def test_compare_art_and_no_advice_with_report(teacher_dirs, tmp_path):
    """ART fits its models and counts the teacher's steps apart; compare writes the
    figures and results.md, skips finished runs and refuses a changed config."""
    out = tmp_path / "cmp"
    base = tiny_art(out, teacher_dirs["source"], ideal_teacher=str(teacher_dirs["target"]))
    compare.run_methods(base, ["art", "no_advice"], out, log=lambda s: None)
    rows = _rows(out / "art")
    assert len(rows) == 16
    adapted = [r for r in rows if r["e_holdout_loss"] is not None]
    assert {r["update"] for r in adapted} == {2}  # the one adaptation
    teacher_batch = base.adapt.teacher_ppo.batch_size
    for r in rows:
        assert r["teacher_env_steps"] == (2 * teacher_batch if r["update"] >= 2 else 0)
        assert r["env_steps"] == r["update"] * base.ppo.batch_size  # the student's own count
        assert r["m_holdout_loss"] is not None and np.isfinite(r["m_holdout_loss"])
    timing = json.loads((out / "art" / "timing.json").read_text())
    assert timing["adaptations"] == 1

    compare.report(base, ["art", "no_advice"], out, episodes=16, log=lambda s: None)
    for name in ("fig3.png", "fig4.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = (out / "results.md").read_text()
    assert "| art |" in text and "| no_advice |" in text and "ART: reward models" in text
    logs = []
    compare.run_methods(base, ["art", "no_advice"], out, log=logs.append)
    assert logs and all("finished earlier" in line for line in logs)
    with pytest.raises(runner.RunError, match="different config"):
        compare.run_methods(replace(base, seeds=3), ["no_advice"], out, log=lambda s: None)


def test_art_chunks_trace_once_per_plan(teacher_dirs):
    env = envs.make("navigation")
    cfg = tiny_art("unused", teacher_dirs["source"], seeds=1)
    teacher = teachers.load_teacher(teacher_dirs["source"])
    trainer = make_train(env, cfg, teacher)
    plans = [trainer.chunk_plan(c) for c in range(trainer.num_chunks)]
    assert len(set(plans)) == 2  # (collect, adapt) then (advise) x 3
    compiled, traces = {}, {}
    state = trainer.init(jax.random.PRNGKey(0))
    for plan in plans:
        if plan not in compiled:

            def chunk(s, plan=plan):
                traces[plan] = traces.get(plan, 0) + 1  # runs only while tracing
                return trainer.run_chunk(s, None, plan)

            compiled[plan] = jax.jit(chunk)
        state, _ = compiled[plan](state)
    assert int(state.update) == 8
    assert traces == {p: 1 for p in set(plans)}


def _oracle_target_reward(obs, action):
    """Navigation's target reward without time decay, read off the observation: 1 for
    moving forward onto the goal cell."""
    obj = obs[..., 0].astype(jnp.int32)
    agent = obj == 10
    xs = jnp.arange(obj.shape[-2])[:, None]
    ys = jnp.arange(obj.shape[-1])[None, :]
    ax = jnp.sum(jnp.where(agent, xs, 0), axis=(-2, -1))
    ay = jnp.sum(jnp.where(agent, ys, 0), axis=(-2, -1))
    direction = jnp.sum(jnp.where(agent, obs[..., 2].astype(jnp.int32), 0), axis=(-2, -1))
    dx = jnp.array([1, 0, -1, 0])[direction]
    dy = jnp.array([0, 1, 0, -1])[direction]
    front = obj[jnp.arange(obj.shape[0]), ax + dx, ay + dy]
    return ((action == 2) & (front == 8)).astype(jnp.float32)


def test_with_exact_error_model_the_teacher_sees_the_target_reward(teacher_dirs):
    """E forced to the exact difference r_target - M: the reward the adapting teacher
    optimises equals the env's target reward on every (s, a) it visits."""
    env = envs.make("navigation")
    target = env.task("target").replace(time_decay=jnp.float32(0.0))
    cfg = tiny_art("unused", teacher_dirs["source"], seeds=1)
    teacher = teachers.load_teacher(teacher_dirs["source"])
    trainer = make_train(env, cfg, teacher)
    art = trainer.method

    class ExactError(methods.ART):
        def error(self, mstate, obs, action):
            m = self.reward_net.apply(mstate.m_params, obs, action)
            return _oracle_target_reward(obs, action) - m

    exact = ExactError(env, cfg, teacher, env.task("source"))
    mstate = art.init(jax.random.PRNGKey(0), target)
    policy = exact._teacher_policy(mstate.params)
    args = (env, target, policy, None, mstate.env_state, mstate.obs, mstate.mask,
            jax.random.PRNGKey(1), 400)
    _, true_traj = ppo.rollout(*args)
    _, model_traj = ppo.rollout(*args, reward_fn=exact.reward_fn(mstate))
    assert float(true_traj.reward.sum()) >= 3  # the teacher reaches the goal now and then
    np.testing.assert_allclose(model_traj.reward, true_traj.reward, atol=1e-5)
    # and M alone (E = 0 at init) does not: it learned the source goal
    _, m_traj = ppo.rollout(*args, reward_fn=art.reward_fn(mstate))
    assert float(jnp.abs(m_traj.reward - true_traj.reward).max()) > 0.3


def test_binarized_targets_are_event_indicators():
    env = envs.make("navigation")
    cfg = replace(presets.preset("navigation"), method="art")
    teacher = _fake_teacher(env, cfg)
    r = jnp.array([0.0, 0.3, -1.0, 1.2])
    plain = methods.ART(env, cfg, teacher, env.task("source"))
    np.testing.assert_array_equal(plain._targets(r), r)
    binary = methods.ART(env, replace(cfg, reward_model=replace(cfg.reward_model, binarize=True)),
                         teacher, env.task("source"))
    np.testing.assert_array_equal(binary._targets(r), [0.0, 1.0, 0.0, 1.0])


def test_the_random_baseline_is_the_no_advice_run_trained_once(tmp_path):
    """`random` (a randomly initialised student, no advice) is the no-advice trainer with
    the same seeds: in a compare directory it links to `no_advice/` instead of training
    the same run twice."""
    out = tmp_path / "cmp"
    base = tiny_config(out)
    logs = []
    compare.run_methods(base, ["random"], out, log=logs.append)
    assert (out / "random").is_symlink() and teachers.is_complete(out / "no_advice")
    alone = tiny_config(tmp_path / "random_alone", method="random")
    launch.train(alone, progress=False)
    assert _rows(out / "random") == [
        {**r, "method": "no_advice"} if "method" in r else r
        for r in _rows(tmp_path / "random_alone")]
    logs.clear()
    compare.run_methods(base, ["no_advice", "random"], out, log=logs.append)
    assert logs and all("finished earlier" in line or "no_advice run" in line
                        for line in logs), logs
    (out / "random").unlink()
    (out / "random").mkdir()
    with pytest.raises(runner.RunError, match="not a link"):
        compare.run_methods(base, ["random"], out, log=lambda s: None)


def _flat(fn):
    """`fn(obs, action)` for one batch axis, applied over any leading axes."""
    def apply(obs, action):
        lead = action.shape
        out = fn(obs.reshape((-1, *obs.shape[len(lead):])), action.reshape(-1))
        return out.reshape(lead)
    return apply


def test_diagnostics_find_no_spurious_reward_with_an_exact_error_model(teacher_dirs):
    """E forced to the exact difference r_target - M: the adapted reward is the true one,
    so its return is the true return and nothing of it is spurious (M's and E's parts
    cancel); with E = 0 the source M's reward on the target task is spurious; the teacher
    itself is 0 KL from the original, a perturbed one is not; `adapt` reports the
    diagnostics of the same evaluation."""
    env = envs.make("navigation")
    target = env.task("target").replace(time_decay=jnp.float32(0.0))
    base = tiny_art("unused", teacher_dirs["source"], seeds=1)
    cfg = replace(base, adapt=replace(base.adapt, eval_episodes=16))
    teacher = teachers.load_teacher(teacher_dirs["source"])
    oracle = _flat(_oracle_target_reward)

    class ExactError(methods.ART):
        def error(self, mstate, obs, action):
            return oracle(obs, action) - self.model(mstate, obs, action)

    exact = ExactError(env, cfg, teacher, env.task("source"))
    plain = methods.ART(env, cfg, teacher, env.task("source"))
    mstate = plain.init(jax.random.PRNGKey(0), target)
    key = jax.random.PRNGKey(3)
    d = jax.jit(exact.diagnose)(mstate, mstate.params, target, key)
    assert float(d["true_return"]) > 0  # the source teacher reaches the target goal at times
    np.testing.assert_allclose(d["teacher_adapted_return"], d["true_return"], atol=1e-5)
    assert abs(float(d["spurious_reward"])) < 1e-5 and float(d["spurious_steps"]) == 0
    np.testing.assert_allclose(d["spurious_reward_m"], -d["spurious_reward_e"], atol=1e-4)
    assert abs(float(d["teacher_kl_from_start"])) < 1e-6
    m_only = jax.jit(plain.diagnose)(mstate, mstate.params, target, key)
    np.testing.assert_allclose(m_only["true_return"], d["true_return"])  # the same episodes
    assert float(m_only["spurious_reward_e"]) == 0.0
    np.testing.assert_allclose(m_only["spurious_reward"], m_only["spurious_reward_m"], atol=1e-5)
    assert float(m_only["spurious_steps"]) > 0 and abs(float(m_only["spurious_reward"])) > 1e-3
    noisy = jax.tree.map(lambda p: p + 0.5 * jax.random.normal(jax.random.PRNGKey(4), p.shape),
                         mstate.params)
    assert float(jax.jit(plain.diagnose)(mstate, noisy, target, key)[
        "teacher_kl_from_start"]) > 1e-3
    adapted, metrics = jax.jit(plain.adapt)(mstate, key, target)
    before = jax.jit(plain.diagnose)(mstate, mstate.params, target, jax.random.split(key)[0])
    np.testing.assert_allclose(metrics["teacher_target_return_before"], before["true_return"])
    assert set(methods.DIAGNOSTICS) <= set(metrics)
    assert methods.DIAGNOSTICS and all(np.isfinite(float(metrics[k]))
                                       for k in methods.DIAGNOSTICS)


def test_the_adaptation_time_limit_ends_the_teachers_episodes_there():
    env = envs.make("navigation")
    cfg = replace(presets.preset("navigation"), method="art")
    cfg = replace(cfg, adapt=replace(cfg.adapt, time_limit=7))
    art = methods.ART(env, cfg, _fake_teacher(env, cfg), env.task("source"))
    target = env.task("target")
    params = art.adaptation_params(target)
    assert int(params.max_steps) == 7 and int(target.max_steps) == 100
    mstate = art.init(jax.random.PRNGKey(0), target)
    _, traj = ppo.rollout(env, params, art._teacher_policy(mstate.params), None,
                          mstate.env_state, mstate.obs, mstate.mask, jax.random.PRNGKey(1), 30)
    lengths = np.asarray(traj.episode_length)[np.asarray(traj.episode_done)]
    assert lengths.size and lengths.max() == 7  # a random teacher: most episodes time out
    unlimited = methods.ART(env, replace(cfg, adapt=replace(cfg.adapt, time_limit=0)),
                            _fake_teacher(env, cfg), env.task("source"))
    assert int(unlimited.adaptation_params(target).max_steps) == 100
