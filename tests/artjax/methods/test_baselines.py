"""The transfer baselines (finetune, kickstarting, distill_reward, iaa) and art_joint on
tiny configs: each does what its paper says, checked on its defining property."""

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from artjax import advising, methods, ppo, reward_model
from artjax import config as C
from artjax.nn.networks import ActorCritic
from artjax.run import launch
from artjax.train import make_train
from tests.artjax.helpers import tiny_config

pytestmark = pytest.mark.timeout(600)


def _teacher(env, cfg, head_scale=1.0, seed=1):
    """A random teacher; `head_scale` sharpens its policy (a peaked, non-uniform pi_T)."""
    net = make_train(env, replace(cfg, method="no_advice")).network
    obs, state = env.reset(jax.random.PRNGKey(0), env.default_params)
    params = net.init(jax.random.PRNGKey(seed), obs[None])
    actor = params["params"]["actor"]
    last = sorted(actor, key=lambda n: int(n.split("_")[1]))[-1]
    actor[last]["kernel"] = actor[last]["kernel"] * head_scale
    return methods.Teacher(network=net, params=params, task=cfg.teacher_task)


def _trainer(method, head_scale=1.0, **run):
    env = envs.make("navigation")
    cfg = tiny_config(method=method, seeds=1, **run)
    return env, cfg, make_train(env, cfg, _teacher(env, cfg, head_scale))


def test_every_new_method_is_known_to_the_config():
    for m in ("finetune", "kickstarting", "distill_reward", "iaa", "art_joint"):
        assert m in C.METHODS and m in C.TEACHER_METHODS
    with pytest.raises(C.ConfigError, match="kickstart.schedule"):
        tiny_config(kickstart=C.KickstartConfig(schedule="cosine"))
    with pytest.raises(C.ConfigError, match="iaa.tau"):
        tiny_config(iaa=C.IAAConfig(tau=-1.0))


def test_finetune_starts_from_the_teachers_weights():
    env, cfg, trainer = _trainer("finetune")
    state = trainer.init(jax.random.PRNGKey(3))
    teacher = trainer.method.teacher.params
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(teacher), strict=True):
        np.testing.assert_array_equal(a, b)
    # ...and then trains: the first update moves them.
    state, _ = trainer.update(state)
    moved = [not np.array_equal(a, b) for a, b in
             zip(jax.tree.leaves(state.params), jax.tree.leaves(teacher), strict=True)]
    assert any(moved)


def test_finetune_refuses_a_teacher_with_another_network():
    env = envs.make("navigation")
    cfg = tiny_config(method="finetune")
    other = replace(cfg, ppo=replace(cfg.ppo, network=C.NetworkConfig(kind="objects",
                                                                      hidden=(8,))))
    with pytest.raises(C.ConfigError, match="ppo.network"):
        make_train(env, cfg, _teacher(env, other))


def _kl_teacher_student(trainer, state):
    """Mean KL(pi_T || pi_S) over 512 fixed states (random resets), not the 8 current
    env states, whose few samples make the measure jump from update to update."""
    teacher = trainer.method.teacher
    env = trainer.env
    obs, st = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(jax.random.PRNGKey(99), 512), env.default_params)
    mask = jax.vmap(env.action_mask, in_axes=(0, None))(st, env.default_params)
    t_logits, _ = teacher.network.apply(teacher.params, obs, mask)
    s_logits, _ = trainer.network.apply(state.params, obs, mask)
    lt, ls = jax.nn.log_softmax(t_logits), jax.nn.log_softmax(s_logits)
    return float(jnp.mean(jnp.sum(jnp.exp(lt) * (lt - ls), axis=-1)))


def test_kickstarting_with_a_large_lambda_drives_the_student_to_the_teacher():
    kick = C.KickstartConfig(lambda_0=50.0, schedule="linear", steps=10**9)
    ppo_cfg = replace(tiny_config().ppo, lr=3e-3)
    env, cfg, trainer = _trainer("kickstarting", head_scale=300.0, kickstart=kick, ppo=ppo_cfg)
    state = trainer.init(jax.random.PRNGKey(0))
    before = _kl_teacher_student(trainer, state)
    update = jax.jit(lambda s: trainer.update(s, flags=trainer.flags(1)))
    for _ in range(30):
        state, metrics = update(state)
    after = _kl_teacher_student(trainer, state)
    assert before > 0.5  # a peaked teacher, a near-uniform student
    assert after < 0.5 * before
    assert float(metrics["kick_lambda"]) == pytest.approx(50.0, rel=1e-3)
    assert np.isfinite(float(metrics["kick_ce"]))
    # The control: the same updates with lambda_0 = 0 leave the student far from it.
    off = make_train(env, replace(cfg, kickstart=replace(kick, lambda_0=0.0)),
                     trainer.method.teacher)
    state = off.init(jax.random.PRNGKey(0))
    update = jax.jit(lambda s: off.update(s, flags=off.flags(1)))
    for _ in range(30):
        state, _ = update(state)
    assert _kl_teacher_student(off, state) > 0.8 * before


def test_kickstarting_lambda_schedules():
    env = envs.make("navigation")
    lin = tiny_config(method="kickstarting", advice=replace(tiny_config().advice, cutoff=800),
                      kickstart=C.KickstartConfig(lambda_0=2.0, schedule="linear", steps=0))
    k = make_train(env, lin, _teacher(env, lin)).method
    np.testing.assert_allclose([float(k.lambda_k(t)) for t in (0, 400, 800, 1600)],
                               [2.0, 1.0, 0.0, 0.0], atol=1e-6)
    exp = replace(lin, kickstart=C.KickstartConfig(lambda_0=2.0, schedule="exponential",
                                                   steps=200))
    k = make_train(env, exp, _teacher(env, exp)).method
    np.testing.assert_allclose([float(k.lambda_k(t)) for t in (0, 200, 400, 800)],
                               [2.0, 1.0, 0.5, 0.0], atol=1e-6)
    # The extra term is compiled into the updates that start before the cut-off only.
    trainer = make_train(env, lin, _teacher(env, lin))
    b = lin.ppo.batch_size  # 128: updates 1..7 start before step 800
    assert [trainer.flags(u).advise for u in (1, 7, 8)] == [True, True, False]
    state = trainer.init(jax.random.PRNGKey(0))
    _, m = trainer.update(state, flags=trainer.flags(8))
    assert float(m["kick_lambda"]) == 0.0 and np.isnan(float(m["kick_ce"]))
    assert b == 128


def test_distill_reward_is_potential_based_along_episodes():
    env, cfg, trainer = _trainer("distill_reward", head_scale=5.0,
                                 distill=C.DistillConfig(scale=3.0, samples=512))
    method = trainer.method
    params = env.default_params
    mstate = method.init(jax.random.PRNGKey(0), params)
    state = trainer.init(jax.random.PRNGKey(1))
    # Its normaliser: Phi = c V_T, c making the RMS of Phi over the states the teacher
    # visits in the student's env (init's draw: its key, ceil(512 / 8) steps of 8 envs)
    # equal to `scale`, 3. Those states redrawn here, V_T read off the teacher's network.
    teacher = method.teacher
    n = cfg.ppo.num_envs
    k_reset, k_roll = jax.random.split(jax.random.PRNGKey(0))
    obs0, st0 = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n), params)
    mask0 = jax.vmap(env.action_mask, in_axes=(0, None))(st0, params)
    _, visited = ppo.rollout(env, params,
                             lambda o, m: teacher.network.apply(teacher.params, o, m)[0], None,
                             st0, obs0, mask0, k_roll, -(-512 // n))
    flat = visited.obs.reshape(-1, *visited.obs.shape[2:])
    assert flat.shape[0] == 512
    v_t = np.asarray(teacher.network.apply(teacher.params, flat, method=ActorCritic.value))
    assert np.sqrt(np.mean(v_t ** 2)) > 0 and float(mstate.scale) != pytest.approx(1.0)
    phi_t = np.asarray(method.potential(mstate, flat))
    np.testing.assert_allclose(phi_t, float(mstate.scale) * v_t, rtol=1e-6)
    assert np.sqrt(np.mean(phi_t.astype(np.float64) ** 2)) == pytest.approx(3.0, rel=1e-4)

    def policy(obs, mask):
        return trainer.network.apply(state.params, obs, mask)[0]

    args = (env, params, policy, None, state.env_state, state.obs, state.mask,
            jax.random.PRNGKey(2), 200)
    _, plain = ppo.rollout(*args)
    _, shaped = ppo.rollout(*args, reward_fn=method.student_reward_fn(mstate))
    np.testing.assert_array_equal(plain.action, shaped.action)  # shaping changes no action
    shaping = np.asarray(shaped.reward - plain.reward)
    phi = np.asarray(method.potential(mstate, shaped.obs.reshape(-1, *shaped.obs.shape[2:])))
    phi = phi.reshape(shaped.reward.shape)
    gamma = cfg.ppo.gamma
    done = np.asarray(plain.episode_done)
    checked_mid = checked_end = 0
    for e in range(done.shape[1]):
        ends = np.flatnonzero(done[:, e])
        start = 0
        for end in ends:
            # Inside an episode the shaping telescopes over the stored observations...
            if end > start:
                disc = gamma ** np.arange(end - start)
                total = np.sum(disc * shaping[start:end, e])
                expect = gamma ** (end - start) * phi[end, e] - phi[start, e]
                np.testing.assert_allclose(total, expect, rtol=1e-4, atol=1e-4)
                checked_mid += 1
            # ...and at a termination Phi(terminal) = 0, never Phi of the reset state.
            if plain.terminated[end, e]:
                np.testing.assert_allclose(shaping[end, e], -phi[end, e], rtol=1e-5, atol=1e-6)
                checked_end += 1
            start = end + 1
    assert checked_mid > 0 and checked_end > 0


def test_iaa_advises_only_where_the_gate_is_open():
    # The gate as mix_actions applies it: never advised where closed, p where open.
    n = 20_000
    key = jax.random.PRNGKey(0)
    logits = jnp.zeros((n, 4))
    action = jnp.zeros((n,), jnp.int32)
    gate = jax.random.bernoulli(jax.random.PRNGKey(1), 0.5, (n,))
    cfg = C.AdviceConfig()
    adv = advising.mix_actions(key, jnp.float32(0.3), logits, action, logits, cfg, gate=gate,
                               log_prob="teacher")
    advised, gate = np.asarray(adv.advised), np.asarray(gate)
    assert not advised[~gate].any()
    # p = 0.3 on the ~10000 open states: within 4 standard errors, 4 sqrt(0.3 x 0.7 / n).
    assert gate.sum() > 9000
    assert advised[gate].mean() == pytest.approx(0.3, abs=4 * np.sqrt(0.21 / gate.sum()))
    # Advised steps carry the teacher's log-probability (the ratio pi_S / pi_T).
    np.testing.assert_allclose(np.asarray(adv.log_prob)[advised], np.log(0.25), rtol=1e-5)


def test_iaa_gate_follows_the_value_gap_in_training():
    advice = C.AdviceConfig(iftp=0.6, adr=1.0, cutoff=10**9)
    env, cfg, trainer = _trainer("iaa", advice=advice, iaa=C.IAAConfig(tau=0.0))
    state = trainer.init(jax.random.PRNGKey(0))
    flags = trainer.flags(1)
    assert flags.advise and flags.record
    # V_tgt starts as V_src: the gap is 0 <= tau everywhere, so it advises with p. A coin
    # per step of the 8 x 16 = 128: within 4 standard errors, 4 sqrt(0.6 x 0.4 / 128) = 0.17.
    tol = 4 * np.sqrt(0.6 * 0.4 / cfg.ppo.batch_size)
    _, m = trainer.update(state, flags=flags)
    assert float(m["advised_fraction"]) == pytest.approx(0.6, abs=tol)
    # A V_tgt that differs everywhere closes the gate at tau = 0: no advice at all.
    ms = state.method_state
    shifted = jax.tree.map(lambda x: x, ms.v_params)
    critic = shifted["params"]["critic"]
    last = sorted(critic, key=lambda n: int(n.split("_")[1]))[-1]
    critic[last]["bias"] = critic[last]["bias"] + 1.0
    closed = state.replace(method_state=ms.replace(v_params=shifted))
    _, m = trainer.update(closed, flags=flags)
    assert float(m["advised_fraction"]) == 0.0
    # ...and a wide tau opens it again.
    wide = make_train(env, replace(cfg, iaa=C.IAAConfig(tau=10.0)), trainer.method.teacher)
    _, m = wide.update(closed, flags=flags)
    assert float(m["advised_fraction"]) == pytest.approx(0.6, abs=tol)


def test_iaa_fits_the_critic_copy_and_freezes_the_actor():
    env, cfg, trainer = _trainer("iaa", iaa=C.IAAConfig(tau=0.1, lr=1e-2, epochs=4))
    state = trainer.init(jax.random.PRNGKey(0))
    update = jax.jit(lambda s: trainer.update(s, flags=trainer.flags(1)))
    losses = []
    for _ in range(5):
        state, m = update(state)
        losses.append(float(m["iaa_value_loss"]))
    # It fits: on one batch of the student's, V_tgt's squared error to that batch's own
    # lambda-returns (the targets `record` fits to, from V_tgt before the fit) falls.
    method = trainer.method
    policy = trainer.network.apply
    ms = state.method_state
    _, traj = ppo.rollout(env, env.default_params,
                          lambda o, m: policy(state.params, o, m)[0], None, state.env_state,
                          state.obs, state.mask, jax.random.PRNGKey(5), cfg.ppo.rollout_length)
    flat = traj.obs.reshape(-1, *traj.obs.shape[2:])
    last_obs = state.obs  # the batch's bootstrap observations: any fixed ones do here
    values = method._v(ms.v_params, flat).reshape(traj.reward.shape)
    _, returns = ppo.gae(traj.reward, values, traj.terminated, traj.truncated, values,
                         method._v(ms.v_params, last_obs), cfg.ppo.gamma, cfg.ppo.gae_lambda)
    returns = np.asarray(returns).reshape(-1)

    def error(v_params):
        return float(np.mean((np.asarray(method._v(v_params, flat)) - returns) ** 2))

    fitted = jax.jit(method.record)(ms, traj, last_obs)
    assert float(fitted.value_loss) == pytest.approx(error(ms.v_params), rel=1e-4)
    assert error(fitted.v_params) < 0.7 * error(ms.v_params), (error(ms.v_params),
                                                               error(fitted.v_params))
    v = state.method_state.v_params["params"]
    t = trainer.method.teacher.params["params"]
    for a, b in zip(jax.tree.leaves(v["actor"]), jax.tree.leaves(t["actor"]), strict=True):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, b) for a, b in
               zip(jax.tree.leaves(v["critic"]), jax.tree.leaves(t["critic"]), strict=True))
    assert all(np.isfinite(losses))


def test_art_joint_fits_one_model_on_both_datasets():
    env = envs.make("navigation")
    small = tiny_config().ppo
    cfg = tiny_config(
        method="art_joint", seeds=1,
        reward_model=C.RewardModelConfig(teacher_steps=512, buffer_size=1024, epochs=2,
                                         minibatch_size=64, hidden=(16,)),
        adapt=C.AdaptConfig(start=200, window=100, every=100, iterations=2, teacher_ppo=small),
        advice=C.AdviceConfig(iftp=0.8, adr=0.999, cutoff=10**6),
    )
    trainer = make_train(env, cfg, _teacher(env, cfg))
    method = trainer.method
    assert isinstance(method, methods.ARTJoint)
    state = trainer.init(jax.random.PRNGKey(0))
    d_t = state.method_state.d_t
    assert d_t.reward.shape == (512,)
    state, _ = trainer.update(state, flags=trainer.flags(1))  # records one batch of D_S
    data, valid = method.joint_samples(state.method_state)
    assert data.reward.shape == (512 + 1024,)
    assert int(valid.sum()) == 512 + cfg.ppo.batch_size
    np.testing.assert_array_equal(data.reward[:512], d_t.reward)
    buf = reward_model.buffer_samples(state.method_state.buffer)
    np.testing.assert_array_equal(data.reward[512:], buf.reward)
    ms, metrics = method.adapt(state.method_state, jax.random.PRNGKey(1), env.default_params)
    # E stays exactly 0; M itself was refitted.
    e = method.error(ms, data.obs[:64], data.action[:64])
    np.testing.assert_array_equal(e, 0.0)
    assert any(not np.array_equal(a, b) for a, b in zip(
        jax.tree.leaves(ms.m_params), jax.tree.leaves(state.method_state.m_params), strict=True))
    assert np.isfinite(float(metrics["m_on_student_loss"]))


@pytest.fixture(scope="module")
def source_teacher(tmp_path_factory):
    root = tmp_path_factory.mktemp("teachers")
    cfg = tiny_config(root / "source", task="source", seeds=1)
    launch.train(cfg, progress=False)
    return root / "source"


@pytest.mark.slow
@pytest.mark.parametrize("method", ["finetune", "kickstarting", "distill_reward", "iaa",
                                    "art_joint"])
def test_each_baseline_runs_end_to_end(method, source_teacher, tmp_path):
    extra = {}
    if method == "art_joint":
        small = tiny_config().ppo
        extra = dict(
            reward_model=C.RewardModelConfig(teacher_steps=512, buffer_size=1024, epochs=2,
                                             minibatch_size=64, hidden=(16,)),
            adapt=C.AdaptConfig(start=200, window=100, every=100, iterations=2,
                                teacher_ppo=small),
        )
    cfg = tiny_config(tmp_path / method, method=method, teacher=str(source_teacher), **extra)
    launch.train(cfg, progress=False)
    rows = [json.loads(line) for line in open(tmp_path / method / "metrics.jsonl")]
    assert len(rows) == 2 * 8
    assert all(np.isfinite(r["total_loss"]) for r in rows)
    if method in C.ADVISING_METHODS:
        assert "advised_fraction" in rows[0]
    else:
        assert "advised_fraction" not in rows[0]
    if method == "art_joint":
        assert any(r["e_holdout_loss"] is not None for r in rows)
