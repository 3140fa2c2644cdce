"""Networks: the compact object encoding, masking, FLOP counts."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

import envs
from artjax import config as C
from artjax.nn.networks import ActorCritic, count_flops, object_features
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
    # The network stores them as uint8 (exact: all 0 or 1) and reads them as float32.
    cfg = C.NetworkConfig(kind="objects", hidden=(32, 32))
    net = ActorCritic(cfg, env.num_actions)
    obs = env.observe(st)[None]
    params = net.init(jax.random.PRNGKey(0), obs)
    stored = net.apply(params, obs, method=ActorCritic.features)
    assert stored.dtype == jnp.uint8
    np.testing.assert_array_equal(stored[0], f)
    logits, value = net.apply(params, obs)
    logits_f, value_f = net.apply(params, jnp.asarray(f)[None],
                                  method=ActorCritic.from_features)
    np.testing.assert_array_equal(logits, logits_f)
    np.testing.assert_array_equal(value, value_f)
    np.testing.assert_array_equal(value, net.apply(params, obs, method=ActorCritic.value))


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
    authors_cfg = C.NetworkConfig(kind="authors_cnn", hidden=())
    authors = count_flops(authors_cfg, (17, 17, 3), 7)
    assert 5e6 < authors < 2e7
    # the auto algorithm runs the 7x7x64 -> 6x6x128 layer as one F(6x6, 2x2) tile of 49
    # products instead of 36 x 4 per channel pair and the 8x8x32 -> 7x7x64 one as one
    # F(7x7, 2x2) tile of 64 instead of 49 x 4, in both towers
    saved = 2 * 2 * ((36 * 4 - 49) * 64 * 128 + (49 * 4 - 64) * 32 * 64)
    assert count_flops(authors_cfg, (17, 17, 3), 7, executed=True) == authors - saved
    im2col = C.NetworkConfig(kind="authors_cnn", hidden=(), conv_algorithm="im2col")
    assert count_flops(im2col, (17, 17, 3), 7, executed=True) == authors


def test_conv2x2_equals_flax_conv():
    """The im2col convolution gives nn.Conv's result with nn.Conv's parameters."""
    import flax.linen as nn

    from artjax.nn.cpu_kernels import Conv2x2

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

    from artjax.nn.cpu_kernels import Conv2x2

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


def _flax_conv_relu_pool(features):
    import flax.linen as nn

    class Reference(nn.Module):
        @nn.compact
        def __call__(self, x):
            x = nn.relu(nn.Conv(features, (2, 2), padding="VALID", name="Conv")(x))
            return nn.max_pool(x, (2, 2), strides=(2, 2))

    return Reference()


def test_conv_relu_pool_equals_flax_conv_relu_max_pool():
    """The fused first layer gives nn.Conv + relu + nn.max_pool's values and gradients
    with nn.Conv's parameters, on an odd-sized input (the pool drops the last row) and on
    a mostly-zero one, where all-zero patches make whole windows tie at relu(bias) > 0
    (the gradient then goes to one entry, the first, as nn.max_pool's does)."""
    import flax.linen as nn

    from artjax.nn.cpu_kernels import Conv2x2ReLUPool

    ref = _flax_conv_relu_pool(8)
    ours = Conv2x2ReLUPool(8)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(5), 3)
    sparse = (jax.random.uniform(k1, (3, 17, 17, 3)) > 0.9).astype(jnp.float32)
    for x in (jax.random.normal(k1, (3, 17, 14, 5)), sparse):
        params = ref.init(k2, x)
        params = jax.tree.map(lambda p: p + 0.05, params)
        mine = {"params": params["params"]["Conv"]}
        assert jax.tree.map(jnp.shape, ours.init(k2, x)) == jax.tree.map(jnp.shape, mine)
        y_ref = ref.apply(params, x)
        if x is sparse:  # the tie case is exercised: windows with a repeated positive max
            z = nn.relu(nn.Conv(8, (2, 2), padding="VALID").apply(mine, x))
            win = z[:, :16, :16].reshape(3, 8, 2, 8, 2, 8)
            ties = jnp.sum(win == win.max(axis=(2, 4), keepdims=True), axis=(2, 4)) > 1
            assert int(jnp.sum(ties & (win.max(axis=(2, 4)) > 0))) > 10
        np.testing.assert_allclose(ours.apply(mine, x), y_ref, rtol=1e-5, atol=1e-5)
        cot = jax.random.normal(k3, y_ref.shape)
        g_ours = jax.jit(jax.grad(lambda p, x, c: jnp.sum(ours.apply(p, x) * c)))(mine, x, cot)
        g_ref = jax.grad(lambda p, x, c: jnp.sum(ref.apply(p, x) * c))(params, x, cot)
        g_ref = g_ref["params"]["Conv"]
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4),
                     g_ours["params"], g_ref)


def test_pooled_product_gives_the_gradient_to_the_first_maximum():
    from artjax.nn.cpu_kernels import pooled_product

    # 3 pool offsets of one row each; offset k's output is row k of x (patch = e_k)
    x = jnp.array([[1.0, 3.0, 2.0], [1.0, 3.0, 5.0], [0.0, 3.0, 5.0]])
    patches = tuple(jnp.eye(3)[k : k + 1] for k in range(3))
    np.testing.assert_array_equal(pooled_product(patches, x), [[1.0, 3.0, 5.0]])
    g = jax.grad(lambda w: jnp.sum(pooled_product(patches, w) * jnp.array([1.0, 2.0, 3.0])))(x)
    np.testing.assert_array_equal(g, [[1, 2, 0], [0, 0, 3], [0, 0, 0]])


def test_conv_algorithms_give_the_same_network():
    """`conv_algorithm` changes how the authors' CNN is computed, not what: im2col,
    Winograd and auto agree (float32 rounding) on the values and gradients of both towers
    with the same parameters; auto uses Winograd on the 8x8x32 and 7x7x64 layers (one
    F(7x7) and one F(6x6) tile), not on the first (3 channels, pooled)."""
    from artjax.nn.conv import conv_algorithm
    from artjax.nn.networks import ActorCritic

    obs = jax.random.randint(jax.random.PRNGKey(1), (4, 17, 17, 3), 0, 11).astype(jnp.uint8)
    for hidden in ((), (16,)):  # Winograd's blocks read by the output layer, or a hidden one
        nets = {a: ActorCritic(C.NetworkConfig(kind="authors_cnn", hidden=hidden,
                                               conv_algorithm=a), 7)
                for a in ("im2col", "winograd", "auto")}
        params = jax.jit(nets["im2col"].init)(jax.random.PRNGKey(0), obs[:1])

        def loss(p, net):
            logits, v = net.apply(p, obs)
            return jnp.sum(jax.nn.log_softmax(logits)[:, 0]) + jnp.sum(v ** 2)

        # each its own program (op by op, the CNN took seconds to dispatch)
        ref_out = jax.jit(nets["im2col"].apply)(params, obs)
        ref_grad = jax.jit(jax.grad(loss), static_argnums=1)(params, nets["im2col"])
        for a in ("winograd", "auto"):
            shapes = jax.eval_shape(nets[a].init, jax.random.PRNGKey(0), obs[:1])
            assert jax.tree.map(jnp.shape, shapes) == jax.tree.map(jnp.shape, params)
            out = jax.jit(nets[a].apply)(params, obs)
            grad = jax.jit(jax.grad(loss), static_argnums=1)(params, nets[a])
            for x, y in zip(jax.tree.leaves((out, grad)), jax.tree.leaves((ref_out, ref_grad)),
                            strict=True):
                # float32 rounding of sums taken in another order: relative to the scale
                assert float(jnp.abs(x - y).max()) <= 1e-5 * float(jnp.abs(y).max()), a
    auto = C.NetworkConfig(kind="authors_cnn", conv_algorithm="auto")
    assert conv_algorithm(auto, (256, 7, 7, 64)) == "winograd"
    assert conv_algorithm(auto, (256, 8, 8, 32)) == "winograd"  # one F(7x7) tile
    assert conv_algorithm(auto, (256, 8, 8, 16)) == "im2col"  # too few channels
    assert conv_algorithm(auto, (256, 16, 16, 32)) == "im2col"  # m = 3 needs 64 channels
    assert conv_algorithm(auto, (256, 16, 16, 64)) == "winograd"  # 5 x 5 tiles of m = 3
    assert conv_algorithm(auto, (256, 12, 12, 64)) == "im2col"  # 11x11: padded m = 6 tiles
    assert conv_algorithm(auto, (256, 5, 5, 64)) == "im2col"  # m = 2: never measured faster


def test_auto_takes_xla_convolutions_off_the_cpu(monkeypatch):
    """Off the CPU, `auto` builds the towers from flax's own `nn.Conv` and `nn.max_pool`
    (no CPU kernels), with the same parameters and the same values (float32 rounding) as
    the CPU kernels; an algorithm named explicitly is kept on any backend."""
    from artjax.nn import conv
    from artjax.nn.networks import ActorCritic

    obs = jax.random.randint(jax.random.PRNGKey(1), (4, 17, 17, 3), 0, 11).astype(jnp.uint8)
    for kind in ("authors_cnn", "cnn"):
        cfg = C.NetworkConfig(kind=kind, hidden=(16,), conv_algorithm="auto")
        cpu = ActorCritic(cfg, 7)
        params = jax.jit(cpu.init)(jax.random.PRNGKey(0), obs[:1])
        ref = jax.jit(cpu.apply)(params, obs)
        monkeypatch.setattr(conv.jax, "default_backend", lambda: "gpu")
        assert conv.conv_algorithm(cfg, (4, 8, 8, 32)) == conv.XLA
        assert conv.conv_algorithm(replace(cfg, conv_algorithm="winograd"),
                                   (4, 8, 8, 32)) == "winograd"
        assert {layer["algorithm"] for layer in conv.conv_layers(cfg, (17, 17, 3))} == {conv.XLA}
        gpu = ActorCritic(cfg, 7)
        shapes = jax.eval_shape(gpu.init, jax.random.PRNGKey(0), obs[:1])
        assert jax.tree.map(jnp.shape, shapes) == jax.tree.map(jnp.shape, params)
        jaxpr = str(jax.make_jaxpr(gpu.apply)(params, obs))
        assert "conv_general_dilated" in jaxpr and "custom_vjp" not in jaxpr
        out = jax.jit(gpu.apply)(params, obs)
        monkeypatch.undo()
        for x, y in zip(jax.tree.leaves(out), jax.tree.leaves(ref), strict=True):
            assert float(jnp.abs(x - y).max()) <= 1e-5 * float(jnp.abs(y).max()), kind


def test_block_dense_is_dense_on_the_flattened_blocks():
    """BlockDense reads Winograd's block layout and gives nn.Dense's value on the
    flattened (H, W, O) output, with nn.Dense's parameters and initialisation, and the
    same gradients (kernel, bias and input), alone and under vmap."""
    import flax.linen as nn

    from artjax.nn.cpu_kernels import BlockDense

    m, th, tw, o = 3, 2, 2, 5
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(8), 3)
    img = jax.random.normal(k1, (2, 4, th * m, tw * m, o))  # (vmap, batch, H, W, O)
    blocks = img.reshape(2, 4, th, m, tw, m, o).transpose(3, 5, 0, 1, 2, 4, 6)
    dense = nn.Dense(7, kernel_init=nn.initializers.variance_scaling(
        0.5, "fan_avg", "truncated_normal"))
    ours = BlockDense(7, 0.5)
    params = dense.init(k2, img[0].reshape(4, -1))
    assert jax.tree.map(lambda a, b: bool(jnp.all(a == b)),
                        ours.init(k2, blocks[:, :, 0]), params) == jax.tree.map(
        lambda _: True, params)
    params = jax.tree.map(lambda p: p + 0.1, params)
    cot = jax.random.normal(k3, (2, 4, 7))

    def ref_loss(p, x, c):
        return jnp.sum(dense.apply(p, x.reshape(x.shape[0], -1)) * c)

    def our_loss(p, b, c):
        return jnp.sum(ours.apply(p, b) * c)

    np.testing.assert_allclose(ours.apply(params, blocks[:, :, 0]),
                               dense.apply(params, img[0].reshape(4, -1)), rtol=1e-5, atol=1e-5)
    g_ref = jax.grad(ref_loss, argnums=(0, 1))(params, img[0], cot[0])
    g_ours = jax.jit(jax.grad(our_loss, argnums=(0, 1)))(params, blocks[:, :, 0], cot[0])
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5),
                 g_ours[0], g_ref[0])
    g_img = g_ours[1].transpose(2, 3, 0, 4, 1, 5).reshape(img[0].shape)
    np.testing.assert_allclose(g_img, g_ref[1], rtol=1e-5, atol=1e-5)
    batched = jax.jit(jax.vmap(jax.grad(our_loss), in_axes=(None, 2, 0)))(params, blocks, cot)
    for i in range(2):
        alone = jax.grad(ref_loss)(params, img[i], cot[i])
        jax.tree.map(lambda a, b, i=i: np.testing.assert_allclose(a[i], b, rtol=1e-5,
                                                                  atol=1e-5), batched, alone)


def test_pooled_product_gradients_under_vmap():
    """The first layer's pooled product takes its gradients by hand (`pooled_product`):
    the same as autodiff of the max of plain products (no ties in random data), alone and
    under vmap (how runs call it)."""
    from artjax.nn.cpu_kernels import pooled_product

    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(9), 3)
    p = jax.random.normal(k1, (3, 4, 40, 12))  # (seeds, offsets, rows, K)
    w = jax.random.normal(k2, (12, 8))
    c = jax.random.normal(k3, (3, 40, 8))

    def plain(ps, w):
        return jnp.max(jnp.stack([q @ w for q in ps]), axis=0)

    def grads(f, p, w, c):
        return jax.grad(lambda p, w: jnp.sum(f(tuple(p), w) * c), argnums=(0, 1))(p, w)

    batched = jax.jit(jax.vmap(lambda p, c: grads(pooled_product, p, w, c)))(p, c)
    for i in range(3):
        np.testing.assert_allclose(pooled_product(tuple(p[i]), w), plain(tuple(p[i]), w),
                                   rtol=1e-6)
        ref = grads(plain, p[i], w, c[i])
        for a, b in zip(batched, ref, strict=True):
            np.testing.assert_allclose(a[i], b, rtol=1e-5, atol=1e-5)
