"""ViT (CLIP / DINOv2 styles) and CLIP TextEncoder: shapes, input checks, masks, bf16."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posa_jax.models import vit as vit_lib
from posa_jax.models.text import TextEncoder
from posa_jax.models.vit import ViT

KEY = jax.random.PRNGKey(0)


def tiny_vit(style, **kw):
    base = dict(style=style, image_size=32, patch_size=8, width=16, depth=2, num_heads=2,
                mlp_dim=24)
    return ViT(**{**base, **kw})


def tiny_text(**kw):
    base = dict(vocab_size=50, context_length=12, width=16, depth=2, num_heads=2, mlp_dim=24,
                embed_dim=8, eos_token_id=49)
    return TextEncoder(**{**base, **kw})


def images(b, h, w, seed=0):
    return jax.random.normal(jax.random.PRNGKey(seed), (b, h, w, 3), jnp.float32)


@pytest.mark.parametrize("style,embed_dim", [("clip", 12), ("dinov2", 0)])
def test_vit_shapes(style, embed_dim):
    model = tiny_vit(style, embed_dim=embed_dim)
    params = model.init(KEY, images(1, 32, 32))
    out = model.apply(params, images(3, 40, 24))  # other grid: positions are resized
    assert out["grid"] == (5, 3)
    assert out["patch_tokens"].shape == (3, 15, 16)
    assert out["cls"].shape == (3, 16)
    assert ("embed" in out) == bool(embed_dim)
    if embed_dim:
        assert out["embed"].shape == (3, embed_dim)
    p = params["params"]
    assert p["pos_embedding"].shape == (1 + 16, 16)
    assert ("bias" in p["patch_embed"]) == (style == "dinov2")
    assert ("pre_norm" in p) == (style == "clip")
    assert ("ls1" in p["block_0"]) == (style == "dinov2")


@pytest.mark.parametrize("shape", [(2, 30, 32, 3), (2, 32, 32, 4), (32, 32, 3)])
def test_vit_rejects_bad_images(shape):
    model = tiny_vit("clip")
    with pytest.raises(ValueError, match=r"images.*patch_size 8.*" + str(shape[-2])):
        model.init(KEY, jnp.zeros(shape, jnp.float32))


def test_text_shapes_and_pooling():
    model = tiny_text()
    ids = np.array([[48, 5, 6, 49, 49, 49], [48, 7, 49, 3, 49, 0]], np.int32)
    params = model.init(KEY, jnp.zeros((1, 12), jnp.int32))
    out = model.apply(params, jnp.asarray(ids))
    assert out["tokens"].shape == (2, 6, 16)
    assert out["embed"].shape == (2, 8)
    # pooled = tokens at the FIRST eos of each row
    np.testing.assert_array_equal(out["pooled"][0], out["tokens"][0, 3])
    np.testing.assert_array_equal(out["pooled"][1], out["tokens"][1, 2])


def test_text_is_causal():
    model = tiny_text()
    a = jnp.asarray([[48, 5, 6, 49, 1, 2]], jnp.int32)
    b = a.at[0, 4:].set(jnp.asarray([30, 31], jnp.int32))
    params = model.init(KEY, a)
    ta, tb = model.apply(params, a)["tokens"], model.apply(params, b)["tokens"]
    np.testing.assert_allclose(ta[:, :4], tb[:, :4], atol=1e-6)
    assert float(jnp.abs(ta[:, 4:] - tb[:, 4:]).max()) > 1e-3


def test_text_rejects_too_long():
    model = tiny_text()
    with pytest.raises(ValueError, match=r"token_ids.*context_length 12"):
        model.init(KEY, jnp.zeros((1, 13), jnp.int32))


@pytest.mark.parametrize("style", ["clip", "dinov2"])
def test_vit_bf16_close_to_fp32(style):
    model = tiny_vit(style, embed_dim=8)
    x = images(2, 32, 32, seed=1)
    params = model.init(KEY, x)
    ref = model.apply(params, x)
    out = tiny_vit(style, embed_dim=8, dtype="bfloat16").apply(params, x)
    for key in ("patch_tokens", "cls", "embed"):
        assert out[key].dtype == jnp.bfloat16
        assert bool(jnp.isfinite(out[key].astype(jnp.float32)).all())
        err = float(jnp.abs(out[key].astype(jnp.float32) - ref[key]).max())
        assert err < 0.1 * float(jnp.abs(ref[key]).max()) + 0.05, (key, err)


def test_text_bf16_close_to_fp32():
    ids = jnp.asarray([[48, 5, 6, 49, 49, 49]], jnp.int32)
    params = tiny_text().init(KEY, ids)
    ref = tiny_text().apply(params, ids)
    out = tiny_text(dtype=jnp.bfloat16).apply(params, ids)
    for key in ("tokens", "pooled", "embed"):
        assert out[key].dtype == jnp.bfloat16
        assert bool(jnp.isfinite(out[key].astype(jnp.float32)).all())
        err = float(jnp.abs(out[key].astype(jnp.float32) - ref[key]).max())
        assert err < 0.1 * float(jnp.abs(ref[key]).max()) + 0.05, (key, err)


def test_attention_impl_xla_matches_default():
    x = images(1, 32, 32)
    params = tiny_vit("dinov2").init(KEY, x)
    a = tiny_vit("dinov2").apply(params, x)["patch_tokens"]
    b = tiny_vit("dinov2", attention_impl="xla").apply(params, x)["patch_tokens"]
    np.testing.assert_allclose(a, b, atol=1e-6)
    # 'auto' is cuDNN's kernel only on a GPU in 16-bit: XLA's here, the same numbers
    c = tiny_vit("dinov2", attention_impl="auto").apply(params, x)["patch_tokens"]
    np.testing.assert_array_equal(b, c)
    assert vit_lib.resolve_impl("auto", jnp.bfloat16) == (
        "cudnn" if jax.default_backend() == "gpu" else "xla")
    assert vit_lib.resolve_impl("auto", jnp.float32) == "xla"
    assert vit_lib.resolve_impl("cudnn", jnp.float32) == "cudnn"


def test_padded_attention_matches_unpadded():
    """The fallback for shapes cuDNN refuses (odd ViT lengths, the flow's 30 queries over 135
    memory tokens): zero-padding the queries and the keys to a multiple of 2 or 64 with the
    padded keys masked gives the unpadded attention (self and cross: values and gradients;
    causal, as in the text tower: values)."""
    rng = np.random.default_rng(0)
    draw = lambda n: jnp.asarray(rng.normal(size=(2, n, 3, 8)), jnp.float32)  # noqa: E731
    q, k, v = draw(13), draw(13), draw(13)
    kc, vc = draw(27), draw(27)     # cross-attention: 13 queries over 27 keys
    for multiple in vit_lib.PAD_MULTIPLES:
        pad = lambda *a, causal=False: vit_lib._padded_attention(  # noqa: E731
            *a, causal, None, multiple)
        for causal in (False, True):
            ref = jax.nn.dot_product_attention(q, k, v, is_causal=causal)
            out = pad(q, k, v, causal=causal)
            assert out.shape == ref.shape
            np.testing.assert_allclose(out, ref, atol=1e-5)
        ref = jax.nn.dot_product_attention(q, kc, vc)
        np.testing.assert_allclose(pad(q, kc, vc), ref, atol=1e-5)
        g_ref = jax.grad(lambda *a: jax.nn.dot_product_attention(*a).sum(), (0, 1, 2))(q, kc, vc)
        g = jax.grad(lambda *a: pad(*a).sum(), (0, 1, 2))(q, kc, vc)
        for a, b in zip(g, g_ref):
            np.testing.assert_allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="causal attention needs as many queries"):
        vit_lib._padded_attention(q, kc, vc, True, None)
    np.testing.assert_allclose(vit_lib.attend(q, k, v, False, None),
                               jax.nn.dot_product_attention(q, k, v), atol=0)


def test_stream_padding_rule():
    """One token for an odd length where the attention is cuDNN's, none otherwise (auto); a
    forced multiple pads to it; a negative one is refused."""
    bf16 = jnp.bfloat16
    assert vit_lib.stream_padding(145, "cudnn", bf16) == 1
    assert vit_lib.stream_padding(146, "cudnn", bf16) == 0
    assert vit_lib.stream_padding(145, None, bf16) == 0
    assert vit_lib.stream_padding(145, "auto", jnp.float32) == 0   # XLA's for float32
    assert vit_lib.stream_padding(145, None, jnp.float32, 4) == 3
    assert vit_lib.stream_padding(145, "cudnn", bf16, 1) == 0
    with pytest.raises(ValueError, match="token_multiple must be >= 0"):
        vit_lib.stream_padding(145, None, bf16, -1)


@pytest.mark.parametrize("tower", ["clip", "dinov2", "text"])
def test_tokens_padded_once_give_the_same_outputs_and_gradients(tower):
    """A tower whose token sequence (17 patches and class, 7 ids) is padded once before its
    blocks, the padding masked as keys and sliced off after them (what a cuDNN run does for an
    odd length), gives the unpadded tower's outputs and parameter gradients."""
    if tower == "text":
        make = lambda m: tiny_text(token_multiple=m)  # noqa: E731
        x = jnp.asarray([[48, 5, 6, 49, 49, 49, 49], [48, 7, 8, 9, 10, 49, 0]], jnp.int32)
        n, keys = 7, ("tokens", "pooled", "embed")
    else:
        make = lambda m: tiny_vit(tower, token_multiple=m, embed_dim=8 * (tower == "clip"))  # noqa
        x, n = images(2, 32, 32), 17
        keys = ("patch_tokens", "cls") + (("embed",) if tower == "clip" else ())
    params = make(1).init(KEY, x)

    def loss(p, m):
        out = make(m).apply(p, x)
        return sum(jnp.sum(jnp.sin(out[k])) for k in keys), out

    (ref, ref_out), g_ref = jax.value_and_grad(loss, has_aux=True)(params, 1)
    (val, out), g = jax.value_and_grad(loss, has_aux=True)(params, 4)
    for k in keys:
        assert out[k].shape == ref_out[k].shape
        np.testing.assert_allclose(out[k], ref_out[k], atol=2e-5)
    np.testing.assert_allclose(val, ref, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-5)
    # the blocks did run on the padded sequence: [2, 8 (n rounded up to 4), 16] tokens
    padded = f"[2,{-(-n // 4) * 4},16]"
    assert padded in str(jax.make_jaxpr(lambda p: loss(p, 4))(params))
    assert padded not in str(jax.make_jaxpr(lambda p: loss(p, 1))(params))


def test_normalize_images():
    px = np.array([[[[0, 255, 128]]]], np.uint8)  # [1, 1, 1, 3]
    out = vit_lib.normalize_images(px, vit_lib.CLIP_MEAN, vit_lib.CLIP_STD)
    assert out.dtype == jnp.float32 and out.shape == (1, 1, 1, 3)
    mean, std = np.array(vit_lib.CLIP_MEAN), np.array(vit_lib.CLIP_STD)
    want = (np.array([0, 255, 128]) / 255.0 - mean) / std
    np.testing.assert_allclose(out[0, 0, 0], want, rtol=1e-6)


def test_bicubic_resize_properties():
    for n_in, n_out in [(4, 6), (6, 4), (14, 16), (37, 16)]:
        m = vit_lib.bicubic_matrix(n_in, n_out)
        assert m.shape == (n_out, n_in)
        np.testing.assert_allclose(m.sum(axis=1), 1.0, atol=1e-12)  # constants are kept
    np.testing.assert_allclose(vit_lib.bicubic_matrix(5, 5), np.eye(5), atol=1e-12)
    pos = jax.random.normal(KEY, (16, 3))
    assert vit_lib.resize_pos_embedding(pos, (4, 4), (4, 4)) is pos
    assert vit_lib.resize_pos_embedding(pos, (4, 4), (6, 5)).shape == (30, 3)


@pytest.mark.parametrize("which", ["clip", "text"])
def test_scanned_blocks_match_the_unrolled_ones(which):
    """``scan=True`` (one lax.scan over the stacked blocks) on the unrolled model's own
    parameters: the same outputs and gradients to float rounding; init makes the same tree."""
    if which == "text":
        make = lambda scan: tiny_text(depth=3, scan=scan)  # noqa: E731
        x = jnp.asarray(np.random.default_rng(0).integers(0, 49, (2, 12)), jnp.int32)
        key = "tokens"
    else:
        make = lambda scan: tiny_vit(which, depth=3, scan=scan)  # noqa: E731
        x, key = images(2, 32, 32), "patch_tokens"
    params = make(False).init(KEY, x)
    assert jax.tree.structure(make(True).init(KEY, x)) == jax.tree.structure(params)
    outs = [jax.jit(lambda p, m=make(s): m.apply(p, x)[key])(params) for s in (False, True)]
    np.testing.assert_allclose(outs[1], outs[0], rtol=1e-5, atol=1e-5)
    grads = [jax.jit(jax.grad(lambda p, m=make(s): jnp.sum(m.apply(p, x)[key] ** 2)))(params)
             for s in (False, True)]
    for a, b in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1])):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_token_embed_one_hot_equals_the_gather_with_its_gradient(dtype, monkeypatch):
    """A small vocabulary is looked up by a one-hot matmul: the same rows exactly as the gather
    of a larger one (the parameter is the same), and the same gradient of the table."""
    from posa_jax.models import text as text_lib
    ids = jnp.array([[3, 49, 0, 0, 0], [7, 7, 2, 49, 0]], jnp.int32)
    embed = text_lib.TokenEmbed(50, 16, dtype)
    params = embed.init(KEY, ids)
    assert params["params"]["embedding"].shape == (50, 16)
    weights = jax.random.normal(jax.random.PRNGKey(1), (2, 5, 16), jnp.float32)

    def run():
        def f(p):
            out = embed.apply(p, ids)
            return jnp.sum(out.astype(jnp.float32) * weights), out
        return jax.grad(f, has_aux=True)(params)

    grad_hot, out_hot = run()
    monkeypatch.setattr(text_lib, "ONE_HOT_VOCAB", 10)   # this vocabulary now gathers
    grad_take, out_take = run()
    assert out_hot.dtype == dtype
    np.testing.assert_array_equal(np.asarray(out_hot, np.float32), np.asarray(out_take, np.float32))
    np.testing.assert_array_equal(
        np.asarray(out_hot, np.float32),
        np.asarray(params["params"]["embedding"], np.float32)[np.asarray(ids)].astype(
            jnp.dtype(dtype)).astype(np.float32))
    # in bfloat16 the gather's scatter-add sums in bfloat16, the matmul in float32
    tol = 1e-6 if dtype == jnp.float32 else 1e-2
    np.testing.assert_allclose(grad_hot["params"]["embedding"],
                               grad_take["params"]["embedding"], rtol=tol, atol=tol)
