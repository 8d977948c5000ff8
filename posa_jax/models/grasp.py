"""GraspHead: the target's grasp pose read off the features under the task map (ours).

The privileged-oracle rungs of docs/grasp.md show that the flow policy grasps once it knows the
target's grasp point and yaw, and that the point alone is not enough. This head predicts that
grasp from what the policy sees, and the policy feeds its prediction to the flow as one more
token (behind a stop-gradient, so the flow never shapes the head), together with the turn the
hand still has to make, computed from the predicted yaw and the hand's yaw
(``policy.relative_grasp``). The head is supervised by the demo's grasp
(``data.windows.grasp_pose``): the TCP position at the first close and (cos 2y, sin 2y) of the
world yaw commanded there, a target that is the same at every step of an episode.

Decision: a world yaw, not the turn still to make. Trained on the turn, the head learned the
demos' prior instead of the image: the expert finishes turning within about 20 steps, so after
that the turn is almost always 0, and closed loop the head said 0 while the hand was still
20-60 degrees off. For the same reason the head does not read the robot state (joints and
pose tell the scene apart on the training episodes); it reads the hand's yaw only, to turn
what the wrist camera sees into a world yaw.

Inputs: per camera, the CLIP and DINOv2 patch tokens pooled with the task map's spatial softmax
(the pooling weights behind a stop-gradient: only the anchor loss shapes the maps), the map's
second moments (an elongated map carries its axis) and peak; where the map is (the lifted
keypoints with ``keypoints_3d``, which stay right under shifted crops, else the soft-argmax);
and (cos 2h, sin 2h) of the hand's yaw h. A LayerNorm and a two-layer MLP give [point 3 (scaled
like the oracle's), cos 2y, sin 2y].
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

GRASP_WIDTH = 5


def map_moments(p: jnp.ndarray, xs: jnp.ndarray, ys: jnp.ndarray) -> jnp.ndarray:
    """Spatial distributions p [..., N] (summing to 1) over patch centres xs, ys [N] ->
    [..., 5]: mean (u, v) and the central second moments (var_u, var_v, cov_uv)."""
    u = jnp.sum(p * xs, -1)
    v = jnp.sum(p * ys, -1)
    du, dv = xs - u[..., None], ys - v[..., None]
    return jnp.stack([u, v, jnp.sum(p * du * du, -1), jnp.sum(p * dv * dv, -1),
                      jnp.sum(p * du * dv, -1)], -1)


def pool(p: jnp.ndarray, feats: jnp.ndarray) -> jnp.ndarray:
    """p [B, C, N] weights, feats [B, C, N, D] -> [B, C, D] their weighted sums."""
    return jnp.einsum("bcn,bcnd->bcd", p.astype(feats.dtype), feats)


class GraspHead(nn.Module):
    """Attributes: hidden (MLP width)."""

    hidden: int = 128
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, pooled: jnp.ndarray, moments: jnp.ndarray,
                 hand: jnp.ndarray) -> jnp.ndarray:
        """pooled [B, C, D] features under the task map, moments [B, F] of the maps (and where
        they are), hand [B, 2] (cos 2h, sin 2h) -> the grasp [B, 5] (point scaled like the
        oracle's, cos 2y, sin 2y), float32."""
        b = pooled.shape[0]
        x = jnp.concatenate([pooled.reshape(b, -1).astype(jnp.float32),
                             moments.reshape(b, -1).astype(jnp.float32),
                             hand.astype(jnp.float32)], -1)
        x = nn.LayerNorm(dtype=self.dtype)(x)
        x = nn.gelu(nn.Dense(self.hidden, dtype=self.dtype)(x))
        x = nn.gelu(nn.Dense(self.hidden, dtype=self.dtype)(x))
        return nn.Dense(GRASP_WIDTH, dtype=jnp.float32)(x).astype(jnp.float32)


def grasp_errors(pred: jnp.ndarray, target: jnp.ndarray, center, scale) -> dict:
    """pred [B, 5] (the head's output), target [B, 5] (the grasp point in metres, then the
    cos and sin of twice a yaw) -> dict(loss, point_cm, yaw_deg): the loss is the mean squared
    error in the head's units; the point error in cm and the yaw error in degrees are means
    over the batch."""
    center, scale = jnp.asarray(center), jnp.asarray(scale)
    t = jnp.concatenate([(target[:, :3] - center) / scale, target[:, 3:]], -1)
    loss = jnp.mean(jnp.sum((pred - t) ** 2, -1))
    point = pred[:, :3] * scale + center
    point_cm = 100.0 * jnp.mean(jnp.linalg.norm(point - target[:, :3], axis=-1))
    two_gap = jnp.arctan2(pred[:, 4], pred[:, 3]) - jnp.arctan2(target[:, 4], target[:, 3])
    two_gap = jnp.mod(two_gap + jnp.pi, 2 * jnp.pi) - jnp.pi
    yaw_deg = jnp.mean(jnp.abs(two_gap)) * 0.5 * 180.0 / jnp.pi
    return dict(loss=loss, point_cm=point_cm, yaw_deg=yaw_deg)
