"""CLIP text transformer: token + position embeddings, causal pre-norm blocks, EOT pooling.

Matches transformers' ``CLIPTextModel`` + ``text_projection`` (without attention_mask: the
causal mask alone; padding sits after the end-of-text token, so it never reaches the tokens
that are read). Pooling reads the hidden state at the FIRST position where
``token_ids == eos_token_id``; a row without that id pools position 0 (as transformers does).
transformers' legacy rule (config eos_token_id == 2: pool at argmax of the ids) equals this
rule with eos_token_id = the largest id, which is what ``posa_jax.weights.load_clip`` sets.
``embed`` is the projected pooled state, not L2-normalised (CLIPModel's forward normalises
before its logits; do that where the similarity is computed).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from posa_jax.models.vit import Block, run_blocks, stream_padding


ONE_HOT_VOCAB = 4096  # vocabularies up to this size embed by a one-hot matmul (TokenEmbed)


class TokenEmbed(nn.Module):
    """Token ids int [B, L] -> rows of ``embedding`` [vocab, width] in ``dtype``: [B, L, width].

    The parameter is ``nn.Embed``'s (same name, shape and init). A vocabulary of up to
    ``ONE_HOT_VOCAB`` ids is looked up as one_hot(ids) @ embedding, which gives the same rows
    exactly (one 1 per row, at HIGHEST precision) and whose gradient is a matmul. A gather's
    gradient is a scatter-add, and with the pad id repeated over most of each row of ids, its
    atomic adds collide on a GPU. A larger vocabulary (CLIP's 49,408) is gathered: its one-hot
    matrix would be [B, L, vocab]."""

    vocab_size: int
    width: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, token_ids: jax.Array) -> jax.Array:
        table = self.param("embedding", nn.initializers.normal(0.02),
                           (self.vocab_size, self.width), jnp.float32)
        if self.vocab_size > ONE_HOT_VOCAB:
            return jnp.take(table, token_ids, axis=0).astype(self.dtype)
        hot = jax.nn.one_hot(token_ids, self.vocab_size, dtype=self.dtype)
        return jnp.einsum("blv,vd->bld", hot, table.astype(self.dtype),
                          precision=jax.lax.Precision.HIGHEST,
                          preferred_element_type=jnp.float32).astype(self.dtype)


class TextEncoder(nn.Module):
    """``__call__(token_ids int32 [B, L])``, L <= context_length, returns a dict:
      'tokens' [B, L, width]     final layernorm applied;
      'pooled' [B, width]        tokens at the first eos_token_id of each row;
      'embed'  [B, embed_dim]    text projection (no bias) of 'pooled'; only if embed_dim > 0.
    Arrays come out in ``dtype`` (compute dtype; parameters are float32).
    """

    vocab_size: int
    context_length: int
    width: int
    depth: int
    num_heads: int
    mlp_dim: int
    embed_dim: int
    eos_token_id: int
    layer_norm_eps: float = 1e-5
    mlp_act: str = "quick_gelu"
    attention_impl: str | None = None
    scan: bool = False        # the blocks as one lax.scan (posa_jax.models.vit.scan_blocks)
    fused_qkv: bool = False   # each block's q, k, v as one matmul (vit.fused_dense)
    token_multiple: int = 0   # the tokens padded once before the blocks (vit.stream_padding)
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, token_ids: jax.Array) -> dict[str, jax.Array]:
        shape = tuple(token_ids.shape)
        if len(shape) != 2 or shape[1] > self.context_length:
            raise ValueError(f"token_ids must be [B, L] with L <= context_length "
                             f"{self.context_length}; got token_ids.shape={shape}")
        if not jnp.issubdtype(token_ids.dtype, jnp.integer):
            raise ValueError(f"token_ids must be integer, got dtype {token_ids.dtype}")
        dtype = jnp.dtype(self.dtype)
        length = shape[1]
        init = nn.initializers.normal(0.02)

        x = TokenEmbed(self.vocab_size, self.width, dtype, name="token_embedding")(token_ids)
        pos = self.param("pos_embedding", init, (self.context_length, self.width), jnp.float32)
        x = x + pos[:length].astype(dtype)[None]
        block = lambda **kw: Block(self.num_heads, self.mlp_dim, self.mlp_act,  # noqa: E731
                                   self.layer_norm_eps, None, True, self.attention_impl, dtype,
                                   self.fused_qkv, **kw)
        pad = stream_padding(length, self.attention_impl, dtype, self.token_multiple)
        x = run_blocks(self, block, self.depth, x, self.scan, pad)
        x = nn.LayerNorm(self.layer_norm_eps, dtype=dtype, name="final_norm")(x)

        first_eos = jnp.argmax(token_ids == self.eos_token_id, axis=-1)  # [B]
        pooled = jnp.take_along_axis(x, first_eos[:, None, None], axis=1)[:, 0]
        out = {"tokens": x, "pooled": pooled}
        if self.embed_dim:
            out["embed"] = nn.Dense(self.embed_dim, use_bias=False, dtype=dtype,
                                    name="proj")(pooled)
        return out
