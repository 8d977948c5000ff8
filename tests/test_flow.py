"""The flow transformer's shapes and the Euler sampler against closed-form fields."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posa_jax.models.flow import FlowTransformer, euler_sample, loop_params, step_times, \
    timestep_embedding
from posa_jax.models.vit import attend


def test_euler_integrates_constant_field_exactly():
    z0 = jnp.arange(12.0).reshape(2, 3, 2)
    c = jnp.full_like(z0, 0.37)
    x1 = euler_sample(lambda x, tau: c, z0, 10)
    np.testing.assert_allclose(x1, z0 + 0.37, rtol=0, atol=1e-5)


def test_euler_reaches_target_of_straight_line_field():
    """v(x, tau) = (A - x) / (1 - tau) is the rectified-flow field of a straight path to A;
    Euler steps stay on the line, so 10 steps land on A exactly (up to float error)."""
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.normal(size=(4, 30, 17)), jnp.float32)
    z0 = jnp.asarray(rng.normal(size=(4, 30, 17)), jnp.float32)
    field = lambda x, tau: (a - x) / (1.0 - tau)[:, None, None]
    np.testing.assert_allclose(euler_sample(field, z0, 10), a, atol=1e-5)
    # and the midpoint after 5 of 10 steps is halfway
    half = euler_sample(lambda x, tau: (a - z0), z0, 5)
    np.testing.assert_allclose(half, a, atol=1e-5)


def test_unrolled_sampler_matches_the_loop():
    """unroll=True is straight-line code (no while loop in the program), same numbers."""
    z0 = jnp.linspace(-1.0, 1.0, 6).reshape(2, 3)
    field = lambda x, tau: jnp.sin(x) * (1.0 + tau[:, None])  # noqa: E731
    loop = euler_sample(field, z0, 10)
    np.testing.assert_allclose(euler_sample(field, z0, 10, unroll=True), loop, atol=1e-6)
    text = jax.jit(lambda z: euler_sample(field, z, 10, unroll=True)).lower(z0).as_text()
    assert "while" not in text


def test_euler_linear_field_in_tau_matches_riemann_sum():
    """v = tau: exact integral 1/2, left Riemann sum with N steps gives (N-1)/(2N)."""
    z0 = jnp.zeros((1, 1))
    x1 = euler_sample(lambda x, tau: jnp.broadcast_to(tau[:, None], x.shape), z0, 10)
    np.testing.assert_allclose(x1, [[9 / 20]], atol=1e-6)


def test_inpainting_pins_known_entries_and_conditions_the_rest():
    """Known entries (w = 1) ride their straight path to the known value and come out exact;
    the others integrate a field that reads the known entry: v_j = x_0, so with 10 steps
    x_j(1) = z0_j + sum_k dt ((1 - k dt) z0_0 + k dt K) (closed form)."""
    n, dt = 10, 0.1
    z0 = jnp.asarray([[0.3, -1.0, 2.0]])
    known = jnp.asarray([[1.5, 9.0, 9.0]])           # only entry 0 is pinned
    w = jnp.asarray([[1.0, 0.0, 0.0]])
    field = lambda x, tau: jnp.broadcast_to(x[:, :1], x.shape)  # noqa: E731
    x1 = np.asarray(euler_sample(field, z0, n, known=known, weights=w))
    taus = np.arange(n) * dt
    drift = np.sum(dt * ((1 - taus) * 0.3 + taus * 1.5))
    np.testing.assert_allclose(x1, [[1.5, -1.0 + drift, 2.0 + drift]], atol=1e-5)
    # all weights 1: the sample is the known chunk; all 0: the plain sampler
    full = euler_sample(field, z0, n, known=known, weights=jnp.ones_like(w))
    np.testing.assert_allclose(full, known, atol=1e-6)
    np.testing.assert_array_equal(euler_sample(field, z0, n, known=known, weights=0 * w),
                                  euler_sample(field, z0, n))
    with pytest.raises(ValueError, match="both known and weights"):
        euler_sample(field, z0, n, known=known)


def test_timestep_embedding_shape_and_range():
    e = timestep_embedding(jnp.array([0.0, 0.5, 1.0]), 33)
    assert e.shape == (3, 33)
    assert float(jnp.abs(e).max()) <= 1.0


@pytest.mark.parametrize("causal", [False, True])
def test_flow_transformer_shapes_and_cross_attention(causal):
    model = FlowTransformer(action_dim=17, chunk=30, width=32, depth=2, num_heads=4,
                            causal=causal)
    x = jnp.zeros((2, 30, 17))
    tau = jnp.array([0.1, 0.9])
    obs = jnp.ones((2, 7, 12))
    params = model.init(jax.random.key(0), x, tau, obs)
    v, inter = model.apply(params, x, tau, obs, mutable=["intermediates"])
    assert v.shape == (2, 30, 17) and v.dtype == jnp.float32
    (w,) = inter["intermediates"]["block1"]["cross_attn_weights"]
    assert w.shape == (2, 30, 8)  # memory = 7 obs tokens + 1 time token
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-5)
    with pytest.raises(ValueError, match="chunk"):
        model.apply(params, jnp.zeros((2, 29, 17)), tau, obs)


@pytest.mark.parametrize("adaln", [False, True])
def test_memory_padded_once_gives_the_same_velocity_and_gradients(adaln):
    """The training memory (6 observation tokens and the time token: 7) padded once to 8, the
    padding masked in every cross-attention (what a cuDNN run does for an odd memory), gives
    the unpadded velocity, the last block's cross-attention weights over the 7 real keys, and
    the same parameter gradients."""
    make = lambda m: FlowTransformer(action_dim=17, chunk=30, width=32, depth=2,  # noqa: E731
                                     num_heads=4, adaln=adaln, global_tokens=adaln,
                                     token_multiple=m)
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(2, 30, 17)), jnp.float32)
    tau = jnp.array([0.3, 0.8])
    obs = jnp.asarray(rng.normal(size=(2, 6, 12)), jnp.float32)
    params = make(1).init(jax.random.key(0), x, tau, obs)
    if adaln:  # adaLN-Zero starts as the identity: give its gates something to pass
        params = jax.tree.map(lambda a: a + 0.05 * jnp.cos(jnp.arange(a.size)).reshape(a.shape),
                              params)

    def loss(p, m):
        v, inter = make(m).apply(p, x, tau, obs, mutable=["intermediates"])
        return jnp.sum(jnp.sin(v)), (v, inter["intermediates"]["block1"]["cross_attn_weights"])

    (ref, (v_ref, w_ref)), g_ref = jax.value_and_grad(loss, has_aux=True)(params, 1)
    (val, (v, w)), g = jax.value_and_grad(loss, has_aux=True)(params, 2)
    np.testing.assert_allclose(v, v_ref, atol=1e-5)
    assert w[0].shape == w_ref[0].shape == (2, 30, 7)
    np.testing.assert_allclose(w[0], w_ref[0], atol=1e-6)
    np.testing.assert_allclose(val, ref, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    assert "[2,8,32]" in str(jax.make_jaxpr(lambda p: loss(p, 2))(params))
    assert "[2,8,32]" not in str(jax.make_jaxpr(lambda p: loss(p, 1))(params))


def test_observation_memory_cache_gives_the_uncached_velocity():
    """FlowTransformer.memory-style cache (memory_only=True once, then memory=...) computes the
    same velocity and cross-attention weights as the uncached call, on the same parameters."""
    model = FlowTransformer(action_dim=17, chunk=30, width=32, depth=2, num_heads=4)
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(2, 30, 17)), jnp.float32)
    tau = jnp.array([0.2, 0.7])
    obs = jnp.asarray(rng.normal(size=(2, 7, 12)), jnp.float32)
    params = model.init(jax.random.key(0), x, tau, obs)
    assert set(params["params"]) >= {"obs_proj", "memory_pos", "mem_norm", "block0", "block1"}
    ref, inter = model.apply(params, x, tau, obs, mutable=["intermediates"])
    memory = model.apply(params, None, None, obs, memory_only=True)
    assert len(memory) == 2 and memory[0][0].shape == (2, 7, 4, 8)
    v, inter_c = model.apply(params, x, tau, None, memory=memory, mutable=["intermediates"])
    np.testing.assert_allclose(v, ref, atol=1e-5)
    np.testing.assert_allclose(inter_c["intermediates"]["block1"]["cross_attn_weights"][0],
                               inter["intermediates"]["block1"]["cross_attn_weights"][0],
                               atol=1e-6)


def _four_blocks_and_memory(scan: bool, seed: int):
    """A 4-block flow, its inputs x [2, 30, 17] and obs [2, 7, 12], params, the observation
    cache, and the rng that drew the inputs."""
    model = FlowTransformer(action_dim=17, chunk=30, width=32, depth=4, num_heads=4, scan=scan)
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(2, 30, 17)), jnp.float32)
    obs = jnp.asarray(rng.normal(size=(2, 7, 12)), jnp.float32)
    params = model.init(jax.random.key(0), x, jnp.zeros(2), obs)
    memory = model.apply(params, None, None, obs, memory_only=True)
    return model, x, obs, params, memory, rng


@pytest.mark.parametrize("scan", [False, True])
def test_step_cache_gives_the_velocity_at_each_step(scan):
    """The step cache (the time token's keys and values at every sampler time, joined to the
    observation cache before the loop) gives, from its n-th entry alone, the velocity at the
    n-th time, with the last block's cross-attention weights; adaLN refuses it."""
    model, x, obs, params, memory, _ = _four_blocks_and_memory(scan, 3)
    taus = step_times(5)
    # the times euler_sample hands an indexed field: x_1[:, k] = dt * (tau_k / dt)
    seen = euler_sample(lambda z, tau, k: jnp.zeros_like(z).at[:, k].set(tau * 5.0),
                        jnp.zeros((1, 5)), 5, indexed=True)
    np.testing.assert_allclose(seen[0], taus, rtol=1e-6)
    np.testing.assert_allclose(taus, [0.0, 0.2, 0.4, 0.6, 0.8], rtol=1e-6)
    steps = model.apply(params, None, taus, None, memory=memory, step_memory=True)
    assert len(steps) == 4 and steps[0][0].shape == (5, 2, 8, 4, 8)
    for n in (0, 3):
        tau = jnp.full((2,), taus[n])
        ref, inter = model.apply(params, x, tau, obs, mutable=["intermediates"])
        kv = jax.tree.map(lambda a: a[n], steps)
        v, inter_c = model.apply(params, x, None, None, step_kv=kv, mutable=["intermediates"])
        np.testing.assert_allclose(v, ref, atol=1e-5)
        np.testing.assert_allclose(inter_c["intermediates"]["block3"]["cross_attn_weights"][0],
                                   inter["intermediates"]["block3"]["cross_attn_weights"][0],
                                   atol=1e-6)
    ada = FlowTransformer(action_dim=17, chunk=30, width=32, depth=2, num_heads=4, adaln=True)
    p_ada = ada.init(jax.random.key(0), x, jnp.zeros(2), obs)
    with pytest.raises(ValueError, match="adaln off"):
        ada.apply(p_ada, None, taus, None, memory=memory[:2], step_memory=True)


@pytest.mark.parametrize("scan", [False, True])
def test_padded_step_cache_gives_the_same_velocity(scan):
    """The step cache's keys zero-padded to a multiple (``key_multiple``) and masked in every
    cross-attention: the velocity and the last block's weights (over the real keys) of the
    unpadded cache, to rounding; ``vit.attend`` with ``kv_len`` likewise ignores the padding."""
    model, x, obs, params, memory, rng = _four_blocks_and_memory(scan, 5)
    taus = step_times(3)
    plain = model.apply(params, None, taus, None, memory=memory, step_memory=True)
    padded = model.apply(params, None, taus, None, memory=memory, step_memory=True,
                         key_multiple=16)
    assert plain[0][0].shape == (3, 2, 8, 4, 8) and padded[0][0].shape == (3, 2, 16, 4, 8)
    np.testing.assert_array_equal(padded[1][1][:, :, :8], plain[1][1])
    assert not np.any(padded[1][0][:, :, 8:])
    for n in (0, 2):
        entry = lambda cache: jax.tree.map(lambda a: a[n], cache)  # noqa: E731
        ref, inter = model.apply(params, x, None, None, step_kv=entry(plain),
                                 mutable=["intermediates"])
        v, inter_p = model.apply(params, x, None, None, step_kv=entry(padded),
                                 mutable=["intermediates"])
        np.testing.assert_allclose(v, ref, atol=1e-6)
        w = inter_p["intermediates"]["block3"]["cross_attn_weights"][0]
        assert w.shape == (2, 30, 8)
        np.testing.assert_allclose(w, inter["intermediates"]["block3"]["cross_attn_weights"][0],
                                   atol=1e-7)
    q, k, v = (jnp.asarray(rng.normal(size=s), jnp.float32)
               for s in ((2, 30, 4, 8), (2, 16, 4, 8), (2, 16, 4, 8)))
    np.testing.assert_allclose(attend(q, k, v, False, None, kv_len=9),
                               attend(q, k[:, :9], v[:, :9], False, None), atol=1e-6)
    assert not np.allclose(attend(q, k, v, False, None),
                           attend(q, k[:, :9], v[:, :9], False, None))


@pytest.mark.parametrize("fused", [False, True])
def test_loop_params_give_the_same_velocity_bit_for_bit(fused):
    """``loop_params``: the Dense weights and action positions in bfloat16, the head and the
    LayerNorms in float32 (with ``fused``, the self-attentions' q, k, v laid side by side too),
    and a bfloat16 flow (adaLN, both caches' paths) computes the same velocity from them, bit
    for bit (and not from every leaf in bfloat16)."""
    model = FlowTransformer(action_dim=17, chunk=30, width=32, depth=2, num_heads=4,
                            adaln=True, global_tokens=2, dtype=jnp.bfloat16, fused_qkv=fused)
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.normal(size=(2, 30, 17)), jnp.float32)
    tau = jnp.array([0.2, 0.7])
    obs = jnp.asarray(rng.normal(size=(2, 7, 12)), jnp.float32)
    params = model.init(jax.random.key(0), x, tau, obs)["params"]
    # adaLN starts at zero (the blocks the identity): every weight moved off its init
    leaves, tree = jax.tree.flatten(params)
    params = jax.tree.unflatten(tree, [a + 0.05 * rng.normal(size=a.shape).astype(a.dtype)
                                       for a in leaves])
    cast = loop_params(params, jnp.bfloat16, fused)
    assert ("query+key+value" in cast["block0"]["self_attn"]) == fused
    assert "query+key+value" not in cast["block0"]["cross_attn"]
    assert cast["block0"]["self_attn"]["query"]["kernel"].dtype == jnp.bfloat16
    assert cast["block1"]["fc2"]["bias"].dtype == jnp.bfloat16
    assert cast["action_pos"].dtype == jnp.bfloat16
    assert cast["head"]["kernel"].dtype == jnp.float32
    assert cast["ln_f"]["scale"].dtype == cast["mem_norm"]["bias"].dtype == jnp.float32
    assert loop_params(params, jnp.float32) is params
    velocity = jax.jit(lambda p: model.apply({"params": p}, x, tau, obs))
    np.testing.assert_array_equal(velocity(cast), velocity(params))
    # the LayerNorms' float32 matters: every leaf in bfloat16 moves the velocity
    every = jax.tree.map(lambda a: a.astype(jnp.bfloat16), params)
    assert not np.array_equal(velocity(every), velocity(params))
    # fused: the q, k, v weights read side by side, not concatenated at each call
    joins = lambda p: str(jax.make_jaxpr(  # noqa: E731
        lambda q: model.apply({"params": q}, x, tau, obs))(p)).count("concatenate")
    assert joins(params) - joins(cast) == (4 if fused else 0)  # kernel and bias, 2 blocks
    plain = FlowTransformer(action_dim=17, chunk=30, width=32, depth=2, num_heads=4,
                            dtype=jnp.bfloat16, fused_qkv=fused)
    p2 = plain.init(jax.random.key(1), x, tau, obs)["params"]
    memory = plain.apply({"params": p2}, None, None, obs, memory_only=True)
    steps = plain.apply({"params": p2}, None, step_times(3), None, memory=memory,
                        step_memory=True)
    kv = jax.tree.map(lambda a: a[1], steps)
    step_v = jax.jit(lambda p: plain.apply({"params": p}, x, None, None, step_kv=kv))
    np.testing.assert_array_equal(step_v(loop_params(p2, jnp.bfloat16, fused)), step_v(p2))


@pytest.mark.parametrize("adaln", [False, True])
def test_scanned_blocks_match_the_unrolled_ones(adaln):
    """``scan=True``: all blocks but the last (which sows the cross-attention weights) as one
    lax.scan, on the unrolled model's parameters: the same velocity, memory-cached velocity,
    weights and gradients to rounding."""
    make = lambda scan: FlowTransformer(action_dim=17, chunk=30, width=32, depth=4,  # noqa
                                        num_heads=4, adaln=adaln, global_tokens=2 * adaln,
                                        scan=scan)
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(2, 30, 17)), jnp.float32)
    tau = jnp.array([0.3, 0.9])
    obs = jnp.asarray(rng.normal(size=(2, 7, 12)), jnp.float32)
    params = make(False).init(jax.random.key(0), x, tau, obs)
    assert jax.tree.structure(make(True).init(jax.random.key(0), x, tau, obs)) == \
        jax.tree.structure(params)

    def run(scan):
        m = make(scan)
        v, inter = m.apply(params, x, tau, obs, mutable=["intermediates"])
        out = [v, inter["intermediates"]["block3"]["cross_attn_weights"][0]]
        if not adaln:  # the memory cache (adaLN reads the observation tokens instead)
            memory = m.apply(params, None, None, obs, memory_only=True)
            out.append(m.apply(params, x, tau, None, memory=memory))
        g = jax.grad(lambda p: jnp.sum(m.apply(p, x, tau, obs) ** 2))(params)
        return out, g

    (ref, g_ref), (got, g_got) = jax.jit(lambda: run(False))(), jax.jit(lambda: run(True))()
    for a, b in zip(ref, got):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g_got)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4)
