"""Rectified-flow action transformer and its Euler sampler.

Shape of the network (Diffusion Policy's transformer, trained with flow matching instead of
denoising, as the paper says): the observation tokens plus a time token form the memory; the
H action tokens (noisy chunk x_tau, one token per step) pass through ``depth`` pre-norm decoder
blocks of self-attention, cross-attention to the memory and an MLP, then a linear head gives
the velocity. Defaults: depth 8, 4 heads, width 256 (Diffusion Policy's sizes). Self-attention
over the chunk is bidirectional by default (``causal`` switches to Diffusion Policy's mask;
a flow field has no reason to be causal in the chunk index).

The last block's cross-attention weights averaged over heads are sown into the
``intermediates`` collection as ``cross_attn_weights`` [B, T, S] (paper Figure 3), when that
collection is mutable.

Time convention (paper): x_tau = (1 - tau) z0 + tau A, tau = 0 is noise and tau = 1 data;
``euler_sample`` integrates dx/dtau = v from 0 to 1 in equal steps.

Conditioning (``adaln``, ours; off by default): besides the time token in the memory, tau's
embedding plus a Dense of the last ``global_tokens`` observation tokens (the state, keypoint
and oracle tokens) scale, shift and gate every sub-layer (adaLN-Zero, as in DiT); the memory
cache is then not used, since the condition needs the observation tokens.

Observation memory cache: the memory's LayerNorm is per token, so every memory token but the
time token is the same at each of the sampler's steps, and so are their cross-attention keys
and values. ``FlowTransformer(None, None, obs_tokens, memory_only=True)`` computes those once
(a tuple over blocks of keys and values [B, S, heads, head_dim]); ``__call__(x_tau, tau, None,
memory=that)`` then projects only the time token. Same parameters, same numbers as the uncached
call (a test checks it); the sampler saves the observation tokens' projections at every step
(2 x depth matmuls over S tokens).

Step cache: the time token depends on tau alone, and the sampler's times are known in advance.
``__call__(None, taus [N], None, memory=cache, step_memory=True)`` embeds all N times at once
and returns, per block, the whole memory's keys and values at each of them [N, B, 1 + S, heads,
head_dim]; ``__call__(x_tau, None, None, step_kv=entry n of it)`` is then the velocity at the
n-th time, with no time MLP, time-token projections or concatenation inside the sampler's loop
(the same numbers again; without adaLN, whose condition is the time's embedding). Its keys may
be zero-padded to a multiple (``key_multiple``), masked in every cross-attention: the same
numbers to rounding, and no padding inside the loop. (On an H100, 64 removed XLA's 16 per-step
split-K pads of the paper call's loop, 223 -> 207 kernels, e3a114a; its time against 1 is not
measured on one machine yet, and on the CPU it adds 8 kernels a step, so the default is 1.)
In training, a memory of odd length is padded once to an even one where the attention is
cuDNN's (``vit.stream_padding``; ``token_multiple``), the padding masked in every block.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from posa_jax.models.vit import (attend, fused_dense, joined_dense, pad_tokens, resolve_impl,
                                 scan_blocks, stream_padding)


def timestep_embedding(tau: jnp.ndarray, dim: int, max_period: float = 10_000.0) -> jnp.ndarray:
    """Sinusoidal embedding of tau in [0, 1] (scaled by 1000 like diffusion steps): [B] -> [B, dim]."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = 1000.0 * tau.astype(jnp.float32)[:, None] * freqs[None]
    emb = jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)
    return jnp.pad(emb, ((0, 0), (0, dim - 2 * half)))


class Attention(nn.Module):
    """Multi-head attention: x [B, T, D] attends over kv [B, S, D]; returns ([B, T, D], w [B, T, S]
    head-averaged weights when ``return_weights``). ``mask``: None or the causal [1, 1, T, T]
    one. ``attention_impl`` 'cudnn' runs the fused kernel (``posa_jax.models.vit.attend``)
    wherever the weights are not asked for; 'xla' (or None) the einsums below. (Through
    ``attend``, XLA's attention gives the same numbers on the CPU, bit for bit, but there the
    flow's forward writes 9% more bytes: ``experiments/results/hlo_traffic_cpu_sim_grasp*``.)
    ``fused``: the projections from one input as one matmul (self-attention's q, k, v; the
    memory's k, v: ``vit.fused_dense``)."""

    num_heads: int
    dtype: Any = jnp.float32
    attention_impl: str | None = None
    fused: bool = False

    @nn.compact
    def __call__(self, x, kv, mask=None, return_weights: bool = False, cached=None,
                 kv_only: bool = False, kv_len: int | None = None):
        """``cached`` (keys, values) [B, S', heads, hd] are appended after kv's own (with
        ``kv`` None they are all the keys and values); with ``kv_only`` the call returns kv's
        (keys, values) and nothing else. ``kv_len``: only the first kv_len keys are real, the
        rest padding (masked; the weights cover the real ones)."""
        d = (x if kv is None else kv).shape[-1]
        hd = d // self.num_heads
        project = lambda names, y: fused_dense(self, names, y, (self.num_heads, hd),  # noqa
                                               self.dtype, self.fused)
        if kv is None:  # the keys and values are the cache alone (the sampler's step cache)
            if cached is None:
                raise ValueError("Attention: kv=None needs cached (keys, values)")
            q = project(("query",), x)[0]
            k, v = (c.astype(q.dtype) for c in cached)
            cached = None
        elif kv is x and not kv_only:  # self-attention: q, k, v from one input
            q, k, v = project(("query", "key", "value"), x)
        else:
            k, v = project(("key", "value"), kv)
            if kv_only:
                return k, v
            q = project(("query",), x)[0]
        if cached is not None:
            k = jnp.concatenate([k, cached[0].astype(k.dtype)], axis=1)
            v = jnp.concatenate([v, cached[1].astype(v.dtype)], axis=1)
        if kv_len is not None and kv_len >= k.shape[1]:
            kv_len = None
        if resolve_impl(self.attention_impl, q.dtype) not in (None, "xla") and not return_weights:
            o = attend(q, k, v, mask is not None, self.attention_impl, kv_len)
            return nn.DenseGeneral(d, axis=(-2, -1), dtype=self.dtype, name="out")(o), None
        logits = jnp.einsum("bthd,bshd->bhts", q, k, preferred_element_type=jnp.float32)
        logits = logits / math.sqrt(hd)
        if kv_len is not None:  # the padding keys join the mask
            real = jnp.arange(k.shape[1]) < kv_len
            mask = real if mask is None else mask & real
        if mask is not None:
            logits = jnp.where(mask, logits, jnp.finfo(jnp.float32).min)
        w = jax.nn.softmax(logits, axis=-1)
        out = jnp.einsum("bhts,bshd->bthd", w.astype(self.dtype), v)
        out = nn.DenseGeneral(d, axis=(-2, -1), dtype=self.dtype, name="out")(out)
        return out, (w.mean(axis=1)[..., :kv_len] if return_weights else None)


class DecoderBlock(nn.Module):
    """Pre-norm block: self-attention, cross-attention to memory, MLP. x [B,T,D], mem [B,S,D].
    With ``cond`` [B, D] (adaLN-Zero, DiT): each of the three sub-layers' LayerNorm output is
    scaled and shifted, and its residual gated, by a Dense of SiLU(cond) initialised at zero
    (the block starts as the identity)."""

    num_heads: int
    mlp_ratio: int = 4
    dropout: float = 0.0
    causal: bool = False
    sow_cross: bool = False
    dtype: Any = jnp.float32
    attention_impl: str | None = None
    fused_qkv: bool = False

    @nn.compact
    def __call__(self, x, mem, deterministic: bool = True, cached=None,
                 memory_only: bool = False, cond=None, kv_len: int | None = None):
        """``memory_only``: the cross-attention (keys, values) of ``mem`` (x unused); else the
        block's output, with ``cached`` memory keys/values appended after ``mem``'s own (with
        ``mem`` None, ``cached`` is the whole memory's; ``kv_len``: its real keys, the rest
        padding)."""
        cross = Attention(self.num_heads, self.dtype, self.attention_impl, self.fused_qkv,
                          name="cross_attn")
        if memory_only:
            return cross(mem, mem, kv_only=True)
        t = x.shape[1]
        d = x.shape[-1]
        mask = jnp.tril(jnp.ones((t, t), bool))[None, None] if self.causal else None
        drop = nn.Dropout(self.dropout, deterministic=deterministic)
        if cond is None:
            mod = [(0.0, 0.0, 1.0)] * 3
            ln = lambda name: nn.LayerNorm(dtype=self.dtype, name=name)  # noqa: E731
        else:
            m = nn.Dense(9 * d, dtype=self.dtype, name="adaln", kernel_init=nn.initializers.zeros)(
                nn.silu(cond))[:, None]                                       # [B, 1, 9D]
            parts = jnp.split(m, 9, axis=-1)
            mod = [(parts[3 * i], parts[3 * i + 1], parts[3 * i + 2]) for i in range(3)]
            ln = lambda name: nn.LayerNorm(dtype=self.dtype, name=name,  # noqa: E731
                                           use_scale=False, use_bias=False)

        def norm(name, i, y):
            shift, scale, _ = mod[i]
            return ln(name)(y) * (1.0 + scale) + shift

        h = norm("ln1", 0, x)
        h, _ = Attention(self.num_heads, self.dtype, self.attention_impl, self.fused_qkv,
                         name="self_attn")(h, h, mask)
        x = x + mod[0][2] * drop(h)
        # the weights only where they are collected (apply(..., mutable="intermediates")):
        # elsewhere this attention may run a fused kernel too
        sow = self.sow_cross and self.is_mutable_collection("intermediates")
        h, w = cross(norm("ln2", 1, x), mem, return_weights=sow, cached=cached, kv_len=kv_len)
        if sow:
            self.sow("intermediates", "cross_attn_weights", w)
        x = x + mod[1][2] * drop(h)
        h = norm("ln3", 2, x)
        h = nn.Dense(self.mlp_ratio * d, dtype=self.dtype, name="fc1")(h)
        h = nn.Dense(d, dtype=self.dtype, name="fc2")(nn.gelu(h))
        return x + mod[2][2] * drop(h)


class FlowTransformer(nn.Module):
    """Velocity field v(x_tau, tau | obs).

    Attributes: width, depth, num_heads, mlp_ratio, dropout, causal (see module docstring),
    action_dim A, chunk T.
    """

    action_dim: int
    chunk: int
    width: int = 256
    depth: int = 8
    num_heads: int = 4
    mlp_ratio: int = 4
    dropout: float = 0.0
    causal: bool = False
    adaln: bool = False       # adaLN-Zero conditioning on tau and the global tokens
    global_tokens: int = 0    # the last this-many observation tokens (state, keypoints, oracle)
    scan: bool = False        # all blocks but the last as one lax.scan (vit.scan_blocks)
    attention_impl: str | None = None   # 'cudnn': the fused kernel (Attention)
    fused_qkv: bool = False   # the attentions' projections from one input as one matmul
    token_multiple: int = 0   # the memory's keys padded once (vit.stream_padding)
    dtype: Any = jnp.float32

    def _block(self, i: int, **kw) -> DecoderBlock:
        kw.setdefault("name", f"block{i}")
        return DecoderBlock(self.num_heads, self.mlp_ratio, self.dropout, self.causal,
                            sow_cross=(i == self.depth - 1), dtype=self.dtype,
                            attention_impl=self.attention_impl, fused_qkv=self.fused_qkv,
                            **kw)

    @nn.compact
    def __call__(self, x_tau: jnp.ndarray | None, tau: jnp.ndarray | None, obs_tokens,
                 deterministic: bool = True, memory=None, memory_only: bool = False,
                 step_memory: bool = False, step_kv=None, key_multiple: int = 1):
        """x_tau [B, T, A], tau [B], obs_tokens [B, S, D_obs] -> velocity [B, T, A] float32.

        ``memory_only``: returns the observation memory cache (module docstring; x_tau and tau
        unused); ``memory``: that cache, in place of ``obs_tokens`` (which may then be None).
        ``step_memory``: with ``memory`` and the sampler's times ``tau`` [N], returns the step
        cache (module docstring), its keys zero-padded to a multiple of ``key_multiple``;
        ``step_kv``: one step's entry of it, in place of ``memory`` and ``tau`` (both unused;
        keys past the memory's own count are padding, masked)."""
        d = self.width
        if (step_memory or step_kv is not None) and self.adaln:
            raise ValueError("the sampler's step cache needs flow.adaln off: adaLN conditions "
                             "every block on tau and the observation tokens")

        def time_embedding(t):  # [N] -> [N, D]
            e = timestep_embedding(t, d)
            return nn.Dense(d, dtype=self.dtype, name="time_fc2")(
                nn.gelu(nn.Dense(4 * d, dtype=self.dtype, name="time_fc1")(e)))

        mem_norm = nn.LayerNorm(dtype=self.dtype, name="mem_norm")
        if step_memory:
            if memory is None or tau is None:
                raise ValueError("step_memory needs memory (the observation cache) and tau")
            return self._step_memory(time_embedding(tau), mem_norm, memory, key_multiple)
        if step_kv is not None:
            pos = self.get_variable("params", "memory_pos")
            if pos is None:
                raise ValueError("step_kv needs the flow's parameters (memory_pos): apply it "
                                 "with the params the step cache was made with")
            return self._velocity(x_tau, None, None, step_kv, deterministic,
                                  kv_len=pos.shape[0])
        if memory is None:  # the observation part of the memory: per-token, tau-free
            obs = nn.Dense(d, dtype=self.dtype, name="obs_proj")(obs_tokens)
            mem_pos = self._memory_pos(obs.shape[1])
            mem_obs = mem_norm(obs + mem_pos[1:].astype(obs.dtype))
            if memory_only:
                return tuple(self._block(i)(None, mem_obs, memory_only=True)
                             for i in range(self.depth))
        else:
            mem_pos = self._memory_pos(memory[0][0].shape[1])
        b = x_tau.shape[0]
        temb = time_embedding(tau)
        cond = None
        if self.adaln:
            if self.global_tokens and obs_tokens is None:
                raise ValueError("adaln with global_tokens needs obs_tokens (no memory cache)")
            cond = temb
            if self.global_tokens:
                g = obs_tokens[:, -self.global_tokens:].reshape(b, -1)
                cond = cond + nn.Dense(d, dtype=self.dtype, name="cond_proj")(g)
        mem_t = self._time_token(temb, mem_norm, mem_pos)
        if memory is not None:
            return self._velocity(x_tau, mem_t, cond, memory, deterministic)
        mem = jnp.concatenate([mem_t.astype(mem_obs.dtype), mem_obs], axis=1)
        # an odd memory padded once here, not around each block's cross-attention
        n = mem.shape[1]
        extra = stream_padding(n, self.attention_impl, self.dtype, self.token_multiple)
        return self._velocity(x_tau, pad_tokens(mem, extra), cond, None, deterministic,
                              kv_len=n if extra else None)

    def _memory_pos(self, num_obs: int) -> jnp.ndarray:
        """The memory's position table [1 + num_obs, D]: the time token's row, then the
        observation tokens'."""
        return self.param("memory_pos", nn.initializers.normal(0.02), (1 + num_obs, self.width))

    @staticmethod
    def _time_token(temb, mem_norm, mem_pos):
        """temb [N, D] -> the memory's time token [N, 1, D]."""
        return mem_norm(temb[:, None] + mem_pos[:1].astype(temb.dtype))

    def _step_memory(self, temb, mem_norm, memory, key_multiple: int = 1):
        """temb [N, D] (the sampler's N times), memory (the observation cache) -> per block
        (keys, values) [N, B, 1 + S (+ zeros to a multiple of key_multiple), heads, hd]: the
        time token's, then the observations'."""
        mem_t = self._time_token(temb, mem_norm, self._memory_pos(memory[0][0].shape[1]))
        extra = -(1 + memory[0][0].shape[1]) % max(1, int(key_multiple))

        def join(t, o):  # t [N, 1, H, hd], o [B, S, H, hd] -> [N, B, 1 + S (+ extra), H, hd]
            n, b = t.shape[0], o.shape[0]
            parts = [jnp.broadcast_to(t[:, None], (n, b) + t.shape[1:]),
                     jnp.broadcast_to(o[None].astype(t.dtype), (n,) + o.shape)]
            if extra:
                parts.append(jnp.zeros((n, b, extra) + o.shape[2:], t.dtype))
            return jnp.concatenate(parts, axis=2)

        out = []
        for i, (k_obs, v_obs) in enumerate(memory):
            k_t, v_t = self._block(i)(None, mem_t, memory_only=True)          # [N, 1, H, hd]
            out.append((join(k_t, k_obs), join(v_t, v_obs)))
        return tuple(out)

    def _velocity(self, x_tau, mem, cond, cached, deterministic, kv_len: int | None = None):
        """The action tokens through the blocks: memory ``mem`` (None: ``cached`` is the
        whole memory's keys and values, its first ``kv_len`` real), ``cached`` per block or
        None."""
        _, t, a = x_tau.shape
        if (t, a) != (self.chunk, self.action_dim):
            raise ValueError(f"action chunk has shape [{t}, {a}], expected "
                             f"[{self.chunk}, {self.action_dim}] (config.model.chunk, action_dim)")
        d = self.width
        x = nn.Dense(d, dtype=self.dtype, name="action_in")(x_tau.astype(self.dtype))
        pos = self.param("action_pos", nn.initializers.normal(0.02), (t, d))
        x = x + pos.astype(x.dtype)
        first = 0
        # the last block sows the cross-attention weights, and dropout draws rngs: unrolled
        if self.scan and self.depth > 2 and (deterministic or not self.dropout):
            first = self.depth - 1
            stacked = None if cached is None else jax.tree.map(
                lambda *a: jnp.stack(a), *cached[:first])
            x = scan_blocks(self, self._block(0, parent=None, name=None),
                            [f"block{i}" for i in range(first)], x, stacked,
                            lambda blk, h, c: blk(h, mem, True, cached=c, cond=cond,
                                                  kv_len=kv_len))
        for i in range(first, self.depth):
            x = self._block(i)(x, mem, deterministic,
                               cached=None if cached is None else cached[i], cond=cond,
                               kv_len=kv_len)
        x = nn.LayerNorm(dtype=self.dtype, name="ln_f")(x)
        return nn.Dense(a, dtype=jnp.float32, name="head")(x).astype(jnp.float32)


def loop_params(params: dict, dtype, fused: bool = False) -> dict:
    """A ``FlowTransformer``'s parameters with every Dense's kernel and bias (but the float32
    head's) and the action positions in ``dtype``, the compute dtype: the modules cast them so
    at each use, so the numbers are the same bit for bit. For the sampler's loop, whose body
    XLA does not rid of those casts: the paper call on an H100 spent 747 convert kernels (1.47
    ms of its 9.07) mostly on the flow's weights, again at every Euler step. LayerNorms keep
    float32 (they compute in it). ``fused`` (a flow with ``fused_qkv``): each self-attention's
    q, k and v kernels and biases also laid side by side once, as ``query+key+value``, which
    ``vit.fused_dense`` then reads instead of concatenating them at every step."""
    dtype = jnp.dtype(dtype)
    if dtype == jnp.float32 and not fused:
        return params

    def cast(tree, name=""):
        if not hasattr(tree, "items"):
            return tree
        dense = "kernel" in tree and name != "head"
        out = {k: (v.astype(dtype) if (dense and k in ("kernel", "bias"))
                   or k == "action_pos" else cast(v, k))
               for k, v in tree.items()}
        if fused and name == "self_attn":
            names = ("query", "key", "value")
            out["+".join(names)] = joined_dense(out, names)
        return out

    return cast(params)


def step_times(num_steps: int) -> jnp.ndarray:
    """The times tau [num_steps] float32 at which ``euler_sample`` calls the velocity, as it
    computes them."""
    return jnp.arange(num_steps, dtype=jnp.int32) * (1.0 / num_steps)


def euler_sample(velocity_fn: Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray],
                 z0: jnp.ndarray, num_steps: int, unroll: bool = False,
                 known: jnp.ndarray | None = None,
                 weights: jnp.ndarray | None = None, indexed: bool = False) -> jnp.ndarray:
    """Integrate dx/dtau = velocity_fn(x, tau) from tau = 0 (x = z0) to tau = 1 with
    ``num_steps`` equal Euler steps. z0 [B, ...]; velocity_fn gets tau [B]. Returns x_1.
    ``unroll``: the steps as straight-line code instead of a loop (same numbers; a longer
    compile, one program without a loop for the GPU to launch).

    Inpainting (``known`` like z0, ``weights`` broadcastable to it, in [0, 1]): before every
    step the entries are pulled onto the known values' own path, x <- w ((1 - tau) z0 +
    tau known) + (1 - w) x, and x_1 <- w known + (1 - w) x_1 at the end, so w = 1 entries come
    out as ``known`` and the network fills in the rest consistently with them (replacement
    guidance; for chunks: the actions a receding-horizon policy already committed to).
    ``indexed``: velocity_fn(x, tau, k) also gets the step's index k (int32 scalar), for
    per-step values computed before the loop (``step_times``, the flow's step cache)."""
    dt = 1.0 / num_steps
    if (known is None) != (weights is None):
        raise ValueError("euler_sample: pass both known and weights, or neither")

    def pin(x, tau):
        if known is None:
            return x
        w = weights.astype(x.dtype)
        t = tau.reshape((-1,) + (1,) * (x.ndim - 1)).astype(x.dtype)
        return w * ((1 - t) * z0 + t * known.astype(x.dtype)) + (1 - w) * x

    def body(k, x):
        tau = jnp.full((x.shape[0],), k * dt, jnp.float32)
        x = pin(x, tau)
        v = velocity_fn(x, tau, k) if indexed else velocity_fn(x, tau)
        return x + dt * v.astype(x.dtype)

    x1 = jax.lax.fori_loop(0, num_steps, body, z0, unroll=bool(unroll) or None)
    return pin(x1, jnp.ones((x1.shape[0],), jnp.float32))
