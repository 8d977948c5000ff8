"""Closed-form tests for posa_jax.anchors (projection, Gaussian maps, events, positives)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posa_jax import anchors

H, W = 48, 64  # non-square on purpose: catches (u, v) / (row, col) swaps.
GRID = (6, 8)  # patch size 8 px.
F_PX = 100.0


def _k(cx=W / 2, cy=H / 2, f=F_PX):
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], np.float32)


def _down_camera(height=1.0):
    """Camera at (0, 0, height) looking straight down (-z world): x_c = +X, y_c = -Y, z_c = -Z."""
    pose = np.eye(4, dtype=np.float32)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = [0.0, 0.0, height]
    return pose


def _side_camera():
    """Camera at (-2, 0, 0) looking along +X world: z_c = +X, x_c = -Y, y_c = -Z."""
    pose = np.eye(4, dtype=np.float32)
    pose[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], np.float32)  # columns x_c,y_c,z_c
    pose[:3, 3] = [-2.0, 0.0, 0.0]
    return pose


def test_project_points_known_camera():
    pts = np.array(
        [
            [0.1, 0.2, 0.0],  # depth 1: u = 100*0.1+32 = 42, v = 100*(-0.2)+24 = 4
            [0.0, 0.0, 0.5],  # depth 0.5, at the principal point
            [0.0, 0.0, 2.0],  # behind the camera
            [0.5, 0.0, 0.0],  # u = 82 >= W: off-image
            [-0.32, 0.24, 0.0],  # u = 0 (inside), v = 0 (inside)
            [0.32, 0.0, 0.0],  # u = 64 = W: off-image (half-open interval)
            [0.0, 0.0, 1.0],  # depth 0: at the camera centre
        ],
        np.float32,
    )
    f = jax.jit(lambda p, k, t: anchors.project_points(p, k, t, (H, W)))
    uv, depth, valid = f(pts, _k(), _down_camera())
    np.testing.assert_allclose(depth, [1.0, 0.5, -1.0, 1.0, 1.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(uv[0], [42.0, 4.0], atol=1e-4)
    np.testing.assert_allclose(uv[1], [32.0, 24.0], atol=1e-4)
    np.testing.assert_allclose(uv[3], [82.0, 24.0], atol=1e-4)
    np.testing.assert_allclose(uv[4], [0.0, 0.0], atol=1e-4)
    assert valid.tolist() == [True, True, False, False, True, False, False]
    assert np.all(np.isfinite(uv))


def test_project_points_broadcast_and_grad_finite():
    k = np.stack([_k(), _k()])[None]  # [1, 2, 3, 3]
    pose = np.stack([_down_camera(), _side_camera()])[None]  # [1, 2, 4, 4]
    pts = np.array([[[0.0, 0.0, 0.0]], [[0.0, 0.0, 3.0]]], np.float32)  # [2, 1, 3]
    uv, depth, valid = anchors.project_points(pts, k, pose, (H, W))
    assert uv.shape == (2, 2, 2) and valid.shape == (2, 2)
    # Origin: seen by both cameras at their principal points (side camera at depth 2).
    np.testing.assert_allclose(depth[0], [1.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(uv[0], [[32, 24], [32, 24]], atol=1e-4)
    # (0,0,3): behind the down camera; the side camera sees it above centre, v = 24 - 100*3/2 < 0.
    assert valid.tolist() == [[True, True], [False, False]]
    np.testing.assert_allclose(uv[1, 1], [32.0, 24.0 - 150.0], atol=1e-4)

    def s(p):
        uv, _, _ = anchors.project_points(p, k, pose, (H, W))
        return jnp.sum(uv)

    g = jax.grad(s)(jnp.asarray(pts))
    assert np.all(np.isfinite(g))


def test_gaussian_map_peak_and_width():
    sigma = 8.0
    uv = np.array([28.0, 20.0], np.float32)  # centre of patch (r=2, c=3)
    m = jax.jit(lambda a, b: anchors.gaussian_map(a, b, (H, W), GRID, sigma))(uv, True)
    assert m.shape == GRID and m.dtype == jnp.float32
    assert np.unravel_index(int(np.argmax(m)), GRID) == (2, 3)
    np.testing.assert_allclose(m[2, 3], 1.0, atol=1e-6)
    # Neighbours are one patch = 8 px = one sigma away.
    for r, c in [(2, 4), (2, 2), (1, 3), (3, 3)]:
        np.testing.assert_allclose(m[r, c], np.exp(-0.5), rtol=1e-5)
    np.testing.assert_allclose(m[3, 4], np.exp(-1.0), rtol=1e-5)  # diagonal: d^2 = 2 sigma^2
    # Full closed form at all patch centres.
    uc = (np.arange(8) + 0.5) * 8
    vc = (np.arange(6) + 0.5) * 8
    ref = np.exp(-((uc[None] - 28.0) ** 2 + (vc[:, None] - 20.0) ** 2) / (2 * sigma**2))
    np.testing.assert_allclose(m, ref, rtol=1e-5)


def test_gaussian_map_invalid_is_zero_and_batched():
    uv = np.array([[10.0, 5.0], [1e30, -1e30]], np.float32)
    m = anchors.gaussian_map(uv, np.array([True, False]), (H, W), GRID, np.array([4.0, 4.0]))
    assert m.shape == (2,) + GRID
    assert float(m[0].max()) > 0.0
    np.testing.assert_array_equal(m[1], 0.0)


def test_anchor_targets_shapes_validity_and_sigma():
    b = 2
    k = np.broadcast_to(np.stack([_k(), _k()]), (b, 2, 3, 3))
    pose = np.broadcast_to(np.stack([_down_camera(), _side_camera()]), (b, 2, 4, 4))
    ee = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 3.0]], np.float32)
    task = np.array([[0.08, 0.0, 0.0], [0.0, 0.0, 0.0]], np.float32)
    task_valid = np.array([True, False])
    f = jax.jit(lambda *a: anchors.anchor_targets(*a, (H, W), GRID))
    out = f(ee, task, task_valid, k, pose)
    assert out["task"].shape == (b, 2) + GRID and out["end"].shape == (b, 2) + GRID
    assert out["end_valid"].tolist() == [[True, True], [False, False]]
    # Row 0: task (0.08,0,0) -> down cam u = 40, v = 24; side cam: x_c = -Y = 0, y_c = 0 -> centre.
    assert out["task_valid"].tolist() == [[True, True], [False, False]]
    np.testing.assert_array_equal(out["task"][1], 0.0)
    np.testing.assert_array_equal(out["end"][1], 0.0)
    # End sigma = 48/15 = 3.2 px; the end point (32, 24) is 4 px from centres (28|36, 20|28).
    s_end = H / 15.0
    np.testing.assert_allclose(out["end"][0, 0].max(), np.exp(-32.0 / (2 * s_end**2)), rtol=1e-5)
    # Task map sigma = 4.8 px; (40, 24) is 4 px from centres (36|44, 20|28).
    s_task = H / 10.0
    np.testing.assert_allclose(out["task"][0, 0].max(), np.exp(-32.0 / (2 * s_task**2)), rtol=1e-5)


CLOSED = np.array([0, 0, 1, 1, 0, 0], bool)  # open, open, closed, closed, open, open


def test_gripper_events_hand_sequence():
    ev = jax.jit(anchors.gripper_events)(CLOSED)
    assert ev.tolist() == [False, False, True, False, True, False]
    # Frame 0 is never an event, even if the gripper starts closed.
    assert anchors.gripper_events(np.array([1, 1, 0], bool)).tolist() == [False, False, True]


def test_next_event_index_hand_sequence():
    idx, valid = jax.jit(anchors.next_event_index)(anchors.gripper_events(CLOSED))
    assert idx.dtype == jnp.int32
    assert valid.tolist() == [True, True, True, True, True, False]
    assert idx[:5].tolist() == [2, 2, 2, 4, 4]  # event frames 2 and 4 map to themselves
    assert int(idx[5]) == 5  # no event left: safe index T - 1


def test_next_event_index_batched_and_no_events():
    ev = np.array([[0, 0, 0, 0], [0, 1, 0, 1]], bool)
    idx, valid = anchors.next_event_index(ev)
    assert valid.tolist() == [[False] * 4, [True, True, True, True]]
    assert idx[1].tolist() == [1, 1, 3, 3]


def test_next_event_points():
    ee = np.arange(18, dtype=np.float32).reshape(6, 3)
    pts, valid = jax.jit(anchors.next_event_points)(ee, CLOSED)
    np.testing.assert_array_equal(pts[:5], ee[[2, 2, 2, 4, 4]])
    assert valid.tolist() == [True] * 5 + [False]
    assert np.all(np.isfinite(pts))


def test_positive_mean_matches_numpy():
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(2, 5, 3)).astype(np.float32)
    fmap = np.array([[0.9, 0.1, 0.75, 0.7, 0.0], [0.2, 0.95, 0.0, 0.0, 0.0]], np.float32)
    v, valid = jax.jit(anchors.positive_mean)(feats, fmap)
    np.testing.assert_allclose(v[0], feats[0, [0, 2]].mean(0), rtol=1e-5)  # 0.7 is not > 0.7
    np.testing.assert_allclose(v[1], feats[1, 1], rtol=1e-5)
    assert valid.tolist() == [True, True]
    assert anchors.positive_mask(fmap).sum() == 3


def test_positive_mean_none_positive_zero_no_nan_grad():
    feats = jnp.ones((2, 4, 3), jnp.float32)
    fmap = jnp.array([[0.0] * 4, [0.8, 0, 0, 0]], jnp.float32)
    v, valid = anchors.positive_mean(feats, fmap)
    np.testing.assert_array_equal(v[0], 0.0)
    assert valid.tolist() == [False, True]

    def loss(f, m):
        return jnp.sum(anchors.positive_mean(f, m)[0] ** 2)

    gf, gm = jax.jit(jax.grad(loss, argnums=(0, 1)))(feats, fmap)
    assert np.all(np.isfinite(gf)) and np.all(np.isfinite(gm))
    np.testing.assert_array_equal(gf[0], 0.0)


@pytest.mark.parametrize("t", [0.0, 1.0])
def test_project_grad_behind_camera_finite(t):
    p = jnp.array([0.0, 0.0, 1.0 + t], jnp.float32)  # at the centre or behind: depth <= 0
    g = jax.grad(lambda x: jnp.sum(anchors.project_points(x, _k(), _down_camera(), (H, W))[0]))(p)
    assert np.all(np.isfinite(g))
