"""ViT trunk shared by the CLIP vision tower and DINOv2 (patch embed, pos-emb interpolation).

One module, two styles, chosen by ``ViT.style``:
- ``'clip'``: conv patch embed without bias, class embedding, learned position embedding,
  ``pre_norm`` before the blocks, pre-norm blocks with a quick-GELU MLP, ``final_norm``
  (CLIP's post_layernorm) applied to the class token only, optional ``proj`` (visual
  projection, no bias). ``patch_tokens`` are the last hidden state's patch tokens before any
  final norm, as transformers' ``CLIPVisionModel(...).last_hidden_state[:, 1:]``.
- ``'dinov2'``: conv patch embed with bias, cls token, learned position embedding, pre-norm
  blocks with layer scale on both residual branches and an exact-GELU MLP, ``final_norm``
  applied to every token (``Dinov2Model(...).last_hidden_state``).

Position embeddings: the parameter ``pos_embedding`` [1 + g*g, width] belongs to the native
grid g = image_size // patch_size. An input whose patch grid differs is served by resizing the
patch part of the table with PyTorch's bicubic rule (``F.interpolate(mode='bicubic',
align_corners=False, size=...)``: Keys kernel with a = -0.75, border-clamped taps, no
antialiasing), which is what transformers 5 does for both CLIP (``interpolate_pos_encoding``)
and DINOv2. transformers 5 passes the target ``size`` directly; the original DINOv2 code's
``scale_factor=(g_new + 0.1) / g`` offset is not used there, so it is not used here either
(it would shift values by ~1e-3). The class-token row is never resized. The resize runs in
float32 on the parameters, whatever the compute dtype.

Layers: ``scan`` runs the blocks as one ``lax.scan`` over their parameters stacked along a new
leading axis (``scan_blocks``), so the compiler sees one block instead of ``depth``. The
parameters keep their per-block layout (``block_0`` ...), so checkpoints and the Hugging Face
mapping are the same either way; the numbers match the unrolled loop to float rounding.

Attention goes through ``jax.nn.dot_product_attention``; ``attention_impl`` (None = XLA,
'cudnn', or 'auto': cuDNN's on a GPU in 16-bit, else XLA's) picks the kernel without
touching the parameters. cuDNN's fused kernel does not take
every shape (its training path refuses the odd lengths of a ViT, 197 or 257 tokens, on the
H100's jax 0.11): ``attend`` then retries with the queries and the keys each zero-padded to
an even length, then to a multiple of 64, the padding masked out of the keys, and if cuDNN
refuses all of them, runs XLA's attention, with a warning naming the shape either way.
So that this padding is not redone around every call, a ViT or text tower whose attention
resolves to cuDNN pads its odd token sequence by one token once, before its blocks
(``stream_padding``; ``token_multiple`` forces it either way), masks that token out of every
attention's keys, and slices it off after the blocks: the real tokens' numbers are the same.
"""

from __future__ import annotations

import warnings
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

STYLES = ("clip", "dinov2")


def normalize_images(images: jax.Array, mean: Sequence[float], std: Sequence[float]) -> jax.Array:
    """uint8 pixels [..., H, W, 3] in 0..255 -> float32 (x / 255 - mean) / std, same shape."""
    x = jnp.asarray(images).astype(jnp.float32) / 255.0
    return (x - jnp.asarray(mean, jnp.float32)) / jnp.asarray(std, jnp.float32)


def activation(name: str):
    """Hugging Face activation name -> function ('quick_gelu', 'gelu' exact, tanh variants)."""
    if name == "quick_gelu":
        return lambda x: x * jax.nn.sigmoid(1.702 * x)
    if name == "gelu":
        return lambda x: jax.nn.gelu(x, approximate=False)
    if name in ("gelu_new", "gelu_pytorch_tanh", "gelu_fast"):
        return lambda x: jax.nn.gelu(x, approximate=True)
    raise ValueError(f"unsupported MLP activation {name!r}; expected quick_gelu, gelu, gelu_new")


def _cubic_weights(t: np.ndarray, a: float = -0.75) -> np.ndarray:
    """Keys cubic weights of the 4 taps at offsets -1, 0, 1, 2 for fractions t [N] -> [N, 4]."""
    def near(x):  # |x| <= 1
        return ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0

    def far(x):  # 1 < |x| < 2
        return ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a

    return np.stack([far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)], axis=-1)


def bicubic_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] float64 matrix of PyTorch's 1-D bicubic resize (align_corners=False, size=)."""
    scale = n_in / n_out
    src = (np.arange(n_out, dtype=np.float64) + 0.5) * scale - 0.5  # no clamp for cubic
    base = np.floor(src)
    w = _cubic_weights(src - base)
    m = np.zeros((n_out, n_in), np.float64)
    for k in range(4):
        idx = np.clip(base.astype(np.int64) - 1 + k, 0, n_in - 1)
        np.add.at(m, (np.arange(n_out), idx), w[:, k])
    return m


def resize_pos_embedding(pos: jax.Array, src_grid: tuple[int, int],
                         dst_grid: tuple[int, int]) -> jax.Array:
    """Patch position table [gh*gw, D] on src_grid -> [gh'*gw', D] on dst_grid (float32 bicubic)."""
    if tuple(src_grid) == tuple(dst_grid):
        return pos
    mh = jnp.asarray(bicubic_matrix(src_grid[0], dst_grid[0]), jnp.float32)
    mw = jnp.asarray(bicubic_matrix(src_grid[1], dst_grid[1]), jnp.float32)
    grid = pos.astype(jnp.float32).reshape(src_grid[0], src_grid[1], -1)
    hp = jax.lax.Precision.HIGHEST
    out = jnp.einsum("ih,hwd->iwd", mh, grid, precision=hp)
    out = jnp.einsum("jw,iwd->ijd", mw, out, precision=hp)
    return out.reshape(dst_grid[0] * dst_grid[1], -1).astype(pos.dtype)


def _padded_attention(q, k, v, causal: bool, impl: str | None, multiple: int = 64,
                      kv_len: int | None = None):
    """Attention of q [B, T, H, Dh] over k, v [B, S, H, Dh] with T and S each zero-padded up
    to a multiple of ``multiple``; the padded keys are masked (``key_value_seq_lengths`` = S,
    or ``kv_len`` where only the first kv_len keys are real), the padded queries dropped.
    ``causal`` needs T == S (self-attention)."""
    b, t = q.shape[:2]
    s = k.shape[1]
    if causal and t != s:
        raise ValueError(f"causal attention needs as many queries as keys, got {t} and {s}")
    pad = lambda x, n: jnp.pad(x, ((0, 0), (0, -n % multiple), (0, 0), (0, 0)))  # noqa: E731
    lengths = jnp.full((b,), s if kv_len is None else kv_len, jnp.int32)
    o = jax.nn.dot_product_attention(pad(q, t), pad(k, s), pad(v, s), is_causal=causal,
                                     key_value_seq_lengths=lengths, implementation=impl)
    return o[:, :t]


# the paddings ``attend`` tries, in order, for shapes cuDNN refuses: on the H100's jax 0.11
# its training path refuses odd lengths (145, 65, 77, 135 and 197 tokens), so one token of
# padding should serve; 64 is the tile every version takes
PAD_MULTIPLES = (2, 64)


def stream_padding(n: int, impl: str | None, dtype, multiple: int = 0) -> int:
    """Tokens to append once to a sequence of ``n``, before a transformer's blocks, so that its
    attentions take it as it is (the padding masked as keys, sliced off at the end) instead of
    ``attend`` padding q, k and v around every call: ``multiple`` 0 (auto) pads an odd ``n`` by
    one where ``impl`` resolves to cuDNN's kernel (its training path refuses odd lengths), 1
    never pads, m > 1 pads to a multiple of m."""
    if multiple < 0:
        raise ValueError(f"token_multiple must be >= 0 (0: auto), got {multiple}")
    if multiple == 0:
        multiple = 2 if resolve_impl(impl, dtype) == "cudnn" else 1
    return -n % multiple


def pad_tokens(x: jax.Array, extra: int) -> jax.Array:
    """x [B, N, D] -> [B, N + extra, D], the new tokens zeros."""
    return jnp.pad(x, ((0, 0), (0, extra), (0, 0))) if extra else x


def resolve_impl(impl: str | None, dtype) -> str | None:
    """``attention_impl`` -> the kernel asked of ``jax.nn.dot_product_attention``: 'auto' is
    'cudnn' where it can run (a GPU, 16-bit inputs), else 'xla'; any other value as it is."""
    if impl != "auto":
        return impl
    half = jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
    return "cudnn" if half and jax.default_backend() == "gpu" else "xla"


def attend(q, k, v, causal: bool, impl: str | None, kv_len: int | None = None):
    """Multi-head attention q [B, T, H, Dh], k, v [B, S, H, Dh] -> [B, T, H, Dh] with kernel
    ``impl`` (None: XLA). For 'cudnn', shapes cuDNN refuses go to the padded variant (each
    multiple of ``PAD_MULTIPLES`` in turn), then to XLA (see module doc). 'auto': 'cudnn'
    on a GPU for bfloat16 or float16 inputs, else XLA's. ``kv_len``: only the first kv_len
    keys are real, the rest padding (masked)."""
    impl = resolve_impl(impl, q.dtype)
    lengths = None if kv_len is None else jnp.full((q.shape[0],), kv_len, jnp.int32)
    try:
        return jax.nn.dot_product_attention(q, k, v, is_causal=causal, implementation=impl,
                                            key_value_seq_lengths=lengths)
    except NotImplementedError as err:
        if impl != "cudnn":
            raise
        errors = [f"unpadded: {err}"]
    for multiple in PAD_MULTIPLES:
        try:
            o = _padded_attention(q, k, v, causal, impl, multiple, kv_len)
        except NotImplementedError as err:
            errors.append(f"padded to a multiple of {multiple}: {err}")
            continue
        _warn_once(f"cuDNN attention refused q {q.shape}, kv {k.shape[1]} tokens "
                   f"({'; '.join(errors)}); using it padded to a multiple of {multiple}")
        return o
    _warn_once(f"cuDNN attention refused q {q.shape}, kv {k.shape[1]} tokens "
               f"({'; '.join(errors)}); using XLA's attention")
    return jax.nn.dot_product_attention(q, k, v, is_causal=causal, implementation=None,
                                        key_value_seq_lengths=lengths)


_WARNED: set[str] = set()


def _warn_once(msg: str) -> None:
    if msg not in _WARNED:
        _WARNED.add(msg)
        warnings.warn(msg, stacklevel=3)


def scan_blocks(parent: nn.Module, block: nn.Module, names: Sequence[str], x: jax.Array,
                per_layer: Any = None, call=None) -> jax.Array:
    """``x`` through the blocks ``names`` of ``parent`` in order, as one ``lax.scan``.

    ``block`` is an unbound module (``parent=None``) with the blocks' attributes;
    ``call(module, x, per_layer[i]) -> x`` applies one (default ``module(x)``). The blocks'
    ``params`` [names[i]] are stacked along a new leading axis and scanned together with
    ``per_layer`` (None, or a pytree whose leaves have a leading axis of len(names)). While
    ``parent`` initialises, the blocks are called one by one instead, which creates their
    parameters under ``names``. Only ``params`` are read: a block that sows or draws rngs does
    not belong on this path.
    """
    call = call or (lambda module, h, _: module(h))
    if parent.is_initializing():
        for i, name in enumerate(names):
            extra = None if per_layer is None else jax.tree.map(lambda t: t[i], per_layer)
            x = call(block.clone(parent=parent, name=name), x, extra)
        return x
    params = parent.variables["params"]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *[params[n] for n in names])

    def body(h, xs):
        p, extra = xs
        return block.apply({"params": p}, h, extra, method=call), None

    x, _ = jax.lax.scan(body, x, (stacked, per_layer))
    return x


def run_blocks(parent: nn.Module, make_block, depth: int, x: jax.Array, scan: bool,
               pad: int = 0) -> jax.Array:
    """``x`` [B, N, D] through ``depth`` blocks named ``block_i``: ``make_block(**module_kwargs)``
    builds one; with ``scan`` (and more than one block) as one ``scan_blocks`` call, else
    unrolled. ``pad`` (``stream_padding``): that many zero tokens appended first, masked as
    every block's keys (``kv_len`` N) and sliced off after; the result is [B, N, D]."""
    n = x.shape[1]
    kw = {"kv_len": n} if pad else {}
    x = pad_tokens(x, pad)
    names = [f"block_{i}" for i in range(depth)]
    if scan and depth > 1:
        x = scan_blocks(parent, make_block(parent=None, **kw), names, x)
    else:
        for name in names:
            x = make_block(name=name, **kw)(x)
    return x[:, :n]


def joined_dense(params, names: Sequence[str]) -> dict:
    """The Dense layers ``names`` of ``params`` as one: their kernels side by side along the
    first feature axis, their biases end to end (``fused_dense``'s matmul)."""
    return {"kernel": jnp.concatenate([params[n]["kernel"] for n in names], axis=1),
            "bias": jnp.concatenate([params[n]["bias"] for n in names], axis=0)}


def fused_dense(module: nn.Module, names: Sequence[str], x: jax.Array, features, dtype,
                fused: bool) -> list[jax.Array]:
    """``x`` through the biased ``nn.DenseGeneral(features)`` layers ``names`` of ``module``:
    [..., D] -> one [..., *features] per name. ``fused`` (and not while ``module``
    initialises): as one matmul over their kernels laid side by side along the first feature
    axis, with the parameters as the separate layers keep them (checkpoints and the Hugging
    Face mapping hold); the same numbers up to the matmul's rounding."""
    if not fused or len(names) < 2 or module.is_initializing():
        layer = nn.Dense if isinstance(features, int) else nn.DenseGeneral
        return [layer(features, dtype=dtype, name=n)(x) for n in names]
    params = module.variables["params"]
    # laid side by side once, before a loop (models.flow.loop_params), or here
    joined = params.get("+".join(names)) or joined_dense(params, names)
    kernel, bias = joined["kernel"], joined["bias"]
    x, kernel, bias = (t.astype(dtype) for t in (x, kernel, bias))
    y = jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ()))) + bias
    return jnp.split(y, len(names), axis=x.ndim - 1)


class Attention(nn.Module):
    """Multi-head self-attention with biased q/k/v/out projections. [B, N, D] -> [B, N, D].
    ``fused_qkv``: q, k and v as one matmul (``fused_dense``)."""

    num_heads: int
    causal: bool = False
    attention_impl: str | None = None
    dtype: Any = jnp.float32
    fused_qkv: bool = False
    kv_len: int | None = None  # only the first kv_len tokens are real keys (stream_padding)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, n, d = x.shape
        if d % self.num_heads:
            raise ValueError(f"width {d} is not a multiple of num_heads {self.num_heads}")
        heads = lambda t: t.reshape(b, n, self.num_heads, d // self.num_heads)  # noqa: E731
        q, k, v = (heads(t) for t in fused_dense(self, ("q", "k", "v"), x, d, self.dtype,
                                                 self.fused_qkv))
        o = attend(q, k, v, self.causal, self.attention_impl, self.kv_len)
        return nn.Dense(d, dtype=self.dtype, name="out")(o.reshape(b, n, d))


class LayerScale(nn.Module):
    """Per-channel residual scale (DINOv2's lambda). [..., D] -> [..., D]."""

    init_value: float = 1.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param("scale", nn.initializers.constant(self.init_value), (x.shape[-1],),
                           jnp.float32)
        return x * scale.astype(self.dtype)


class Block(nn.Module):
    """Pre-norm transformer block: x + LS1(attn(LN1 x)); x + LS2(mlp(LN2 x)). [B, N, D] -> same.

    ``layer_scale_init`` None means no layer scale (CLIP); a float adds LayerScale (DINOv2).
    """

    num_heads: int
    mlp_dim: int
    act: str
    layer_norm_eps: float
    layer_scale_init: float | None = None
    causal: bool = False
    attention_impl: str | None = None
    dtype: Any = jnp.float32
    fused_qkv: bool = False
    kv_len: int | None = None  # only the first kv_len tokens are real keys (stream_padding)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        norm = lambda name: nn.LayerNorm(self.layer_norm_eps, dtype=self.dtype, name=name)  # noqa
        h = Attention(self.num_heads, self.causal, self.attention_impl, self.dtype,
                      self.fused_qkv, self.kv_len, name="attn")(norm("norm1")(x))
        if self.layer_scale_init is not None:
            h = LayerScale(self.layer_scale_init, self.dtype, name="ls1")(h)
        x = x + h
        h = nn.Dense(self.mlp_dim, dtype=self.dtype, name="fc1")(norm("norm2")(x))
        h = nn.Dense(d, dtype=self.dtype, name="fc2")(activation(self.act)(h))
        if self.layer_scale_init is not None:
            h = LayerScale(self.layer_scale_init, self.dtype, name="ls2")(h)
        return x + h


class ViT(nn.Module):
    """CLIP vision tower or DINOv2 trunk (see module docstring).

    ``__call__(images [B, H, W, 3] float32, already normalised)`` with H, W multiples of
    patch_size returns a dict:
      'patch_tokens' [B, (H/p)*(W/p), width]  row-major over the patch grid;
      'cls'          [B, width]               CLIP: post_layernorm(cls) (pooler_output);
                                              DINOv2: layernormed cls;
      'embed'        [B, embed_dim]           CLIP visual projection; only if embed_dim > 0;
      'grid'         (gh, gw) python ints.
    Arrays come out in ``dtype`` (the compute dtype; parameters are always float32). Under
    ``jax.jit`` of a bare ``apply`` the returned 'grid' ints become arrays; inside a traced
    parent module they stay python ints.
    Style defaults: ``layer_norm_eps`` None -> 1e-5 (CLIP) / 1e-6 (DINOv2); ``mlp_act`` '' ->
    quick_gelu (CLIP) / exact gelu (DINOv2). ``layer_scale_init`` is read only by DINOv2.
    """

    style: str
    image_size: int
    patch_size: int
    width: int
    depth: int
    num_heads: int
    mlp_dim: int
    embed_dim: int = 0
    layer_norm_eps: float | None = None
    layer_scale_init: float = 1.0
    mlp_act: str = ""
    attention_impl: str | None = None
    scan: bool = False        # the blocks as one lax.scan (scan_blocks)
    fused_qkv: bool = False   # each block's q, k, v as one matmul (fused_dense)
    token_multiple: int = 0   # the tokens padded once before the blocks (stream_padding)
    dtype: Any = jnp.float32

    def _check(self, images: jax.Array) -> tuple[int, int]:
        if self.style not in STYLES:
            raise ValueError(f"ViT.style must be one of {STYLES}, got {self.style!r}")
        if self.image_size % self.patch_size:
            raise ValueError(f"ViT.image_size {self.image_size} is not a multiple of "
                             f"patch_size {self.patch_size}")
        shape = tuple(images.shape)
        if (len(shape) != 4 or shape[-1] != 3 or shape[1] % self.patch_size
                or shape[2] % self.patch_size):
            raise ValueError(f"images must be [B, H, W, 3] with H and W multiples of patch_size "
                             f"{self.patch_size}; got images.shape={shape}")
        return shape[1] // self.patch_size, shape[2] // self.patch_size

    @nn.compact
    def __call__(self, images: jax.Array) -> dict[str, Any]:
        grid = self._check(images)
        clip = self.style == "clip"
        dtype = jnp.dtype(self.dtype)
        act = self.mlp_act or ("quick_gelu" if clip else "gelu")
        eps = self.layer_norm_eps if self.layer_norm_eps is not None else (1e-5 if clip else 1e-6)
        p, d = self.patch_size, self.width
        b = images.shape[0]

        x = nn.Conv(d, (p, p), strides=(p, p), padding="VALID", use_bias=not clip, dtype=dtype,
                    name="patch_embed")(images.astype(dtype))
        x = x.reshape(b, grid[0] * grid[1], d)
        init = nn.initializers.normal(0.02)
        cls = self.param("cls", init, (d,), jnp.float32)
        native = self.image_size // p
        pos = self.param("pos_embedding", init, (1 + native * native, d), jnp.float32)
        pos = jnp.concatenate([pos[:1], resize_pos_embedding(pos[1:], (native, native), grid)])
        x = jnp.concatenate([jnp.broadcast_to(cls.astype(dtype), (b, 1, d)), x], axis=1)
        x = x + pos.astype(dtype)[None]
        if clip:
            x = nn.LayerNorm(eps, dtype=dtype, name="pre_norm")(x)

        block = lambda **kw: Block(self.num_heads, self.mlp_dim, act, eps,  # noqa: E731
                                   None if clip else self.layer_scale_init, False,
                                   self.attention_impl, dtype, self.fused_qkv, **kw)
        pad = stream_padding(x.shape[1], self.attention_impl, dtype, self.token_multiple)
        x = run_blocks(self, block, self.depth, x, self.scan, pad)

        final_norm = nn.LayerNorm(eps, dtype=dtype, name="final_norm")
        if clip:
            out = {"patch_tokens": x[:, 1:], "cls": final_norm(x[:, 0])}
        else:
            x = final_norm(x)
            out = {"patch_tokens": x[:, 1:], "cls": x[:, 0]}
        if self.embed_dim:
            out["embed"] = nn.Dense(self.embed_dim, use_bias=False, dtype=dtype,
                                    name="proj")(out["cls"])
        out["grid"] = grid
        return out
