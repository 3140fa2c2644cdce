"""PPO pieces: GAE against a hand computation, schedules, the KL rule, masked sampling."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

import envs
from artjax import config as C
from artjax import ppo, presets
from artjax.nn.networks import ActorCritic
from artjax.train import make_train


def test_gae_with_a_truncation_and_a_termination():
    g, lam = 0.9, 0.5
    # One env, 5 steps: step 1 is truncated (bootstrap V(final) = 2.0), step 3 terminates.
    r = np.array([1.0, 0.0, 2.0, 1.0, 0.5])
    v = np.array([0.5, 1.0, 0.2, 0.3, 0.4])
    term = np.array([0, 0, 0, 1, 0], bool)
    trunc = np.array([0, 1, 0, 0, 0], bool)
    boot = np.array([0, 2.0, 0, 0, 0])
    last = 0.7
    # By hand, backwards.
    d4 = 0.5 + g * last - 0.4
    a4 = d4
    d3 = 1.0 + 0 - 0.3  # terminated: no bootstrap
    a3 = d3  # trace cut
    d2 = 2.0 + g * 0.3 - 0.2
    a2 = d2 + g * lam * a3
    d1 = 0.0 + g * 2.0 - 1.0  # truncated: bootstrap from V(final_obs)
    a1 = d1  # trace cut
    d0 = 1.0 + g * 1.0 - 0.5
    a0 = d0 + g * lam * a1
    expect = np.array([a0, a1, a2, a3, a4])
    adv, ret = ppo.gae(*(jnp.asarray(x)[:, None] for x in (r, v, term, trunc, boot)),
                       jnp.array([last]), g, lam)
    np.testing.assert_allclose(np.asarray(adv)[:, 0], expect, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ret)[:, 0], expect + v, rtol=1e-6)


def test_piecewise_schedule():
    s = ((0, 1.0), (100, 0.0), (200, 0.5))
    vals = [float(ppo.piecewise(s, 9.0, t)) for t in (0, 50, 100, 150, 400)]
    np.testing.assert_allclose(vals, [1.0, 0.5, 0.0, 0.25, 0.5])
    assert float(ppo.piecewise((), 9.0, 5)) == 9.0


def test_kl_coefficient_rule():
    cfg = C.PPOConfig(kl_target=0.01)
    assert float(ppo.adapt_kl_coeff(0.5, 0.03, cfg)) == 0.75
    assert float(ppo.adapt_kl_coeff(0.5, 0.001, cfg)) == 0.25
    assert float(ppo.adapt_kl_coeff(0.5, 0.01, cfg)) == 0.5


def _mlp_learner(env, num_envs, length, seed):
    """A USAR trainer with a small MLP, its initial state and its `policy` / `value_fn`."""
    cfg = presets.preset("usar")
    cfg = replace(cfg, ppo=replace(cfg.ppo, num_envs=num_envs, rollout_length=length,
                                   network=C.NetworkConfig(kind="mlp", hidden=(16,))))
    trainer = make_train(env, cfg)
    state = trainer.init(jax.random.PRNGKey(seed))
    net = trainer.network

    def policy(obs, mask):
        return net.apply(state.params, obs, mask)[0]

    def value_fn(obs):
        return net.apply(state.params, obs, method=type(net).value)

    return state, policy, value_fn


def test_masked_actions_are_never_sampled():
    env = envs.make("usar")
    state, policy, value_fn = _mlp_learner(env, 32, 64, seed=0)
    _, traj = jax.jit(lambda s: ppo.rollout(
        env, env.default_params, policy, value_fn, s.env_state, s.obs, s.mask, s.key, 400))(state)
    legal = np.take_along_axis(np.asarray(traj.mask), np.asarray(traj.action)[..., None], -1)
    assert legal.all()
    assert np.asarray(traj.mask)[..., 5].any(), "some states face rubble"
    probs = jax.nn.softmax(traj.logits)
    assert float(jnp.max(jnp.where(traj.mask, 0.0, probs))) == 0.0


def test_rollout_values_equal_the_critic_on_each_step():
    # The critic runs after the loop (blocks of steps; V(final_obs) on truncated entries
    # only, `num_envs` at a time): the same values as evaluating it step by step. With a
    # 4-step time limit every env truncates several times in 30 steps, so the truncated
    # entries take several blocks of the while loop.
    env = envs.make("usar")
    n, steps = 6, 30
    p = env.default_params.replace(max_steps=jnp.int32(4))
    state, policy, value_fn = _mlp_learner(env, n, steps, seed=5)
    traj = jax.jit(lambda s: ppo.rollout(
        env, p, policy, value_fn, s.env_state, s.obs, s.mask, s.key, steps))(state)[1]
    assert int(traj.truncated.sum()) > 2 * n  # more truncations than one block holds

    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    st, obs, mask = state.env_state, state.obs, state.mask
    values, boot, actions = [], [], []
    for k in jax.random.split(state.key, steps):
        k_act, k_env, _ = jax.random.split(k, 3)
        a = jax.random.categorical(k_act, policy(obs, mask))
        values.append(value_fn(obs))
        obs, st, _, _, trunc, info = step(jax.random.split(k_env, n), st, a, p)
        boot.append(jnp.where(trunc, value_fn(info["final_obs"]), 0.0))
        actions.append(a)
        mask = info["action_mask"]
    np.testing.assert_array_equal(np.asarray(traj.action), np.stack(actions))
    np.testing.assert_allclose(traj.value, np.stack(values), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(traj.bootstrap_value, np.stack(boot), rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(traj.bootstrap_value).min()) == 0.0  # untruncated entries
    assert float(jnp.abs(jnp.where(traj.truncated, traj.bootstrap_value, 0)).max()) > 0

    # without a value_fn the rollout only collects: values stay 0
    bare = jax.jit(lambda s: ppo.rollout(
        env, p, policy, None, s.env_state, s.obs, s.mask, s.key, steps))(state)[1]
    np.testing.assert_array_equal(np.asarray(bare.action), np.stack(actions))
    assert float(jnp.abs(bare.value).max()) == 0.0 == float(jnp.abs(bare.bootstrap_value).max())


def test_pipelined_rollout_is_two_half_batches_stepped_in_turn():
    # A pure JAX env computes the same through the pipelined rollout as half-batch steps
    # in a plain loop with the pipelined key layout (the step key split into A's and B's):
    # what it adds is only the order, which matters for host-backed envs (Skiing).
    env = envs.make("usar")
    n, steps = 5, 12  # odd: halves of 3 and 2
    state, policy, value_fn = _mlp_learner(env, n, steps, seed=3)
    p = env.default_params

    (end_state, end_obs, end_mask), traj = jax.jit(lambda s: ppo.rollout(
        env, p, policy, value_fn, s.env_state, s.obs, s.mask, s.key, steps,
        pipelined=True))(state)
    plain = jax.jit(lambda s: ppo.rollout(
        env, p, policy, value_fn, s.env_state, s.obs, s.mask, s.key, steps))(state)[1]
    assert not np.array_equal(np.asarray(traj.action), np.asarray(plain.action))

    keys = jax.vmap(jax.random.split)(jax.random.split(state.key, steps))
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    halves = [(0, 3), (3, 5)]
    carry = [(jax.tree.map(lambda x, lo=lo, hi=hi: x[lo:hi], state.env_state),
              state.obs[lo:hi], state.mask[lo:hi]) for lo, hi in halves]
    actions = np.zeros((steps, n), np.int32)
    rewards = np.zeros((steps, n), np.float32)
    for t in range(steps):
        for h, (lo, hi) in enumerate(halves):
            st, obs, mask = carry[h]
            k_act, k_env, _ = jax.random.split(keys[t, h], 3)
            logits = policy(obs, mask)
            a = jax.random.categorical(k_act, logits)
            obs2, st2, r, _, _, info = step(jax.random.split(k_env, hi - lo), st, a, p)
            actions[t, lo:hi], rewards[t, lo:hi] = a, r
            carry[h] = (st2, obs2, info["action_mask"])
    np.testing.assert_array_equal(np.asarray(traj.action), actions)
    np.testing.assert_array_equal(np.asarray(traj.reward), rewards)
    np.testing.assert_array_equal(np.asarray(end_obs),
                                  np.concatenate([carry[0][1], carry[1][1]]))
    np.testing.assert_array_equal(np.asarray(end_mask),
                                  np.concatenate([carry[0][2], carry[1][2]]))
    assert traj.obs.shape[:2] == (steps, n)


def test_shuffled_indices_are_permutations_with_uniform_positions():
    for n in (1, 7, 1000, 8192, 9000):  # packed single-word sorts up to 8192, argsort above
        perm = np.asarray(ppo.shuffled_indices(jax.random.PRNGKey(n), n))
        assert perm.dtype == np.int32 and sorted(perm.tolist()) == list(range(n))
    a = ppo.shuffled_indices(jax.random.PRNGKey(3), 8192)
    assert np.array_equal(a, ppo.shuffled_indices(jax.random.PRNGKey(3), 8192))
    assert not np.array_equal(a, ppo.shuffled_indices(jax.random.PRNGKey(4), 8192))
    # where sample 0 and the last sample land, over many keys: uniform over the positions
    # (a chi-square test on 8 bins; the critical value at p = 0.001 for 7 dof is 24.3)
    n, draws = 1000, 4000
    perms = jax.vmap(lambda k: ppo.shuffled_indices(k, n))(
        jax.random.split(jax.random.PRNGKey(0), draws))
    for sample in (0, n - 1):
        where = np.argmax(np.asarray(perms) == sample, axis=1)
        counts = np.bincount(where * 8 // n, minlength=8)
        chi2 = ((counts - draws / 8) ** 2 / (draws / 8)).sum()
        assert chi2 < 24.3, (sample, counts)
    # two given samples share a 256-sample minibatch of 8192 about 255/8191 of the time
    perms = jax.vmap(lambda k: ppo.shuffled_indices(k, 8192))(
        jax.random.split(jax.random.PRNGKey(1), 2000))
    where = np.argsort(np.asarray(perms), axis=1)[:, :2] // 256  # samples 0 and 1
    share = np.mean(where[:, 0] == where[:, 1])
    assert abs(share - 255 / 8191) < 4 * np.sqrt(0.03 * 0.97 / 2000), share


def _small_batch(env, n, steps, seed):
    """A flattened PPO batch of a small MLP learner, its trainer's network and params."""
    state, policy, value_fn = _mlp_learner(env, n, steps, seed)
    cfg = presets.preset("usar").ppo
    traj = jax.jit(lambda s: ppo.rollout(
        env, env.default_params, policy, value_fn, s.env_state, s.obs, s.mask, s.key,
        steps))(state)[1]
    batch = ppo.make_batch(traj, jnp.zeros(n), cfg)
    return state, batch, cfg


def test_a_minibatch_gradient_in_parts_equals_the_whole():
    # Every PPO loss term (and kickstarting's extra one) is a mean over samples, so the
    # mean of 4 parts' gradients and metrics is the minibatch's, up to float32 rounding.
    env = envs.make("usar")
    state, batch, cfg = _small_batch(env, 8, 8, seed=3)
    net = C.NetworkConfig(kind="mlp", hidden=(16,))
    model = ActorCritic(net, env.num_actions)

    def extra(params, mb, logits):
        ce = -jnp.sum(jax.nn.softmax(mb.logits) * jax.nn.log_softmax(logits), -1).mean()
        return 0.3 * ce, {"ce": ce}

    def grad_fn(params, mb):
        return jax.value_and_grad(ppo.ppo_loss, has_aux=True)(
            params, model.apply, mb, cfg, jnp.float32(0.5), jnp.float32(0.01), extra)

    whole = jax.jit(lambda p, b: ppo.minibatch_gradient(grad_fn, p, b, 1))(state.params, batch)
    parts = jax.jit(lambda p, b: ppo.minibatch_gradient(grad_fn, p, b, 4))(state.params, batch)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(parts), strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-7)
    assert float(parts[0][1]["ce"]) > 0 and set(parts[0][1]) == set(whole[0][1])


def test_microbatch_size_resolution():
    cnn = replace(presets.preset("usar").ppo,
                  network=C.NetworkConfig(kind="authors_cnn", hidden=()))
    assert ppo.microbatch_size(cnn, "cpu") == ppo.AUTO_MICROBATCH == 64
    assert ppo.microbatch_size(cnn, "gpu") == cnn.minibatch_size
    assert ppo.microbatch_size(presets.preset("usar").ppo, "cpu") == 256  # the `objects` MLP
    assert ppo.microbatch_size(replace(cnn, microbatch_size=32), "gpu") == 32
    odd = replace(cnn, minibatch_size=100)  # 64 does not divide it: the whole minibatch
    assert ppo.microbatch_size(odd, "cpu") == 100


def test_an_update_with_microbatches_matches_the_whole_minibatch():
    # Two whole trainers, microbatch_size 16 vs the whole 64-sample minibatch: the same
    # rollout and, after one update, parameters equal up to float32 rounding.
    env = envs.make("usar")
    cfg = presets.preset("usar")
    small = replace(cfg.ppo, num_envs=8, rollout_length=16, minibatch_size=64, num_epochs=2,
                    network=C.NetworkConfig(kind="mlp", hidden=(16,)))
    out = []
    for mb in (0, 16):
        run = C.validate(replace(cfg, total_steps=128, chunk_updates=1,
                                 ppo=replace(small, microbatch_size=mb)))
        trainer = make_train(env, run)
        state, metrics = jax.jit(trainer.run_chunk)(trainer.init(jax.random.PRNGKey(0)))
        out.append((state.params, metrics))
    for a, b in zip(jax.tree.leaves(out[0][0]), jax.tree.leaves(out[1][0]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(out[0][1]["total_loss"], out[1][1]["total_loss"], rtol=1e-4)
