"""Reward model M (eq. 2) and error model E (eq. 3): fit known functions, the weighted loss,
the ring buffer, determinism and vmap over seeds, the valid mask, the adapted reward."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from artjax.config import RewardModelConfig
from artjax.reward_model import (
    RewardNet,
    Samples,
    adapted_reward,
    buffer_add,
    buffer_init,
    buffer_samples,
    buffer_valid,
    fit,
    init_params,
    sample_weights,
    weighted_loss,
)

NUM_ACTIONS = 7
OBS_SHAPE = (5, 5, 3)
TINY = RewardModelConfig(
    hidden=(32, 32), network="mlp", lr=3e-3, epochs=40, minibatch_size=64, holdout=0.25
)


def grid_data(key, n, reward_fn, high=3):
    """n random (5, 5, 3) grids of codes in [0, high), random actions, rewards reward_fn."""
    k_obs, k_act = jax.random.split(key)
    obs = jax.random.randint(k_obs, (n, *OBS_SHAPE), 0, high).astype(jnp.uint8)
    action = jax.random.randint(k_act, (n,), 0, NUM_ACTIONS)
    return Samples(obs, action, reward_fn(obs, action).astype(jnp.float32))


def r_source(obs, a):
    """A state-action interaction plus a state term. (With raw codes an equality test such as
    `obs == 1` instead of `>= 1` was fit far more slowly: held-out MSE 0.17 x var.)"""
    return 1.0 * ((a == 2) & (obs[:, 0, 0, 0] >= 1)) + 0.5 * obs[:, 1, 1, 1]


def shift(obs, a):
    return -1.0 * (a == 2) + 0.5 * (obs[:, 2, 2, 0] == 2)


def fit_fresh(net, cfg, samples, key, valid=None, targets=None):
    """Fresh params from `key`, then fit (jitted)."""

    @jax.jit
    def run(key, samples, valid, targets):
        params = init_params(net, key, samples.obs[:1])
        return fit(net, params, samples, valid, key, cfg, targets)

    return run(key, samples, valid, targets)


def mse(a, b):
    return float(jnp.mean((a - b) ** 2))


# --- 1. M recovers a known reward --------------------------------------------------------------
@pytest.mark.timeout(120)
def test_reward_model_recovers_known_reward_mlp():
    net = RewardNet(TINY, NUM_ACTIONS, 3)
    data = grid_data(jax.random.PRNGKey(0), 4096, r_source)
    params, m = fit_fresh(net, TINY, data, jax.random.PRNGKey(1))
    print({k: float(v) for k, v in m.items()})
    assert m["holdout_count"] == 1024
    assert m["holdout_target_var"] > 0.1
    assert m["holdout_loss"] < 0.1 * m["holdout_target_var"]
    assert m["train_loss"] < 0.1 * m["holdout_target_var"]
    test = grid_data(jax.random.PRNGKey(2), 2048, r_source)
    pred = net.apply(params, test.obs, test.action)
    assert pred.shape == (2048,) and pred.dtype == jnp.float32
    assert mse(pred, test.reward) < 0.1 * float(jnp.var(test.reward))


@pytest.mark.timeout(120)
def test_reward_model_recovers_known_reward_objects_on_usar():
    env = envs.make("usar")
    n = 2048
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(jax.random.PRNGKey(0), n), env.default_params
    )
    action = jax.random.randint(jax.random.PRNGKey(1), (n,), 0, env.num_actions)
    # Depends on the agent's direction and column, both in the object encoding.
    reward = 1.0 * ((action == 5) & (state.agent_dir == 0)) + 0.5 * (state.agent_pos[:, 0] < 8)
    data = Samples(obs, action, reward.astype(jnp.float32))
    cfg = replace(TINY, network="objects")
    net = RewardNet(cfg, env.num_actions, len(env.observation_shape))
    _, m = fit_fresh(net, cfg, data, jax.random.PRNGKey(2))
    print({k: float(v) for k, v in m.items()})
    assert m["holdout_target_var"] > 0.05
    assert m["holdout_loss"] < 0.1 * m["holdout_target_var"]


# --- 2. E corrects a known shift ---------------------------------------------------------------
@pytest.mark.timeout(120)
def test_error_model_corrects_known_shift():
    net = RewardNet(TINY, NUM_ACTIONS, 3)
    d_teacher = grid_data(jax.random.PRNGKey(0), 4096, r_source)
    m_params, _ = fit_fresh(net, TINY, d_teacher, jax.random.PRNGKey(1))

    def r_target(obs, a):
        return r_source(obs, a) + shift(obs, a)

    d_student = grid_data(jax.random.PRNGKey(2), 4096, r_target)
    residual = d_student.reward - net.apply(m_params, d_student.obs, d_student.action)
    e_params, m = fit_fresh(net, TINY, d_student, jax.random.PRNGKey(3), targets=residual)
    print({k: float(v) for k, v in m.items()})
    assert m["holdout_loss"] < 0.1 * m["holdout_target_var"]

    test = grid_data(jax.random.PRNGKey(4), 4096, r_target)
    shift_var = float(jnp.var(shift(test.obs, test.action)))
    m_only = adapted_reward(net, m_params, None, test.obs, test.action)
    m_plus_e = adapted_reward(net, m_params, e_params, test.obs, test.action)
    err_m, err_me = mse(m_only, test.reward), mse(m_plus_e, test.reward)
    print(f"var(r2 - r1) {shift_var:.4f}  MSE(M, r2) {err_m:.4f}  MSE(M + E, r2) {err_me:.4f}")
    assert err_me < 0.1 * shift_var
    assert err_m > 0.5 * shift_var
    assert err_m > 10 * err_me


# --- 3. the non-zero weighting -----------------------------------------------------------------
def test_weighted_loss_by_hand():
    targets = jnp.array([0.0, 1.0, 0.0, -2.0, 1e-7])
    pred = jnp.array([0.5, 0.0, 0.0, 0.0, 1.0])
    valid = jnp.array([True, True, False, True, True])
    w = sample_weights(targets, valid, 10.0)
    np.testing.assert_array_equal(w, [1, 10, 0, 10, 1])  # 1e-7 counts as zero
    # (1 * 0.25 + 10 * 1 + 10 * 4 + 1 * 1) / (1 + 10 + 10 + 1)
    np.testing.assert_allclose(weighted_loss(pred, targets, w), 51.25 / 22, rtol=1e-6)
    np.testing.assert_array_equal(sample_weights(targets, None, 1.0), np.ones(5))
    # No valid sample: 0, not a division by zero; garbage in a zero-weight slot is ignored.
    assert float(weighted_loss(pred, targets, jnp.zeros(5))) == 0.0
    bad = targets.at[2].set(jnp.inf)
    np.testing.assert_allclose(weighted_loss(pred, bad, w), 51.25 / 22, rtol=1e-6)
    g = jax.grad(lambda p: weighted_loss(p, bad, w))(pred)
    assert np.all(np.isfinite(g)) and float(g[2]) == 0.0


@pytest.mark.timeout(120)
def test_fit_reports_the_weighted_loss():
    """With lr 0 the params stay put, so train_loss is the weighted loss of the initial net on
    all samples (holdout 0), and the held-out losses split the held-out MSE consistently."""
    cfg = replace(TINY, lr=0.0, epochs=1, holdout=0.0, nonzero_weight=10.0)
    net = RewardNet(cfg, NUM_ACTIONS, 3)
    data = grid_data(jax.random.PRNGKey(0), 256, lambda o, a: 1.0 * (a == 2))
    valid = jnp.arange(256) < 200
    params0 = init_params(net, jax.random.PRNGKey(1), data.obs)
    params, m = fit(net, params0, data, valid, jax.random.PRNGKey(2), cfg)
    jax.tree.map(np.testing.assert_array_equal, params, params0)
    pred = net.apply(params0, data.obs, data.action)
    expected = weighted_loss(pred, data.reward, sample_weights(data.reward, valid, 10.0))
    np.testing.assert_allclose(m["train_loss"], expected, rtol=1e-5)

    cfg = replace(cfg, holdout=0.5)
    _, m = fit(net, params0, data, valid, jax.random.PRNGKey(2), cfg)
    nz, total = m["holdout_nonzero_count"], m["holdout_count"]
    assert 0 < nz < total <= 128
    np.testing.assert_allclose(
        m["holdout_loss"] * total,
        m["holdout_nonzero_loss"] * nz + m["holdout_zero_loss"] * (total - nz),
        rtol=1e-5,
    )
    assert m and all(v.dtype == jnp.float32 and v.shape == () for v in m.values())


@pytest.mark.timeout(120)
def test_nonzero_weight_helps_sparse_rewards_when_training_is_short():
    """About 1.6% non-zero targets. Measured (3 seeds, test-set MSE on the non-zero samples):
    3 epochs, weight 1 -> 0.88-0.96, weight 10 -> 0.31-0.33; 10 epochs 0.41-0.61 -> 0.25-0.40;
    20 epochs mixed (the net memorises either way). So only the short regime is asserted."""

    def sparse(obs, a):
        hit = (obs[:, 0, 0, 0] == 1) & (obs[:, 1, 1, 0] == 1) & (obs[:, 2, 2, 1] == 1)
        return 1.0 * (hit & (a == 2))

    train = grid_data(jax.random.PRNGKey(0), 4096, sparse, high=2)
    test = grid_data(jax.random.PRNGKey(1), 8192, sparse, high=2)
    nonzero = test.reward > 0
    assert 0.01 < float(jnp.mean(train.reward)) < 0.03
    losses = {}
    for w in (1.0, 10.0):
        cfg = replace(TINY, epochs=3, nonzero_weight=w)
        net = RewardNet(cfg, NUM_ACTIONS, 3)
        params, m = fit_fresh(net, cfg, train, jax.random.PRNGKey(0))
        err = net.apply(params, test.obs, test.action) - test.reward
        losses[w] = (float(jnp.mean(err[nonzero] ** 2)), float(jnp.mean(err[~nonzero] ** 2)))
        print(f"nonzero_weight {w}: holdout_nonzero_loss {float(m['holdout_nonzero_loss']):.4f} "
              f"holdout_zero_loss {float(m['holdout_zero_loss']):.4f} "
              f"test nonzero MSE {losses[w][0]:.4f} test zero MSE {losses[w][1]:.4f}")
    assert losses[10.0][0] < 0.7 * losses[1.0][0]


# --- 4. the ring buffer ------------------------------------------------------------------------
def _numbered(start, n):
    idx = jnp.arange(start, start + n)
    obs = jnp.broadcast_to(idx[:, None, None, None], (n, *OBS_SHAPE)).astype(jnp.uint8)
    return Samples(obs, idx % NUM_ACTIONS, idx.astype(jnp.float32))


def test_buffer_wraps_and_keeps_the_newest():
    buf = buffer_init(5, OBS_SHAPE, jnp.uint8)
    assert int(buf.count) == 0 and not np.any(buffer_valid(buf))
    add = jax.jit(buffer_add)
    buf = add(buf, _numbered(0, 3))
    assert int(buf.count) == 3
    np.testing.assert_array_equal(buffer_valid(buf), [True, True, True, False, False])
    np.testing.assert_array_equal(buf.reward[:3], [0, 1, 2])
    buf = add(buf, _numbered(3, 4))  # 7 added in all: slots 3, 4, 0, 1 overwritten
    assert int(buf.count) == 7 and np.all(buffer_valid(buf))
    s = buffer_samples(buf)
    np.testing.assert_array_equal(s.reward, [5, 6, 2, 3, 4])
    assert sorted(np.asarray(s.reward).tolist()) == [2, 3, 4, 5, 6]  # the newest five
    np.testing.assert_array_equal(s.obs[:, 0, 0, 0], s.reward)
    np.testing.assert_array_equal(s.action, np.asarray(s.reward).astype(int) % NUM_ACTIONS)
    buf = add(buf, _numbered(7, 5))  # exactly the capacity: everything replaced
    assert int(buf.count) == 12
    assert sorted(np.asarray(buf.reward).tolist()) == [7, 8, 9, 10, 11]
    with pytest.raises(ValueError, match="capacity"):
        buffer_add(buf, _numbered(0, 6))


# --- 5. determinism and vmap over seeds --------------------------------------------------------
@pytest.mark.timeout(120)
def test_fit_is_deterministic_and_vmaps_over_seeds():
    cfg = replace(TINY, epochs=2)
    net = RewardNet(cfg, NUM_ACTIONS, 3)
    data = grid_data(jax.random.PRNGKey(0), 512, r_source)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    params0 = jax.vmap(lambda k: init_params(net, k, data.obs[:1]))(keys)

    one = jax.jit(lambda p, k: fit(net, p, data, None, k, cfg))
    first = jax.tree.map(lambda x: x[0], params0)
    p_a, m_a = one(first, keys[0])
    p_b, m_b = one(first, keys[0])
    jax.tree.map(np.testing.assert_array_equal, p_a, p_b)
    assert float(m_a["train_loss"]) == float(m_b["train_loss"])
    p_c, _ = one(first, keys[1])  # the same start, another key: other minibatches
    assert not np.array_equal(jax.tree.leaves(p_a)[0], jax.tree.leaves(p_c)[0])

    many = jax.jit(jax.vmap(lambda p, k: fit(net, p, data, None, k, cfg)))
    p_v, m_v = many(params0, keys)
    assert m_v["holdout_loss"].shape == (2,)
    jax.tree.map(
        lambda v, s: np.testing.assert_allclose(v[0], s, rtol=1e-4, atol=1e-5), p_v, p_a
    )
    k0 = jax.tree.leaves(p_v)[0]
    assert not np.allclose(k0[0], k0[1])  # the seeds differ


# --- 6. the valid mask -------------------------------------------------------------------------
@pytest.mark.timeout(120)
def test_invalid_samples_do_not_affect_the_fit():
    """A half-filled buffer: garbage (huge rewards, random codes) in its empty slots gives the
    same parameters, bit for bit, as zeros there, and the fit of the valid half is good."""
    buf = buffer_init(2048, OBS_SHAPE, jnp.uint8)
    buf = buffer_add(buf, grid_data(jax.random.PRNGKey(0), 1024, r_source))
    valid = buffer_valid(buf)
    clean = buffer_samples(buf)
    junk_obs = jax.random.randint(jax.random.PRNGKey(9), (1024, *OBS_SHAPE), 0, 255)
    garbage = Samples(
        clean.obs.at[1024:].set(junk_obs.astype(jnp.uint8)),
        clean.action.at[1024:].set(6),
        clean.reward.at[1024:].set(1e6),
    )
    net = RewardNet(TINY, NUM_ACTIONS, 3)
    p_clean, m_clean = fit_fresh(net, TINY, clean, jax.random.PRNGKey(1), valid=valid)
    p_garbage, m_garbage = fit_fresh(net, TINY, garbage, jax.random.PRNGKey(1), valid=valid)
    jax.tree.map(np.testing.assert_array_equal, p_clean, p_garbage)
    for k in m_clean:
        assert float(m_clean[k]) == float(m_garbage[k]), k
    print({k: float(v) for k, v in m_garbage.items()})
    assert 192 < m_garbage["holdout_count"] < 320  # about a quarter of the 1024 valid ones
    # Had the 1e6 rewards leaked in, these errors would be of order 1e12.
    assert m_garbage["holdout_loss"] < 0.5 * m_garbage["holdout_target_var"]
    test = grid_data(jax.random.PRNGKey(2), 2048, r_source)
    pred = net.apply(p_garbage, test.obs, test.action)
    assert mse(pred, test.reward) < 0.5 * float(jnp.var(test.reward))


# --- 7. the adapted reward ---------------------------------------------------------------------
def test_adapted_reward_sums_and_rounds():
    cfg = replace(TINY, hidden=(16,))
    net = RewardNet(cfg, NUM_ACTIONS, 3)
    data = grid_data(jax.random.PRNGKey(0), 64, r_source)
    # init from one observation or a batch gives the same parameters
    m_params = init_params(net, jax.random.PRNGKey(1), data.obs[0])
    jax.tree.map(np.testing.assert_array_equal, m_params,
                 init_params(net, jax.random.PRNGKey(1), data.obs))
    m_params = jax.tree.map(lambda x: 3.0 * x, m_params)  # outputs of a few units
    e_params = init_params(net, jax.random.PRNGKey(2), data.obs)
    m = net.apply(m_params, data.obs, data.action)
    e = net.apply(e_params, data.obs, data.action)
    assert m.shape == (64,)
    np.testing.assert_allclose(adapted_reward(net, m_params, None, data.obs, data.action), m)
    total = adapted_reward(net, m_params, e_params, data.obs, data.action)
    np.testing.assert_allclose(total, m + e, rtol=1e-6)
    rounded = adapted_reward(net, m_params, e_params, data.obs, data.action, rounding="round")
    np.testing.assert_allclose(rounded, jnp.round(m + e), rtol=1e-6)
    assert np.all(np.asarray(rounded) == np.round(rounded))
    assert not np.allclose(rounded, total) and len(np.unique(rounded)) > 1
    with pytest.raises(ValueError, match="rounding"):
        adapted_reward(net, m_params, e_params, data.obs, data.action, rounding="floor")


@pytest.mark.timeout(120)
def test_scaled_targets_fit_rewards_in_the_thousands():
    """Rewards x 5000 (Pacman's scale): with `scale_targets` the fit is as good relative to
    the target variance as at unit scale and predicts in the original units; plain MSE with
    the same lr and epochs is far worse."""
    from dataclasses import replace

    from artjax.reward_model import scale_head

    data = grid_data(jax.random.PRNGKey(0), 4096, r_source)
    big = data._replace(reward=data.reward * 5000.0)
    net = RewardNet(TINY, NUM_ACTIONS, 3)
    _, m_unit = fit_fresh(net, TINY, data, jax.random.PRNGKey(1))
    scaled = replace(TINY, scale_targets=True)
    params, m_scaled = fit_fresh(net, scaled, big, jax.random.PRNGKey(1))
    _, m_plain = fit_fresh(net, TINY, big, jax.random.PRNGKey(1))
    rel = {k: float(m["holdout_loss"] / m["holdout_target_var"])
           for k, m in (("unit", m_unit), ("scaled", m_scaled), ("plain", m_plain))}
    print(rel)
    assert rel["scaled"] < 2 * rel["unit"] + 0.01
    assert rel["plain"] > 5 * rel["scaled"]
    test = grid_data(jax.random.PRNGKey(2), 1024, r_source)
    pred = net.apply(params, test.obs, test.action)
    assert mse(pred, test.reward * 5000.0) < 0.1 * float(jnp.var(test.reward * 5000.0))
    # scale_head multiplies the output exactly
    doubled = net.apply(scale_head(params, 2.0), test.obs, test.action)
    np.testing.assert_allclose(doubled, 2.0 * pred, rtol=1e-5, atol=1e-3)


class _Table:
    """A 'network' whose prediction for sample i is a parameter (action = i): a fit's
    loss on given predictions, by hand."""

    def apply(self, params, obs, action):
        layer = params["params"]["Dense_0"]
        return layer["kernel"][action] + layer["bias"]


def test_the_rounding_aware_loss_equals_a_hand_computation():
    from artjax.config import LossWeights
    from artjax.reward_model import Samples, fit, rounding_weights

    pred = jnp.array([0.2, 0.6, 1.4, -0.6])
    target = jnp.array([0.0, 0.0, 1.0, 1.0])
    # rounded: pred [0, 1, 1, -1] against [0, 0, 1, 1]: wrong [0, 1, 0, 1], over [0, 1, 0, 0]
    w = LossWeights(wrong=10.0, over=15.0, positive=5.0)
    np.testing.assert_array_equal(rounding_weights(pred, target, w), [0.0, 25.0, 5.0, 15.0])
    weights = np.array([1.0, 26.0, 6.0, 16.0])
    hand = np.sum(weights * (np.asarray(pred) - np.asarray(target)) ** 2) / weights.sum()
    samples = Samples(obs=jnp.zeros((4, 1)), action=jnp.arange(4), reward=target)
    params = {"params": {"Dense_0": {"kernel": pred, "bias": jnp.float32(0.0)}}}
    cfg = RewardModelConfig(holdout=0.0, minibatch_size=4, epochs=1)
    # lr 0: the parameters stay, and the epoch's loss is the loss at them
    _, metrics = fit(_Table(), params, samples, None, jax.random.PRNGKey(0), cfg,
                     loss_weights=w, lr=0.0)
    np.testing.assert_allclose(metrics["train_loss"], hand, rtol=1e-6)
    _, plain = fit(_Table(), params, samples, None, jax.random.PRNGKey(0), cfg, lr=0.0)
    np.testing.assert_allclose(plain["train_loss"], np.mean((pred - target) ** 2), rtol=1e-6)


def test_nonnegative_heads_and_the_authors_error_sign():
    """ReLU'd heads predict >= 0; E fit to M - r enters the reward as M - E, rounded."""
    cfg = RewardModelConfig(hidden=(8,), network="mlp", nonnegative=True)
    net = RewardNet(cfg, num_actions=3, obs_rank=1)
    obs = jax.random.normal(jax.random.PRNGKey(0), (64, 5))
    action = jnp.arange(64) % 3
    m_params = init_params(net, jax.random.PRNGKey(1), obs)
    e_params = init_params(net, jax.random.PRNGKey(2), obs)
    m, e = net.apply(m_params, obs, action), net.apply(e_params, obs, action)
    assert float(m.min()) >= 0 and float(e.min()) >= 0 and float(m.max()) > 0
    got = adapted_reward(net, m_params, e_params, obs, action, rounding="round",
                         error_target="m_minus_r")
    np.testing.assert_allclose(got, jnp.round(m - e), atol=1e-6)
    np.testing.assert_allclose(adapted_reward(net, m_params, e_params, obs, action), m + e,
                               atol=1e-6)
