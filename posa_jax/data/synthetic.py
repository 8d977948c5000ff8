"""Synthetic episodes and batches with real camera geometry, for the tests and the benchmarks.

Two cameras look at a table (z = 0). Each sample has a target point on the table (drawn as a red
disc) and an end-effector point above it (a blue disc); the images are rendered by projecting
those points with the same K and pose the anchor targets use, so an anchor head can learn them.
``make_episodes`` gives RLDS-shaped episodes (``experiments/bench_train.py`` trains on them
without MJX), ``make_batch`` one training batch.
"""

from __future__ import annotations

import numpy as np

from posa_jax.tokenizer import ByteTokenizer

INSTRUCTIONS = ("pick up the bread", "pick up the carrot")


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-from-camera [4,4], OpenCV convention (x right, y down, z forward)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def intrinsics(size: int, fovy_deg: float = 60.0) -> np.ndarray:
    f = 0.5 * size / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]])


def project(point, k, pose):
    cam = np.linalg.inv(pose) @ np.append(point, 1.0)
    uvw = k @ cam[:3]
    return uvw[:2] / uvw[2]


def _disc(img, uv, radius, colour):
    h, w, _ = img.shape
    yy, xx = np.mgrid[0:h, 0:w]
    inside = (xx + 0.5 - uv[0]) ** 2 + (yy + 0.5 - uv[1]) ** 2 <= radius ** 2
    img[inside] = colour


def make_batch(n: int, size: int = 32, chunk: int = 30, seed: int = 0,
               context_length: int = 77) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    k = intrinsics(size)
    poses = [look_at((0.0, -0.55, 0.75), (0.0, 0.0, 0.0)),
             look_at((0.05, -0.3, 0.9), (0.0, 0.05, 0.0))]
    tok = ByteTokenizer(context_length)
    images = np.full((n, 2, size, size, 3), 90, np.uint8)
    target = np.zeros((n, 3), np.float32)
    ee = np.zeros((n, 3), np.float32)
    texts = []
    for i in range(n):
        target[i] = (*rng.uniform(-0.15, 0.15, 2), 0.0)
        ee[i] = (*rng.uniform(-0.15, 0.15, 2), rng.uniform(0.1, 0.2))
        for c, pose in enumerate(poses):
            _disc(images[i, c], project(target[i], k, pose), size / 10, (230, 40, 40))
            _disc(images[i, c], project(ee[i], k, pose), size / 14, (40, 60, 230))
        texts.append(INSTRUCTIONS[i % 2])
    actions = rng.normal(size=(n, chunk, 17)).astype(np.float32)
    mask = np.ones((n, chunk), bool)
    mask[0, chunk // 2:] = False  # one sample near its episode end
    return dict(
        images=images, tokens=tok(texts), state=rng.normal(size=(n, 17)).astype(np.float32),
        actions=actions, action_mask=mask, ee_pos=ee, task_point=target,
        task_valid=np.ones((n,), bool),
        cam_K=np.broadcast_to(k, (n, 2, 3, 3)).astype(np.float32).copy(),
        cam_pose=np.broadcast_to(np.stack(poses), (n, 2, 4, 4)).astype(np.float32).copy())


def make_episodes(n: int, length: int = 40, size: int = 32, seed: int = 0) -> list[dict]:
    """RLDS-shaped episodes (the ``posa_jax.data.generate`` format): the end effector moves to
    a target, closes the gripper there, and lifts; the images show both points."""
    rng = np.random.default_rng(seed)
    k = intrinsics(size)
    poses = np.stack([look_at((0.0, -0.55, 0.75), (0.0, 0.0, 0.0)),
                      look_at((0.05, -0.3, 0.9), (0.0, 0.05, 0.0))]).astype(np.float32)
    episodes = []
    for e in range(n):
        target = np.array([*rng.uniform(-0.15, 0.15, 2), 0.02])
        start = np.array([*rng.uniform(-0.15, 0.15, 2), 0.25])
        close_at = length // 2
        s = np.clip(np.arange(length) / close_at, 0, 1)[:, None]
        ee = start + s * (target - start)
        ee[close_at:, 2] += np.linspace(0, 0.1, length - close_at)
        closed = np.arange(length) >= close_at
        images = np.full((length, 2, size, size, 3), 90, np.uint8)
        for t in range(length):
            for c in range(2):
                if not closed[t]:
                    _disc(images[t, c], project(target, k, poses[c]), size / 10, (230, 40, 40))
                _disc(images[t, c], project(ee[t], k, poses[c]), size / 14, (40, 60, 230))
        state = np.concatenate([rng.normal(size=(length, 8)), ee, np.zeros((length, 6))], 1)
        action = np.concatenate([ee, np.zeros((length, 6)), rng.normal(size=(length, 7)),
                                 closed[:, None]], 1)
        episodes.append({
            "head_image": images[:, 0], "wrist_image": images[:, 1],
            "state": state.astype(np.float32), "ee_pos": ee.astype(np.float32),
            "gripper_closed": closed, "cam_K": np.broadcast_to(k, (length, 2, 3, 3)).astype(
                np.float32), "cam_pose": np.broadcast_to(poses, (length, 2, 4, 4)).copy(),
            "action": action.astype(np.float32), "reward": (np.arange(length) == length - 1
                                                            ).astype(np.float32),
            "is_first": np.arange(length) == 0, "is_last": np.arange(length) == length - 1,
            "is_terminal": np.arange(length) == length - 1,
            "language_instruction": INSTRUCTIONS[e % 2],
            "episode_metadata": {"object": INSTRUCTIONS[e % 2].split()[-1], "condition": "basic",
                                 "seed": e, "grid_cell": e % 25},
        })
    return episodes


def write_dataset(folder: str, name: str, episodes: int, length: int, size: int) -> float:
    """``make_episodes(episodes, length, size)`` written as the RLDS dataset ``name`` in
    ``folder`` (90/10 train/val), as the benchmarks train on it; returns the seconds it took."""
    import time

    from posa_jax.data import rlds
    t0 = time.perf_counter()
    rlds.write_episodes(make_episodes(episodes, length, size), folder, name,
                        splits={"train": 0.9, "val": 0.1})
    return time.perf_counter() - t0
