"""Training losses: soft-target focal, batch-wise sigmoid contrastive, flow-matching velocity.

Paper section 3.3 (anchor loss), 3.4 (action loss) and the supplementary table.
``L_total = L_action + lam * (alpha * L_f + (1 - alpha) * L_c)`` lives in ``anchor_loss`` and
``total_loss``. Every function is pure, jit/vmap/grad-safe and computes in float32.

Decisions
---------
* Focal loss with soft targets. The anchor targets are Gaussians sampled at patch centres, so
  they are soft, and their peak is (almost) never exactly 1. We use the soft-target focal form

      FL(p, y) = |y - p|^gamma * BCE(p, y),   BCE = -(y log p + (1 - y) log(1 - p)),

  i.e. the Quality Focal Loss of Li et al. (Generalized Focal Loss, 2020) with beta = gamma. For
  binary y it is exactly Lin et al.'s focal loss (without the alpha class weight): y = 1 gives
  ``(1 - p)^gamma (-log p)``, y = 0 gives ``p^gamma (-log(1 - p))``. It is >= 0 and zero only at
  ``p = y``, so its minimiser is the soft target itself, and the modulating factor still
  down-weights the many easy background patches (the imbalance the paper cites). CenterNet's
  penalty-reduced focal loss was rejected: it treats only entries with ``y == 1`` as positives
  and normalises by their count; our grid-sampled Gaussians have no exact 1, so it would see no
  positives at all (or would need targets re-peaked onto a grid cell, which moves the anchor).
* Reduction: mean over valid (mask-weighted) elements; all-masked gives 0. A map has a few
  target patches among hundreds, so the mean is small (about 0.015 on ``sim_grasp``) and so is
  each target patch's gradient. ``reduction="target_mass"`` divides the same sum by the valid
  targets' total mass ``sum(y)`` instead, the soft analogue of CenterNet normalising by its
  number of positives (``config.loss.focal_reduction``; the default stays "mean").
* Contrastive loss: the paper's pairwise BCE, ``s_mn = z_m . z_n / exp(log_tau)``, targets
  ``1[g_m == g_n]``, averaged over ordered off-diagonal pairs of valid rows (each unordered pair
  appears twice, which leaves the mean unchanged since ``s`` is symmetric).
* Contrastive embeddings ``z = [f_x; f_e; v_end; v_obj]``: each part is L2-normalised before
  concatenation by default (raw CLIP features have norms in the tens, which would saturate the
  sigmoid regardless of the temperature). Missing parts are zero vectors (the paper's zero
  padding): ``v_end`` and ``f_e`` when the end-effector cue is absent (the paper's task-only case
  concatenates ``f_x`` and ``v_obj`` only), ``v_obj`` when the task cue is absent. ``f_x`` is
  always present. Normalisation is safe (no NaN, also in the gradient) for zero vectors.
* Flow matching in the paper's convention: tau = 0 is noise, tau = 1 is data,
  ``x_tau = (1 - tau) z0 + tau A``, target velocity ``A - z0``. The paper lists
  tau ~ Beta(1.5, 1) on [0.001, 1] (the openpi / LeRobot-SmolVLA setting). Those code bases use
  the opposite convention (t = 1 is noise), where Beta(1.5, 1) favours *noisy* times; read
  literally in the paper's convention it favours *clean* times. ``sample_flow_time`` does the
  literal reading with ``mirror=False`` and the openpi-equivalent with ``mirror=True``, which
  is the config's default (``config.loss.flow_time_mirror``: the literal reading learns far
  less of the scene, ``experiments/results/flow_time_cpu.json``).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

__all__ = [
    "focal_loss",
    "focal_loss_with_logits",
    "contrastive_loss",
    "contrastive_embeddings",
    "l2_normalize",
    "sample_flow_time",
    "flow_interpolate",
    "flow_loss",
    "anchor_loss",
    "total_loss",
]

_PROB_EPS = 1e-6  # probabilities are clipped to [eps, 1 - eps] before the logs.
FOCAL_REDUCTIONS = ("mean", "target_mass")  # see the module docstring


def _weighted_ratio(values: jax.Array, w: jax.Array, den: jax.Array) -> jax.Array:
    """``sum(w * values) / den`` (values where w = 0 ignored, even if not finite); 0 if den = 0."""
    num = jnp.sum(jnp.where(w > 0, values, 0.0) * w)
    return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)


def _weights(mask: jax.Array | None, shape) -> jax.Array:
    """``mask`` (bool/float, broadcastable to ``shape``; None: all ones) as float32 weights."""
    if mask is None:
        return jnp.ones(shape, jnp.float32)
    return jnp.broadcast_to(jnp.asarray(mask).astype(jnp.float32), shape)


def _masked_mean(values: jax.Array, mask: jax.Array | None) -> jax.Array:
    """Weighted mean of ``values [...]`` with ``mask`` broadcastable to it; 0 if all masked."""
    values = jnp.asarray(values, jnp.float32)
    if mask is None:
        return jnp.mean(values)
    w = _weights(mask, values.shape)
    return _weighted_ratio(values, w, jnp.sum(w))


def _modulator(err: jax.Array, gamma: float | jax.Array) -> jax.Array:
    """``err ** gamma`` for ``err >= 0`` with a finite gradient at 0 for any gamma >= 0."""
    gamma = jnp.asarray(gamma, jnp.float32)
    pos = err > 0
    safe = jnp.where(pos, err, 1.0)
    at_zero = jnp.where(gamma == 0, 1.0, 0.0)  # 0 ** 0 = 1 (plain BCE when gamma = 0)
    return jnp.where(pos, safe**gamma, at_zero)


def focal_loss(
    pred: jax.Array,
    target: jax.Array,
    mask: jax.Array | None = None,
    gamma: float = 2.0,
) -> jax.Array:
    """Soft-target focal loss on probabilities (see module docstring for the choice).

    ``mean_valid(|y - p|^gamma * -(y log p + (1 - y) log(1 - p)))``; ``p`` is clipped to
    ``[1e-6, 1 - 1e-6]`` for the logs. Prefer ``focal_loss_with_logits`` in training.

    Args:
      pred: ``[...]`` probabilities in [0, 1] (e.g. sigmoid outputs, ``[B, C, 2, gh, gw]``).
      target: ``[...]`` soft targets in [0, 1].
      mask: optional bool/float weights broadcastable to ``[...]`` (e.g. ``[B, C, 2, 1, 1]``
        anchor validity); masked-out entries contribute nothing.
      gamma: focusing exponent (>= 0; 0 gives plain BCE).

    Returns:
      scalar float32; 0 when everything is masked.
    """
    p = jnp.asarray(pred, jnp.float32)
    y = jnp.asarray(target, jnp.float32)
    pc = jnp.clip(p, _PROB_EPS, 1.0 - _PROB_EPS)
    bce = -(y * jnp.log(pc) + (1.0 - y) * jnp.log1p(-pc))
    return _masked_mean(_modulator(jnp.abs(y - p), gamma) * bce, mask)


def focal_loss_with_logits(
    logits: jax.Array,
    target: jax.Array,
    mask: jax.Array | None = None,
    gamma: float = 2.0,
    reduction: str = "mean",
) -> jax.Array:
    """Soft-target focal loss on logits, numerically stable for any logit magnitude.

    Same value as ``focal_loss(sigmoid(logits), target, mask, gamma)`` (up to the probability
    clipping there); BCE is ``-(y log_sigmoid(x) + (1 - y) log_sigmoid(-x))``.

    Args:
      logits: ``[...]`` pre-sigmoid anchor logits.
      target: ``[...]`` soft targets in [0, 1].
      mask: optional weights broadcastable to ``[...]``.
      gamma: focusing exponent (>= 0).
      reduction: "mean" (over valid elements) or "target_mass" (the valid elements' sum over
        the valid targets' sum ``sum(mask * y)``; see the module docstring).

    Returns:
      scalar float32; 0 when everything is masked (or, for "target_mass", no target mass).
    """
    x = jnp.asarray(logits, jnp.float32)
    y = jnp.asarray(target, jnp.float32)
    bce = -(y * jax.nn.log_sigmoid(x) + (1.0 - y) * jax.nn.log_sigmoid(-x))
    p = jax.nn.sigmoid(x)
    fl = _modulator(jnp.abs(y - p), gamma) * bce
    if reduction not in FOCAL_REDUCTIONS:
        raise ValueError(f"focal reduction {reduction!r}; valid: {', '.join(FOCAL_REDUCTIONS)}")
    if reduction == "mean":
        return _masked_mean(fl, mask)
    w = _weights(mask, fl.shape)
    return _weighted_ratio(fl, w, jnp.sum(w * y))


def contrastive_loss(
    z: jax.Array,
    groups: jax.Array,
    log_tau: jax.Array | float,
    valid: jax.Array | None = None,
) -> jax.Array:
    """Batch-wise sigmoid contrastive loss (paper eq. for L_c).

    ``s_mn = z_m . z_n / exp(log_tau)``, ``y_mn = 1[g_m == g_n]``, BCE with logits averaged over
    ordered pairs ``m != n`` with both rows valid.

    Args:
      z: ``[N, D]`` fused embeddings.
      groups: ``[N]`` int32 caption/instruction ids.
      log_tau: scalar learned log-temperature (``tau = exp(log_tau)``).
      valid: optional ``[N]`` bool; invalid rows take part in no pair.

    Returns:
      scalar float32; 0 when fewer than 2 rows are valid.
    """
    z = jnp.asarray(z, jnp.float32)
    n = z.shape[0]
    groups = jnp.asarray(groups, jnp.int32)
    s = (z @ z.T) * jnp.exp(-jnp.asarray(log_tau, jnp.float32))  # [N, N]
    y = (groups[:, None] == groups[None, :]).astype(jnp.float32)
    pair = ~jnp.eye(n, dtype=bool)
    if valid is not None:
        valid = jnp.asarray(valid, bool)
        pair = pair & valid[:, None] & valid[None, :]
    bce = -(y * jax.nn.log_sigmoid(s) + (1.0 - y) * jax.nn.log_sigmoid(-s))
    return _masked_mean(bce, pair)


def l2_normalize(x: jax.Array, axis: int = -1, eps: float = 1e-6) -> jax.Array:
    """``x / max(||x||, eps)`` in float32; zero vectors stay zero with a finite gradient."""
    x = jnp.asarray(x, jnp.float32)
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    return x * jax.lax.rsqrt(jnp.maximum(sq, eps * eps))


def contrastive_embeddings(
    f_x: jax.Array,
    f_e: jax.Array,
    v_end: jax.Array,
    end_valid: jax.Array,
    v_obj: jax.Array,
    obj_valid: jax.Array,
    normalize: bool = True,
) -> jax.Array:
    """Fused embeddings ``z = [f_x; f_e; v_end; v_obj]`` with zero padding for missing cues.

    Args:
      f_x: ``[B, Dt]`` instruction text embeddings.
      f_e: ``[Dt]`` end-effector query embedding ("gripper"), shared by the batch.
      v_end: ``[B, Dv]`` mean visual feature of the end-effector positives.
      end_valid: ``[B]`` bool; False zeroes ``f_e`` and ``v_end`` for that row.
      v_obj: ``[B, Dv]`` mean visual feature of the task positives.
      obj_valid: ``[B]`` bool; False zeroes ``v_obj`` for that row.
      normalize: L2-normalise each part before concatenation (recommended; see module doc).

    Returns:
      ``[B, 2 * Dt + 2 * Dv]`` float32.
    """
    f_x = jnp.asarray(f_x, jnp.float32)
    b = f_x.shape[0]
    f_e = jnp.broadcast_to(jnp.asarray(f_e, jnp.float32), (b, f_x.shape[-1]))
    v_end = jnp.asarray(v_end, jnp.float32)
    v_obj = jnp.asarray(v_obj, jnp.float32)
    if normalize:
        f_x, f_e, v_end, v_obj = (l2_normalize(a) for a in (f_x, f_e, v_end, v_obj))
    e = jnp.asarray(end_valid, bool)[:, None]
    o = jnp.asarray(obj_valid, bool)[:, None]
    parts = [f_x, jnp.where(e, f_e, 0.0), jnp.where(e, v_end, 0.0), jnp.where(o, v_obj, 0.0)]
    return jnp.concatenate(parts, axis=-1)


def sample_flow_time(
    rng: jax.Array,
    shape: Sequence[int],
    a: float = 1.5,
    b: float = 1.0,
    t_min: float = 0.001,
    t_max: float = 1.0,
    mirror: bool = False,
) -> jax.Array:
    """Flow-matching times ``tau = t_min + (t_max - t_min) * s``, ``s ~ Beta(a, b)``.

    The affine map keeps the Beta shape and puts it on ``[t_min, t_max]``; the mean becomes
    ``t_min + (t_max - t_min) * a / (a + b)`` (0.6004 for the defaults). Defaults are the
    paper's table read in its own convention (tau = 1 is data), which favours clean times.
    ``mirror=True`` returns ``1 - tau`` (range ``[1 - t_max, 1 - t_min]``), which is the
    openpi / SmolVLA schedule translated into our convention (favours noisy times).

    Args:
      rng: PRNG key.
      shape: output shape, e.g. ``(B,)``.

    Returns:
      ``shape`` float32.
    """
    s = jax.random.beta(rng, a, b, tuple(shape), dtype=jnp.float32)
    tau = t_min + (t_max - t_min) * s
    return (1.0 - tau if mirror else tau).astype(jnp.float32)


def flow_interpolate(
    z0: jax.Array, actions: jax.Array, tau: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Rectified-flow interpolant and its velocity target.

    Args:
      z0: ``[B, T, A]`` Gaussian noise.
      actions: ``[B, T, A]`` target action chunk.
      tau: ``[B]`` (or any shape left-aligned with ``[B, T, A]``, or a scalar) times in [0, 1].

    Returns:
      x_tau: ``[B, T, A]`` ``(1 - tau) z0 + tau A``.
      v_target: ``[B, T, A]`` ``A - z0``.
    """
    actions = jnp.asarray(actions)
    z0 = jnp.asarray(z0, actions.dtype)
    tau = jnp.asarray(tau, actions.dtype)
    tau = tau.reshape(tau.shape + (1,) * (actions.ndim - tau.ndim))
    x_tau = (1.0 - tau) * z0 + tau * actions
    return x_tau, actions - z0


def flow_loss(
    v_pred: jax.Array, v_target: jax.Array, mask: jax.Array | None = None
) -> jax.Array:
    """Velocity-matching MSE, mean over valid chunk steps and action dims.

    Args:
      v_pred: ``[B, T, A]`` predicted velocity.
      v_target: ``[B, T, A]`` target velocity ``A - z0``.
      mask: optional ``[B, T]`` bool/float (e.g. padding past the episode end); masked steps
        contribute nothing.

    Returns:
      scalar float32; 0 when everything is masked.
    """
    se = jnp.square(jnp.asarray(v_pred, jnp.float32) - jnp.asarray(v_target, jnp.float32))
    m = None if mask is None else jnp.asarray(mask)[..., None]
    return _masked_mean(se, m)


def anchor_loss(focal: jax.Array, contrastive: jax.Array, alpha: float = 0.5) -> jax.Array:
    """``L_anchor = alpha * L_f + (1 - alpha) * L_c``."""
    return alpha * focal + (1.0 - alpha) * contrastive


def total_loss(action: jax.Array, anchor: jax.Array, lam: float = 1.0) -> jax.Array:
    """``L_total = L_action + lam * L_anchor``."""
    return action + lam * anchor
