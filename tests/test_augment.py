"""Random-shift augmentation: the content and the intrinsics move together."""

import jax
import jax.numpy as jnp
import numpy as np

from posa_jax import anchors
from posa_jax.augment import augment_batch, shift_images


def test_shift_moves_the_projected_point_with_the_pixels():
    """A world point drawn as one bright pixel stays under its projection with the shifted K,
    for every image of the batch, and the shifts cover [-s, s]."""
    size, pad, b, c = 16, 3, 6, 2
    K = jnp.broadcast_to(jnp.array([[20.0, 0, 8.0], [0, 20.0, 8.0], [0, 0, 1]]), (b, c, 3, 3))
    pose = jnp.broadcast_to(jnp.eye(4), (b, c, 4, 4))             # OpenCV camera at the origin
    point = jnp.array([0.053, -0.04, 1.0])
    uv, _, _ = anchors.project_points(jnp.broadcast_to(point, (b, 1, 3)), K, pose, (size, size))
    u, v = np.floor(np.asarray(uv)).astype(int)[0, 0]
    images = np.zeros((b, c, size, size, 3), np.uint8)
    images[:, :, v, u] = 255
    out, K2 = shift_images(jnp.asarray(images), K, jax.random.key(0), pad)
    uv2, _, _ = anchors.project_points(jnp.broadcast_to(point, (b, 1, 3)), K2, pose, (size, size))
    moved = np.asarray(K2[..., :2, 2] - K[..., :2, 2])
    assert np.abs(moved).max() <= pad and np.abs(moved).max() > 0
    for i in range(b):
        for j in range(c):
            uu, vv = np.floor(np.asarray(uv2[i, j])).astype(int)
            if 0 <= uu < size and 0 <= vv < size:
                assert out[i, j, vv, uu, 0] == 255
            assert int(out[i, j].max()) in (0, 255)
    batch = {"images": jnp.asarray(images), "cam_K": K, "state": jnp.zeros((b, 3))}
    assert augment_batch(batch, jax.random.key(0), 0) is batch
    aug = augment_batch(batch, jax.random.key(0), pad)
    np.testing.assert_array_equal(aug["images"], out)
    np.testing.assert_array_equal(aug["state"], batch["state"])
