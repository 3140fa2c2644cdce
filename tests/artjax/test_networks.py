"""Networks: the compact object encoding, masking, FLOP counts."""

import jax
import jax.numpy as jnp
import numpy as np

import envs
from artjax import config as C
from artjax.networks import ActorCritic, count_flops, object_features
from envs.usar import USARState


def test_object_features_by_hand():
    env = envs.make("usar")
    st = USARState(
        agent_pos=jnp.array([1, 2], jnp.int32), agent_dir=jnp.int32(3),
        rubble_pos=jnp.array([[2, 2]], jnp.int32), rubble_present=jnp.array([True]),
        victim_pos=jnp.array([13, 9], jnp.int32), time=jnp.int32(0),
        episode_return=jnp.float32(0),
    )
    f = np.asarray(object_features(env.observe(st), (6, 8, 10)))
    assert f.shape == (3 * 34 + 4,)
    rubble_x, rubble_y, victim_x, victim_y, agent_x, agent_y = np.split(f[:102], 6)
    assert np.nonzero(rubble_x)[0].tolist() == [2] and np.nonzero(rubble_y)[0].tolist() == [2]
    assert np.nonzero(victim_x)[0].tolist() == [13] and np.nonzero(victim_y)[0].tolist() == [9]
    assert np.nonzero(agent_x)[0].tolist() == [1] and np.nonzero(agent_y)[0].tolist() == [2]
    np.testing.assert_array_equal(f[102:], [0, 0, 0, 1])
    # Removed rubble disappears from the rubble marginals.
    g = np.asarray(object_features(env.observe(st.replace(rubble_present=jnp.array([False]))),
                                   (6, 8, 10)))
    assert g[:34].sum() == 0


def test_masked_logits_give_zero_probability():
    env = envs.make("usar")
    for kind in ("objects", "mlp"):
        net = ActorCritic(C.NetworkConfig(kind=kind, hidden=(8,)), 7, 3)
        obs, st = env.reset(jax.random.PRNGKey(0), env.default_params)
        mask = env.action_mask(st, env.default_params)
        params = net.init(jax.random.PRNGKey(1), obs[None], mask[None])
        logits, value = net.apply(params, obs[None], mask[None])
        probs = np.asarray(jax.nn.softmax(logits))[0]
        assert (probs[~np.asarray(mask)] == 0).all() and value.shape == (1,)


def test_flop_counts():
    mlp = C.NetworkConfig(kind="mlp", hidden=(64, 64))
    # Two towers of 867->64->64->(7 | 1) dense layers on raw codes.
    expect = 2 * (867 * 64 + 64 * 64 + 64 * 7) + 2 * (867 * 64 + 64 * 64 + 64)
    assert count_flops(mlp, (17, 17, 3), 7) == expect
    authors = count_flops(C.NetworkConfig(kind="authors_cnn", hidden=()), (17, 17, 3), 7)
    assert 5e6 < authors < 2e7


def test_conv2x2_equals_flax_conv():
    """The im2col convolution gives nn.Conv's result with nn.Conv's parameters."""
    import flax.linen as nn

    from artjax.networks import Conv2x2

    x = jax.random.normal(jax.random.PRNGKey(0), (3, 17, 17, 5))
    conv = nn.Conv(8, (2, 2), padding="VALID")
    params = conv.init(jax.random.PRNGKey(1), x)
    ours = Conv2x2(8)
    assert jax.tree.map(jnp.shape, ours.init(jax.random.PRNGKey(1), x)) == jax.tree.map(
        jnp.shape, params)
    np.testing.assert_allclose(ours.apply(params, x), conv.apply(params, x), rtol=1e-5,
                               atol=1e-5)
    g_ours = jax.grad(lambda p: ours.apply(p, x).sum())(params)
    g_flax = jax.grad(lambda p: conv.apply(p, x).sum())(params)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4), g_ours,
                 g_flax)


def test_conv2x2_gradients_equal_flax_conv_gradients():
    """Conv2x2's gradients (its product on 2-D flattened patches) are nn.Conv's for the
    input, kernel and bias: a random cotangent, a non-square input, jitted and vmapped."""
    import flax.linen as nn

    from artjax.networks import Conv2x2

    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(3), 3)
    x = jax.random.normal(k1, (2, 3, 9, 7, 5))
    conv = nn.Conv(6, (2, 2), padding="VALID")
    params = conv.init(k2, x[0])
    params = jax.tree.map(lambda p: p + 0.1, params)  # a non-zero bias too
    cot = jax.random.normal(k3, (2, 3, 8, 6, 6))

    def loss(module, p, x):
        return jnp.sum(module.apply(p, x) * cot[0])

    for module in (Conv2x2(6), conv):
        assert module.apply(params, x[0]).shape == cot[0].shape
    ours = jax.jit(jax.grad(lambda p, x: loss(Conv2x2(6), p, x), argnums=(0, 1)))(params, x[0])
    ref = jax.grad(lambda p, x: loss(conv, p, x), argnums=(0, 1))(params, x[0])
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4), ours, ref)
    # Under vmap (seeds): each member's gradients as alone.
    batched = jax.vmap(jax.grad(lambda p, x, c: jnp.sum(Conv2x2(6).apply(p, x) * c),
                                argnums=(0, 1)), in_axes=(None, 0, 0))(params, x, cot)
    for i in range(2):
        alone = jax.grad(lambda p, x, i=i: jnp.sum(conv.apply(p, x) * cot[i]), argnums=(0, 1))(
            params, x[i])
        jax.tree.map(lambda a, b, i=i: np.testing.assert_allclose(a[i], b, rtol=1e-4,
                                                                  atol=1e-4), batched, alone)


def test_max_pool_2x2_equals_flax_max_pool():
    import flax.linen as nn

    from artjax.networks import max_pool_2x2

    x = jax.random.normal(jax.random.PRNGKey(2), (2, 17, 16, 3))
    np.testing.assert_array_equal(max_pool_2x2(x), nn.max_pool(x, (2, 2), strides=(2, 2)))
