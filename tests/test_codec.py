"""The action codec (posa_jax.actions.Codec), the keypoints and position code of the policy, in
closed form and round trips."""

import numpy as np
import pytest

from posa_jax import actions as A


def _stats(rng, chunk=30):
    """Statistics of random demo-like episodes through the real ``compute_stats``."""
    from posa_jax.data import stats as stats_lib
    eps = []
    for _ in range(3):
        n = 40
        state = rng.normal(size=(n, 17)).astype(np.float32)
        yaw = rng.uniform(-np.pi, np.pi, n)
        state[:, 11:17] = A.rot6d_of_yaw(yaw)
        action = rng.normal(size=(n, 17)).astype(np.float32)
        action[:, 3:9] = A.rot6d_of_yaw(yaw + rng.uniform(-0.5, 0.5, n))
        action[:, 16] = rng.random(n) > 0.5
        eps.append(dict(state=state, action=action))
    return stats_lib.compute_stats(eps, chunk=chunk), eps


def test_yaw_and_rot6d_match_the_expert():
    import jax.numpy as jnp
    from posa_jax.sim.env import rot6d
    from posa_jax.sim.expert import tcp_yaw, topdown_rot
    for yaw in (-3.0, -1.2, 0.0, 0.4, 2.9):
        R = topdown_rot(jnp.float32(yaw))
        np.testing.assert_allclose(np.asarray(rot6d(R)), A.rot6d_of_yaw(np.float32(yaw)),
                                   atol=1e-6)
        assert np.isclose(A.yaw_of_rot6d(np.asarray(rot6d(R))), float(tcp_yaw(R)), atol=1e-6)
        assert np.isclose(A.yaw_of_rot6d(A.rot6d_of_yaw(np.float64(yaw))), yaw)


@pytest.mark.parametrize("mode,relative,steps", [("joint", False, False), ("joint", True, False),
                                                  ("joint", True, True), ("ee", True, True)])
def test_codec_round_trips(mode, relative, steps):
    """encode then decode gives the commands back (the gripper thresholded; the ee yaw as the
    same rotation), and the ee chunks normalised with their per-step statistics have mean 0
    and std 1 at every chunk step over the windows they were computed from."""
    rng = np.random.default_rng(0)
    stats, eps = _stats(rng)
    codec = A.Codec(mode, stats, 30, relative, steps)
    assert codec.width == (5 if mode == "ee" else 17)
    ws = []
    for e in eps:
        cmd = codec.command_of(e["action"])
        n = len(cmd)
        for t in range(n):
            idx = np.minimum(t + np.arange(30), n - 1)
            net = codec.encode(cmd[idx], e["state"][t])
            ws.append(net)
            back = codec.decode(net, e["state"][t])
            want = cmd[idx]
            if mode == "ee":
                np.testing.assert_allclose(back[:, :3], want[:, :3], atol=1e-5)
                np.testing.assert_allclose(A.wrap_angle(back[:, 3] - want[:, 3]), 0, atol=1e-5)
            else:
                np.testing.assert_allclose(back[:, :-1], want[:, :-1], atol=1e-5)
            np.testing.assert_array_equal(back[:, -1], want[:, -1] > 0.5)
    if mode == "ee":
        ws = np.stack(ws)
        np.testing.assert_allclose(ws.mean(0), 0.0, atol=1e-4)
        np.testing.assert_allclose(ws.std(0), 1.0, rtol=1e-3)


def test_ee_chunks_are_relative_to_the_tcp():
    """dp is the commanded position minus the TCP's; dyaw the commanded yaw minus the TCP's,
    wrapped (a command at 179 degrees from a hand at -179 is a 2 degree turn)."""
    state = np.zeros(17, np.float32)
    state[8:11] = (0.4, 0.1, 0.2)
    state[11:17] = A.rot6d_of_yaw(np.float32(np.deg2rad(-179)))
    action = np.zeros((1, 17), np.float32)
    action[0, :3] = (0.45, 0.1, 0.1)
    action[0, 3:9] = A.rot6d_of_yaw(np.float32(np.deg2rad(179)))
    action[0, 16] = 1.0
    rel = A.ee_to_relative(A.ee_command(action), state)
    np.testing.assert_allclose(rel[0, :3], (0.05, 0.0, -0.1), atol=1e-6)
    np.testing.assert_allclose(np.rad2deg(rel[0, 3]), -2.0, atol=1e-3)
    assert rel[0, 4] == 1.0


def test_codec_errors_name_the_fix():
    rng = np.random.default_rng(1)
    stats, _ = _stats(rng)
    with pytest.raises(ValueError, match="unknown action mode 'cartesian'; valid: joint, ee"):
        A.Codec("cartesian", stats, 30)
    no_ee = {k: v for k, v in stats.items() if k != A.EE_STATS}
    with pytest.raises(ValueError, match="no 'ee_action_steps'.*action_mode=joint"):
        A.Codec("ee", no_ee, 30, where="the checkpoint's statistics")
    from ml_collections import ConfigDict
    with pytest.raises(ValueError, match="action_mode='cartesian'; valid: joint, ee"):
        A.action_mode(ConfigDict(dict(action_mode="cartesian")))
    from posa_jax.config import base_config, validate_config
    c = base_config()
    c.model.action_mode = "xyz"
    with pytest.raises(ValueError, match="config.model.action_mode='xyz'; valid: joint, ee"):
        validate_config(c)


def test_keypoints_closed_form():
    """A map with one dominant peak gives that patch's centre; two equal peaks their midpoint;
    the peak value is sigmoid(max logit)."""
    import jax.numpy as jnp
    from posa_jax.models.policy import keypoints
    gh = gw = 4
    logits = np.full((1, 1, 2, gh * gw), -30.0, np.float32)
    logits[0, 0, 0, 1 * gw + 2] = 30.0           # row 1, column 2
    logits[0, 0, 1, 0] = 10.0                    # camera 1: two equal peaks, rows 0 and 3
    logits[0, 0, 1, 3 * gw + 0] = 10.0
    kp = np.asarray(keypoints(jnp.asarray(logits), (gh, gw)))
    centre = lambda i: (i + 0.5) / 4 * 2 - 1  # noqa: E731
    np.testing.assert_allclose(kp[0, 0, 0], (centre(2), centre(1), 1.0), atol=1e-6)
    np.testing.assert_allclose(kp[0, 0, 1, :2], (centre(0), 0.0), atol=1e-6)
    np.testing.assert_allclose(kp[0, 0, 1, 2], 1 / (1 + np.exp(-10.0)), atol=1e-6)


def test_position_code_is_fixed_unit_and_distinct():
    from posa_jax.models.policy import position_code
    code = np.asarray(position_code((4, 4), 32))
    assert code.shape == (16, 32)
    np.testing.assert_allclose(np.sqrt((code[:, :32] ** 2).mean(1)), np.sqrt(0.5), atol=1e-6)
    dist = np.linalg.norm(code[:, None] - code[None], axis=-1)
    assert (dist + np.eye(16) * 9 > 0.5).all()       # every patch has its own code
    np.testing.assert_array_equal(code, np.asarray(position_code((4, 4), 32)))


def test_keypoint_loss_closed_form():
    """The keypoint loss is 0 when the maps peak sharply on the projected points and equals
    the mean L1 offset (in [-1, 1] image units) when they peak one patch away."""
    import jax
    import jax.numpy as jnp
    from posa_jax.config import base_config
    from posa_jax.models import policy as P
    from tests.synthetic import intrinsics, look_at
    c = base_config()
    c.loss.keypoint_weight = 1.0
    model = P.build_policy(c, [1, 2])
    size, grid = c.model.image_size, 4   # tiny: 32 px, CLIP patch 8 -> 4x4
    K = np.stack([intrinsics(size)] * 2)[None].astype(np.float32)
    pose = np.stack([look_at((0.0, -0.55, 0.75), (0.0, 0.0, 0.0)),
                     look_at((0.05, -0.3, 0.9), (0.0, 0.05, 0.0))])[None].astype(np.float32)
    # points at patch centres: unproject the centre of patch (row 1, col 2) / (row 2, col 1)
    def point_at(cam, row, col, depth=0.8):
        uv = np.array([(col + 0.5) * size / grid, (row + 0.5) * size / grid, 1.0])
        ray = np.linalg.inv(K[0, cam]) @ uv * depth
        return (pose[0, cam] @ np.append(ray, 1.0))[:3]
    task = point_at(0, 1, 2)
    batch = dict(task_point=jnp.asarray(task[None], jnp.float32), task_valid=jnp.array([True]),
                 ee_pos=jnp.asarray(point_at(1, 2, 1)[None], jnp.float32),
                 cam_K=jnp.asarray(K), cam_pose=jnp.asarray(pose))
    uv, _, vis = (np.asarray(a) for a in __import__("posa_jax.anchors", fromlist=["x"])
                  .project_points(task[None, None], K, pose, (size, size)))
    logits = np.full((1, 2, 2, grid * grid), -40.0, np.float32)
    cells = np.clip((uv[0] / (size / grid)).astype(int), 0, grid - 1)    # [C, 2] (col, row)
    ee_uv = np.asarray(__import__("posa_jax.anchors", fromlist=["x"]).project_points(
        batch["ee_pos"][:, None], K, pose, (size, size))[0])[0]
    ee_cells = np.clip((ee_uv / (size / grid)).astype(int), 0, grid - 1)
    for cam in range(2):
        logits[0, 0, cam, cells[cam, 1] * grid + cells[cam, 0]] = 40.0
        logits[0, 1, cam, ee_cells[cam, 1] * grid + ee_cells[cam, 0]] = 40.0
    params = P.init_params(model, jax.random.key(0))
    loss = lambda lg: float(model.apply({"params": params}, jnp.asarray(lg), batch,  # noqa
                                        2, method=P.PosAPolicy.keypoint_loss))
    # the exact point is at a patch centre in camera 0 only: compute the expected value
    want = []
    for q, (u, cl) in enumerate(((uv[0], cells), (ee_uv, ee_cells))):
        for cam in range(2):
            centre = (cl[cam] + 0.5) / grid * 2 - 1
            want.append(np.abs(centre - (u[cam] / size * 2 - 1)).sum())
    assert np.isclose(loss(logits), np.mean(want), atol=1e-5)
    assert np.isclose(want[0], 0.0, atol=1e-4)         # camera 0's task point is a centre
    shifted = logits.copy()
    shifted[0, 0, 0] = np.roll(logits[0, 0, 0].reshape(grid, grid), 1, axis=1).reshape(-1)
    want[0] = 2.0 / grid                                # one patch to the right, in [-1, 1]
    assert np.isclose(loss(shifted), np.mean(want), atol=1e-5)


def test_lifted_keypoints_closed_form():
    """A world point projected into two calibrated cameras and read back as keypoints: each
    ray cut with the plane through the point gives the point, and so does the triangulation
    of the two rays, for a point off the plane too."""
    import jax.numpy as jnp
    from posa_jax.models.policy import lift_keypoints
    from tests.synthetic import intrinsics, look_at, project
    size = 48
    K = np.stack([intrinsics(size)] * 2)
    pose = np.stack([look_at((0.0, -0.55, 0.75), (0.0, 0.0, 0.0)),
                     look_at((0.05, -0.3, 0.9), (0.0, 0.05, 0.0))])
    for point, plane in (((0.03, 0.02, 0.03), 0.03), ((-0.05, 0.08, 0.11), 0.03)):
        uv = np.stack([project(np.asarray(point), K[c], pose[c]) for c in range(2)])
        kp = np.concatenate([uv / size * 2 - 1, np.ones((2, 1))], -1)[None, None]  # [1,1,2,3]
        out = np.asarray(lift_keypoints(jnp.asarray(kp, jnp.float32),
                                        jnp.asarray(K[None], jnp.float32),
                                        jnp.asarray(pose[None], jnp.float32), size, plane))
        np.testing.assert_allclose(out[0, 0, 2], point, atol=1e-4)          # triangulated
        if point[2] == plane:
            np.testing.assert_allclose(out[0, 0, :2], [point, point], atol=1e-4)
        else:
            assert np.allclose(out[0, 0, :2, 2], plane, atol=1e-5)
