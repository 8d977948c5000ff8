"""Image augmentation inside the compiled train step (ours, ``config.train.shift_pixels``).

Random shift (DrQ's and Diffusion Policy's pad-and-crop): each camera image of each sample is
padded by s pixels with its edge pixels and cropped back at a random offset in [0, 2s]^2.
The scene then sits (ox - s, oy - s) pixels further up-left in the image, so the camera's
principal point moves by the same amount and every target projected with the shifted
intrinsics (the anchor maps, the keypoint targets, the lifted keypoints) stays on the object.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def shift_images(images: jnp.ndarray, K: jnp.ndarray, rng: jax.Array, pad: int):
    """images uint8 [B, C, H, W, 3], intrinsics K [B, C, 3, 3], pad s -> (shifted images,
    their intrinsics): content moved by integer offsets drawn uniformly in [-s, s] per image,
    cx and cy moved with it. ``pad`` 0 returns the inputs."""
    if pad <= 0:
        return images, K
    b, c, h, w, ch = images.shape
    off = jax.random.randint(rng, (b, c, 2), 0, 2 * pad + 1)                  # (ox, oy)
    padded = jnp.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")

    def crop(img, o):
        return jax.lax.dynamic_slice(img, (o[1], o[0], 0), (h, w, ch))

    out = jax.vmap(jax.vmap(crop))(padded, off)
    moved = (off - pad).astype(K.dtype)                                       # [B, C, 2]
    K = K.at[..., 0, 2].add(-moved[..., 0]).at[..., 1, 2].add(-moved[..., 1])
    return out, K


def augment_batch(batch: dict, rng: jax.Array, shift_pixels: int) -> dict:
    """The training batch with its images shifted and its ``cam_K`` moved to match."""
    if shift_pixels <= 0:
        return batch
    images, K = shift_images(batch["images"], batch["cam_K"], rng, shift_pixels)
    return dict(batch, images=images, cam_K=K)
