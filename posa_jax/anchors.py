"""Anchor supervision: camera projection, Gaussian anchor maps, gripper events, positive patches.

Paper section 3.2 ("Pose-Conditioned Anchor Generation") and the supplementary pseudo code.
Everything here is a small pure function of arrays: jit-, vmap- and grad-safe (no NaN, also
where a point is behind the camera or no anchor exists), so anchor targets are computed from raw
dataset quantities inside the jitted train step.

Conventions
-----------
* Camera: pinhole intrinsics ``K [..., 3, 3]`` (last row ``[0, 0, 1]``) and a world-from-camera
  pose ``[..., 4, 4]``, both in the OpenCV camera frame (x right, y down, z forward). The pose's
  rotation block is assumed orthonormal (a rigid transform), so camera-from-world is
  ``R^T (p - t)``. ``u`` is the column and ``v`` the row, in pixels; pixel ``(i, j)`` covers
  ``[j, j+1) x [i, i+1)`` in ``(u, v)`` and has its centre at ``(j + 0.5, i + 0.5)``.
* Patch grid: an ``H x W`` image on a ``(gh, gw)`` grid has patch ``(r, c)`` centred at
  ``((c + 0.5) W / gw, (r + 0.5) H / gh)`` in ``(u, v)``; maps are ``[..., gh, gw]`` and flatten
  row-major to ``N = gh * gw`` patches.
* Sigmas (paper, implementation details): ``sigma_task = 1/10`` and ``sigma_end = 1/15`` of the
  image's shorter side, in pixels of the input image; distances are measured in those pixels.

Decisions
---------
* The paper writes its Gaussian as ``exp(-((i - u)^2 + (j - v)^2) / (2 sigma^2))`` with ``(i, j)``
  a map position; we read it as the usual isotropic Gaussian in pixel units around the projected
  point, evaluated at patch centres, peak 1 at the point itself (so the sampled peak on the grid
  is below 1 unless the point sits on a patch centre).
* A gripper event is a change of the binary "closed" signal between consecutive frames; frame 0
  is never an event (there is no previous frame to compare with). At frame ``t`` the task anchor
  is the end-effector position at the first event at or after ``t`` (the event frame itself
  counts). After the last event there is no task anchor (valid False).
* An anchor whose point is behind the camera (depth <= ``min_depth``) or projects outside the
  image is absent: its map is all zeros and its valid flag False.
* ``positive_mean`` averages features in float32 and divides by ``max(count, 1)``, so an empty
  positive set gives a zero vector with a zero (not NaN) gradient.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

__all__ = [
    "project_points",
    "patch_centers",
    "gaussian_map",
    "anchor_targets",
    "gripper_events",
    "next_event_index",
    "next_event_points",
    "positive_mask",
    "positive_mean",
    "DEFAULT_MIN_DEPTH",
    "POSITIVE_THRESHOLD",
]

DEFAULT_MIN_DEPTH = 1e-4  # metres; points closer than this (or behind) are not projected.
POSITIVE_THRESHOLD = 0.7  # paper's tau_pos for the positive patch set Omega^+.


def project_points(
    points: jax.Array,
    K: jax.Array,
    pose: jax.Array,
    image_hw: Sequence[int],
    min_depth: float = DEFAULT_MIN_DEPTH,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Projects world points into pinhole cameras.

    Leading dimensions broadcast against each other (e.g. points ``[B, 1, 3]`` with
    ``K [B, C, 3, 3]`` and ``pose [B, C, 4, 4]`` give ``[B, C]`` outputs).

    Args:
      points: ``[..., 3]`` world positions.
      K: ``[..., 3, 3]`` intrinsics (OpenCV pinhole).
      pose: ``[..., 4, 4]`` world-from-camera transforms (OpenCV camera frame).
      image_hw: static ``(H, W)`` of the image in pixels.
      min_depth: a point is in front of the camera only if its depth exceeds this.

    Returns:
      uv: ``[..., 2]`` float32 pixel coordinates ``(u, v)`` = (column, row). Always finite; where
        ``depth <= min_depth`` the value is meaningless (the depth is replaced by 1 in the
        division) and must be ignored via ``valid``.
      depth: ``[...]`` float32 camera-frame z (positive in front of the camera).
      valid: ``[...]`` bool, ``depth > min_depth`` and ``0 <= u < W`` and ``0 <= v < H``.
    """
    h, w = (float(s) for s in image_hw)
    points = jnp.asarray(points, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    pose = jnp.asarray(pose, jnp.float32)
    rot = pose[..., :3, :3]
    trans = pose[..., :3, 3]
    # camera-from-world for a rigid pose: R^T (p - t).
    p_cam = jnp.squeeze(jnp.swapaxes(rot, -1, -2) @ (points - trans)[..., None], -1)
    depth = p_cam[..., 2]
    in_front = depth > min_depth
    safe_depth = jnp.where(in_front, depth, 1.0)
    q = jnp.squeeze(K @ p_cam[..., None], -1)
    uv = q[..., :2] / safe_depth[..., None]
    uv = jnp.where(jnp.isfinite(uv), uv, 0.0)
    u, v = uv[..., 0], uv[..., 1]
    valid = in_front & (u >= 0.0) & (u < w) & (v >= 0.0) & (v < h)
    return uv, depth, valid


def patch_centers(image_hw: Sequence[int], grid_hw: Sequence[int]) -> tuple[jax.Array, jax.Array]:
    """Pixel centres of a patch grid.

    Returns:
      (u ``[gw]``, v ``[gh]``) float32: ``u_c = (c + 0.5) W / gw``, ``v_r = (r + 0.5) H / gh``.
    """
    h, w = (float(s) for s in image_hw)
    gh, gw = (int(s) for s in grid_hw)
    u = (jnp.arange(gw, dtype=jnp.float32) + 0.5) * (w / gw)
    v = (jnp.arange(gh, dtype=jnp.float32) + 0.5) * (h / gh)
    return u, v


def gaussian_map(
    uv: jax.Array,
    valid: jax.Array,
    image_hw: Sequence[int],
    grid_hw: Sequence[int],
    sigma_px: float | jax.Array,
) -> jax.Array:
    """Isotropic Gaussian around a pixel location, sampled at patch centres.

    ``M[..., r, c] = exp(-((u_c - u)^2 + (v_r - v)^2) / (2 sigma^2))`` where valid, else 0.

    Args:
      uv: ``[..., 2]`` pixel coordinates ``(u, v)``.
      valid: ``[...]`` bool; invalid entries give an all-zero map.
      image_hw: static ``(H, W)`` in pixels.
      grid_hw: static ``(gh, gw)`` patch grid.
      sigma_px: scalar or ``[...]`` standard deviation in pixels (> 0).

    Returns:
      ``[..., gh, gw]`` float32 in ``[0, 1]``.
    """
    uc, vc = patch_centers(image_hw, grid_hw)
    uv = jnp.asarray(uv, jnp.float32)
    sigma = jnp.asarray(sigma_px, jnp.float32)
    valid = jnp.asarray(valid, bool)
    safe_uv = jnp.where(valid[..., None], uv, 0.0)
    du2 = (uc - safe_uv[..., 0:1]) ** 2  # [..., gw]
    dv2 = (vc - safe_uv[..., 1:2]) ** 2  # [..., gh]
    d2 = dv2[..., :, None] + du2[..., None, :]  # [..., gh, gw]
    sigma = jnp.broadcast_to(sigma, valid.shape)[..., None, None]
    m = jnp.exp(-d2 / (2.0 * sigma**2))
    return jnp.where(valid[..., None, None], m, 0.0).astype(jnp.float32)


def anchor_targets(
    ee_pos: jax.Array,
    task_point: jax.Array,
    task_valid: jax.Array,
    K: jax.Array,
    pose: jax.Array,
    image_hw: Sequence[int],
    grid_hw: Sequence[int],
    sigma_task_frac: float = 1.0 / 10.0,
    sigma_end_frac: float = 1.0 / 15.0,
    min_depth: float = DEFAULT_MIN_DEPTH,
) -> dict[str, jax.Array]:
    """Task and end-effector anchor maps for every camera of one frame.

    Args:
      ee_pos: ``[B, 3]`` current end-effector world position (end anchor).
      task_point: ``[B, 3]`` end-effector world position at the next gripper event (task
        anchor), e.g. from ``next_event_points``.
      task_valid: ``[B]`` bool, False when no gripper event remains.
      K: ``[B, C, 3, 3]`` intrinsics of this frame's cameras.
      pose: ``[B, C, 4, 4]`` world-from-camera poses of this frame's cameras.
      image_hw: static ``(H, W)``; grid_hw: static ``(gh, gw)``.
      sigma_task_frac, sigma_end_frac: Gaussian sigmas as fractions of ``min(H, W)``.

    Returns:
      dict with ``task``, ``end`` ``[B, C, gh, gw]`` float32 maps and ``task_valid``,
      ``end_valid`` ``[B, C]`` bool. An absent anchor (no event, behind the camera, off-image)
      has an all-zero map and valid False.
    """
    short = float(min(image_hw))
    ee_pos = jnp.asarray(ee_pos, jnp.float32)
    task_point = jnp.asarray(task_point, jnp.float32)
    uv_t, _, vis_t = project_points(task_point[:, None, :], K, pose, image_hw, min_depth)
    uv_e, _, vis_e = project_points(ee_pos[:, None, :], K, pose, image_hw, min_depth)
    t_valid = vis_t & jnp.asarray(task_valid, bool)[:, None]
    task = gaussian_map(uv_t, t_valid, image_hw, grid_hw, sigma_task_frac * short)
    end = gaussian_map(uv_e, vis_e, image_hw, grid_hw, sigma_end_frac * short)
    return {"task": task, "end": end, "task_valid": t_valid, "end_valid": vis_e}


def gripper_events(closed: jax.Array) -> jax.Array:
    """Frames where the gripper changes state (closes or opens).

    Args:
      closed: ``[..., T]`` bool (or 0/1) gripper-closed signal; time on the last axis.

    Returns:
      ``[..., T]`` bool, True at ``t >= 1`` where ``closed[t] != closed[t - 1]``. Frame 0 is
      never an event (nothing to compare it with).
    """
    closed = jnp.asarray(closed).astype(bool)
    change = closed[..., 1:] != closed[..., :-1]
    first = jnp.zeros(closed.shape[:-1] + (1,), bool)
    return jnp.concatenate([first, change], axis=-1)


def next_event_index(events: jax.Array) -> tuple[jax.Array, jax.Array]:
    """For every frame, the first event frame at or after it.

    A reverse cumulative minimum of ``where(events, t, T)``; jit/vmap-safe.

    Args:
      events: ``[..., T]`` bool, time on the last axis.

    Returns:
      idx: ``[..., T]`` int32, ``min{s >= t : events[s]}``; where none remains, ``T - 1`` (a
        safe gather index, to be ignored through ``valid``).
      valid: ``[..., T]`` bool, whether an event at or after ``t`` exists.
    """
    events = jnp.asarray(events, bool)
    t_len = events.shape[-1]
    t = jnp.arange(t_len, dtype=jnp.int32)
    cand = jnp.where(events, t, jnp.int32(t_len))
    nxt = jax.lax.cummin(cand, axis=cand.ndim - 1, reverse=True)
    valid = nxt < t_len
    idx = jnp.where(valid, nxt, t_len - 1).astype(jnp.int32)
    return idx, valid


def next_event_points(ee_pos: jax.Array, closed: jax.Array) -> tuple[jax.Array, jax.Array]:
    """End-effector position at the next gripper event, per frame of an episode.

    Args:
      ee_pos: ``[..., T, 3]`` end-effector world positions.
      closed: ``[..., T]`` bool gripper-closed signal.

    Returns:
      points: ``[..., T, 3]`` float32 (the last frame's position where no event remains).
      valid: ``[..., T]`` bool.
    """
    idx, valid = next_event_index(gripper_events(closed))
    ee_pos = jnp.asarray(ee_pos, jnp.float32)
    points = jnp.take_along_axis(ee_pos, idx[..., None], axis=-2)
    return points, valid


def positive_mask(F: jax.Array, threshold: float = POSITIVE_THRESHOLD) -> jax.Array:
    """Positive patch set Omega^+ = {F > threshold}.

    Args:
      F: ``[...]`` anchor map values.

    Returns:
      ``[...]`` bool.
    """
    return jnp.asarray(F) > threshold


def positive_mean(
    features: jax.Array, F: jax.Array, threshold: float = POSITIVE_THRESHOLD
) -> tuple[jax.Array, jax.Array]:
    """Mean patch feature over the positive set of an anchor map.

    Args:
      features: ``[B, N, D]`` patch features (e.g. CLIP last hidden state, row-major patches).
      F: ``[B, N]`` anchor map on the same patches (flatten ``[B, gh, gw]`` row-major).
      threshold: positives are ``F > threshold``.

    Returns:
      v: ``[B, D]`` float32 mean of the positive patches; zeros where there are none (the
        gradient is then zero as well, never NaN).
      valid: ``[B]`` bool, at least one positive patch.
    """
    w = positive_mask(F, threshold).astype(jnp.float32)  # [B, N]
    count = jnp.sum(w, axis=-1)  # [B]
    total = jnp.einsum("bn,bnd->bd", w, jnp.asarray(features, jnp.float32))
    v = total / jnp.maximum(count, 1.0)[:, None]
    return v, count > 0
