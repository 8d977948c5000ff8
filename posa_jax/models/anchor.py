"""AnchorHead: text queries attend over patch features and give per-patch anchor maps.

The paper fuses the instruction embedding f_x (and the end-effector query embedding f_e, the text
"gripper") with CLIP's patch tokens F_I "through a cross-attention module" and reads a map in
[0, 1]^{H x W} per query. It does not say how attention scores become a bounded per-patch map.
Decision: scaled dot-product scores q_h . k_h / sqrt(d_h) per head, averaged over heads, an
affine calibration (learned scale and bias per query) and a sigmoid. A sigmoid, not a softmax
over patches, because the targets are Gaussians with peak 1 (focal loss per patch), which a
softmax distribution cannot reach. The bias starts at ``bias_init`` (default -2, prior ~0.12) so
that the mostly-background maps start low, as is usual for focal-loss heads.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp


class AnchorHead(nn.Module):
    """Cross-attention anchor logits.

    Attributes:
      dim: attention width (split over heads).
      num_heads: number of heads (``dim`` must be divisible by it).
      num_queries: Q, the number of query kinds (2: task, end-effector); each has its own
        calibration scale and bias.
      bias_init: initial logit bias.
    """

    dim: int
    num_heads: int
    num_queries: int = 2
    bias_init: float = -2.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, queries: jnp.ndarray, patches: jnp.ndarray) -> jnp.ndarray:
        """queries [B, Q, Dq] text embeddings; patches [B, C, N, Dp] per-camera patch features.

        Returns logits [B, Q, C, N] (float32); ``sigmoid`` gives M_task (q=0) and M_end (q=1).
        """
        b, q, _ = queries.shape
        if q != self.num_queries:
            raise ValueError(f"AnchorHead expects {self.num_queries} queries, got {q}")
        if self.dim % self.num_heads:
            raise ValueError(f"anchor dim {self.dim} not divisible by num_heads {self.num_heads}")
        hd = self.dim // self.num_heads
        qn = nn.LayerNorm(dtype=self.dtype, name="query_norm")(queries)
        pn = nn.LayerNorm(dtype=self.dtype, name="patch_norm")(patches)
        qh = nn.DenseGeneral((self.num_heads, hd), dtype=self.dtype, name="query")(qn)  # [B,Q,h,d]
        kh = nn.DenseGeneral((self.num_heads, hd), dtype=self.dtype, name="key")(pn)  # [B,C,N,h,d]
        scores = jnp.einsum("bqhd,bcnhd->bqcn", qh, kh, preferred_element_type=jnp.float32)
        scores = scores / (self.num_heads * jnp.sqrt(float(hd)))  # mean over heads, scaled
        scale = self.param("scale", nn.initializers.ones, (q,), jnp.float32)
        bias = self.param("bias", nn.initializers.constant(self.bias_init), (q,), jnp.float32)
        return scores * scale[None, :, None, None] + bias[None, :, None, None]
