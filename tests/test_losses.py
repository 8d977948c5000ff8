"""Closed-form tests for posa_jax.losses (focal, contrastive, flow matching, combination)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posa_jax import losses


def _np_focal(p, y, gamma=2.0):
    return np.abs(y - p) ** gamma * -(y * np.log(p) + (1 - y) * np.log(1 - p))


def _np_contrastive(z, g, log_tau, valid=None):
    n = len(z)
    valid = np.ones(n, bool) if valid is None else valid
    vals = []
    for m in range(n):
        for k in range(n):
            if m == k or not (valid[m] and valid[k]):
                continue
            s = z[m] @ z[k] / np.exp(log_tau)
            y = float(g[m] == g[k])
            sig = 1.0 / (1.0 + np.exp(-s))
            vals.append(-(y * np.log(sig) + (1 - y) * np.log(1 - sig)))
    return np.mean(vals) if vals else 0.0


P = np.array([[0.2, 0.9], [0.6, 0.05]], np.float32)
Y = np.array([[0.0, 1.0], [0.8, 0.1]], np.float32)


def test_focal_hand_values():
    got = jax.jit(losses.focal_loss)(P, Y)
    np.testing.assert_allclose(got, _np_focal(P, Y).mean(), rtol=1e-5)
    # One element by hand: p = 0.2, y = 0 -> 0.2^2 * -log(0.8).
    np.testing.assert_allclose(
        losses.focal_loss(P[:1, :1], Y[:1, :1]), 0.04 * -np.log(0.8), rtol=1e-5
    )
    # gamma = 0 is plain BCE.
    bce = -(Y * np.log(P) + (1 - Y) * np.log(1 - P))
    np.testing.assert_allclose(losses.focal_loss(P, Y, gamma=0.0), bce.mean(), rtol=1e-5)


def test_focal_binary_reduces_to_lin():
    p = np.array([0.3, 0.7], np.float32)
    y = np.array([1.0, 0.0], np.float32)
    lin = np.array([(1 - 0.3) ** 2 * -np.log(0.3), 0.7**2 * -np.log(1 - 0.7)])
    np.testing.assert_allclose(losses.focal_loss(p, y), lin.mean(), rtol=1e-5)


def test_focal_zero_at_target_and_grad_finite():
    y = jnp.asarray(Y)
    np.testing.assert_allclose(losses.focal_loss(y, y), 0.0, atol=1e-7)
    logit_y = jnp.log(jnp.array([0.3, 0.5, 0.8])) - jnp.log1p(-jnp.array([0.3, 0.5, 0.8]))
    g = jax.grad(losses.focal_loss_with_logits)(logit_y, jax.nn.sigmoid(logit_y))
    assert np.all(np.isfinite(g)) and np.allclose(g, 0.0, atol=1e-6)
    # Soft target: larger than zero away from p = y on either side.
    assert losses.focal_loss(jnp.array([0.5]), jnp.array([0.7])) > 0
    assert losses.focal_loss(jnp.array([0.9]), jnp.array([0.7])) > 0


def test_focal_logits_matches_probs_and_is_stable():
    x = np.log(P) - np.log1p(-P)
    got = jax.jit(losses.focal_loss_with_logits)(x, Y)
    np.testing.assert_allclose(got, _np_focal(P, Y).mean(), rtol=1e-4)
    big = jnp.array([100.0, -100.0, 100.0, -100.0])
    tgt = jnp.array([1.0, 0.0, 0.0, 1.0])
    val, g = jax.value_and_grad(losses.focal_loss_with_logits)(big, tgt)
    np.testing.assert_allclose(val, (0 + 0 + 100 + 100) / 4, rtol=1e-4)  # (1)^2 * 100 each wrong
    assert np.all(np.isfinite(g))


def test_focal_target_mass_reduction():
    """reduction="target_mass": the masked sum over the masked targets' sum (closed form), 0
    with no target mass; an unknown reduction is refused."""
    logits = jnp.asarray(np.log(P / (1 - P)), jnp.float32)
    mask = np.array([[True, False], [True, True]])
    fl = _np_focal(P, Y)
    want = (fl * mask).sum() / (Y * mask).sum()
    got = losses.focal_loss_with_logits(logits, Y, mask, reduction="target_mass")
    np.testing.assert_allclose(got, want, rtol=1e-5)
    zero = losses.focal_loss_with_logits(logits, np.zeros_like(Y), mask, reduction="target_mass")
    assert float(zero) == 0.0
    with pytest.raises(ValueError, match="target_mass"):
        losses.focal_loss_with_logits(logits, Y, reduction="sum")


def test_focal_mask():
    mask = np.array([[True, False], [True, False]])
    got = losses.focal_loss(P, Y, mask)
    np.testing.assert_allclose(got, _np_focal(P, Y)[:, 0].mean(), rtol=1e-5)
    # Broadcast mask [2, 1]: first row only; changing masked predictions changes nothing.
    m_row = np.array([[1.0], [0.0]], np.float32)
    a = losses.focal_loss(P, Y, m_row)
    p2 = P.copy()
    p2[1] = 0.5
    np.testing.assert_allclose(a, losses.focal_loss(p2, Y, m_row), rtol=1e-6)
    np.testing.assert_allclose(a, _np_focal(P, Y)[0].mean(), rtol=1e-5)
    # All masked: zero, no NaN in value or gradient.
    none = jnp.zeros((2, 2), bool)
    val, g = jax.jit(jax.value_and_grad(losses.focal_loss_with_logits))(jnp.asarray(P), Y, none)
    assert float(val) == 0.0 and np.all(np.isfinite(g))


Z = np.array([[1.0, 0.0], [0.8, 0.6], [0.0, 1.0]], np.float32)
G = np.array([0, 0, 1], np.int32)


def test_contrastive_hand_values():
    got = jax.jit(losses.contrastive_loss)(Z, G, jnp.float32(np.log(0.5)))
    np.testing.assert_allclose(got, _np_contrastive(Z, G, np.log(0.5)), rtol=1e-5)
    # By hand, tau = 1: s01 = 0.8 (y=1), s02 = 0 (y=0), s12 = 0.6 (y=0); each pair twice.
    sp = lambda s: np.log1p(np.exp(s))  # noqa: E731  softplus
    hand = (sp(-0.8) + sp(0.0) + sp(0.6)) / 3
    np.testing.assert_allclose(losses.contrastive_loss(Z, G, 0.0), hand, rtol=1e-5)


def test_contrastive_valid_and_degenerate():
    valid = np.array([True, False, True])
    got = losses.contrastive_loss(Z, G, 0.0, valid)
    np.testing.assert_allclose(got, _np_contrastive(Z, G, 0.0, valid), rtol=1e-5)
    np.testing.assert_allclose(got, losses.contrastive_loss(Z[[0, 2]], G[[0, 2]], 0.0), rtol=1e-6)
    one = np.array([True, False, False])
    val, g = jax.value_and_grad(losses.contrastive_loss)(jnp.asarray(Z), G, 0.0, one)
    assert float(val) == 0.0 and np.all(np.isfinite(g))
    assert float(losses.contrastive_loss(Z[:1], G[:1], 0.0)) == 0.0


def test_contrastive_symmetric_and_alignment():
    rng = np.random.default_rng(1)
    z = rng.normal(size=(6, 4)).astype(np.float32)
    g = np.array([0, 1, 2, 0, 1, 2], np.int32)
    perm = rng.permutation(6)
    base = losses.contrastive_loss(z, g, 0.0)
    np.testing.assert_allclose(losses.contrastive_loss(z[perm], g[perm], 0.0), base, rtol=1e-5)
    # Same-group rows aligned (one-hot per group, scaled) beat random embeddings.
    aligned = 3.0 * np.eye(4, dtype=np.float32)[g]
    assert losses.contrastive_loss(aligned, g, 0.0) < base
    assert losses.contrastive_loss(aligned, g, 0.0) < losses.contrastive_loss(aligned[perm], g, 0.0)


def test_contrastive_embeddings_parts_and_padding():
    rng = np.random.default_rng(2)
    f_x = rng.normal(size=(3, 4)).astype(np.float32) * 10
    f_e = rng.normal(size=(4,)).astype(np.float32) * 10
    v_end = rng.normal(size=(3, 5)).astype(np.float32) * 30
    v_obj = np.zeros((3, 5), np.float32)  # e.g. positive_mean with no positives
    end_valid = np.array([True, False, True])
    obj_valid = np.array([True, True, False])
    fn = jax.jit(losses.contrastive_embeddings)
    z = fn(f_x, f_e, v_end, end_valid, v_obj, obj_valid)
    assert z.shape == (3, 2 * 4 + 2 * 5) and z.dtype == jnp.float32
    norms = lambda a: np.linalg.norm(a, axis=-1)  # noqa: E731
    np.testing.assert_allclose(norms(z[:, :4]), 1.0, rtol=1e-5)
    np.testing.assert_allclose(norms(z[:, 4:8]), [1, 0, 1], atol=1e-5)
    np.testing.assert_allclose(norms(z[:, 8:13]), [1, 0, 1], atol=1e-5)
    np.testing.assert_array_equal(z[:, 13:], 0.0)  # zero v_obj stays zero, no NaN
    raw = losses.contrastive_embeddings(f_x, f_e, v_end, end_valid, v_obj, obj_valid, False)
    np.testing.assert_allclose(raw[0, :4], f_x[0])
    g = jax.grad(lambda v: jnp.sum(fn(f_x, f_e, v_end, end_valid, v, obj_valid)))(v_obj)
    assert np.all(np.isfinite(g))


def test_flow_interpolate_and_loss():
    rng = np.random.default_rng(3)
    z0 = rng.normal(size=(2, 3, 4)).astype(np.float32)
    a = rng.normal(size=(2, 3, 4)).astype(np.float32)
    tau = np.array([0.0, 1.0], np.float32)
    x, v = jax.jit(losses.flow_interpolate)(z0, a, tau)
    np.testing.assert_allclose(x[0], z0[0], rtol=1e-6)
    np.testing.assert_allclose(x[1], a[1], rtol=1e-6)
    np.testing.assert_allclose(v, a - z0, rtol=1e-6)
    x5, _ = losses.flow_interpolate(z0, a, np.array([0.25, 0.5], np.float32))
    np.testing.assert_allclose(x5[0], 0.75 * z0[0] + 0.25 * a[0], rtol=1e-5, atol=1e-6)
    fl = jax.jit(losses.flow_loss)
    assert float(fl(v, v)) == 0.0
    np.testing.assert_allclose(fl(v + 2.0, v), 4.0, rtol=1e-6)
    mask = np.array([[True, True, False], [True, False, False]])
    bad = np.asarray(v).copy()
    bad[~mask] += 100.0  # garbage only in masked steps
    assert float(fl(bad, v, mask)) == 0.0
    bad[0, 0, 1] += 3.0  # one valid step, one dim: 9 / (3 valid steps * 4 dims)
    np.testing.assert_allclose(fl(bad, v, mask), 9.0 / 12.0, rtol=1e-5)
    assert float(fl(bad, v, np.zeros((2, 3), bool))) == 0.0


def test_sample_flow_time_range_and_mean():
    key = jax.random.PRNGKey(0)
    t = jax.jit(lambda k: losses.sample_flow_time(k, (100_000,)))(key)
    assert t.dtype == jnp.float32 and t.shape == (100_000,)
    assert float(t.min()) >= 0.001 and float(t.max()) <= 1.0
    # Beta(1.5, 1) mean 0.6 mapped to 0.001 + 0.999 * 0.6; std 0.26 -> s.e. ~ 8e-4.
    np.testing.assert_allclose(float(t.mean()), 0.001 + 0.999 * 0.6, atol=4e-3)
    m = losses.sample_flow_time(key, (100_000,), mirror=True)
    np.testing.assert_allclose(float(m.mean()), 1.0 - (0.001 + 0.999 * 0.6), atol=4e-3)
    assert float(m.min()) >= 0.0 and float(m.max()) <= 0.999 + 1e-6
    u = losses.sample_flow_time(key, (100_000,), a=1.0, b=1.0, t_min=0.2, t_max=0.4)
    np.testing.assert_allclose(float(u.mean()), 0.3, atol=2e-3)


def test_combination_helpers():
    np.testing.assert_allclose(losses.anchor_loss(2.0, 4.0), 3.0)
    np.testing.assert_allclose(losses.anchor_loss(2.0, 4.0, alpha=1.0), 2.0)
    np.testing.assert_allclose(losses.total_loss(1.0, 3.0), 4.0)
    np.testing.assert_allclose(losses.total_loss(1.0, 3.0, lam=0.5), 2.5)
    both = jax.jit(lambda a, f, c: losses.total_loss(a, losses.anchor_loss(f, c)))
    np.testing.assert_allclose(both(1.0, 2.0, 4.0), 1.0 + 0.5 * 2.0 + 0.5 * 4.0)
