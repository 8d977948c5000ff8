"""One recorded rollout column -> one episode dict (``data.episodes``' format), cut at success.

The grasp demos (``data.generate``), the task demos (``data.generate_tasks``) and the recovery
demos (``posa_jax.recovery``) all record a rollout as [T, B, ...] arrays and cut each column
here. No TFDS import: generation stays light until the writer runs.
"""

from __future__ import annotations

import numpy as np

from posa_jax.sim import objects


def episode_from_rollout(traj: dict, b: int, name: str, condition: str, seed: int,
                         cell: int) -> dict | None:
    """Episode b of a host-side traj ([T, B, ...] numpy), cut at success; None if it failed.

    Keys: head_image, wrist_image uint8 [T,H,W,3]; state f32 [T,17]; ee_pos f32 [T,3];
    gripper_closed bool [T]; cam_K f32 [T,2,3,3]; cam_pose f32 [T,2,4,4]; action f32 [T,17];
    reward f32 [T] (1 at the last step); is_first, is_last, is_terminal bool [T];
    language_instruction str; episode_metadata dict(object, condition, seed, grid_cell).
    """
    succ = traj["success"][:, b]
    if not succ.any() or traj["failed"][:, b].any():
        return None
    T = int(np.argmax(succ)) + 1
    obs = traj["obs"]
    ep = {k: np.asarray(obs[k][:T, b]) for k in
          ("head_image", "wrist_image", "state", "ee_pos", "gripper_closed", "cam_K",
           "cam_pose")}
    ep["action"] = np.asarray(traj["action"][:T, b], np.float32)
    ep["reward"] = np.zeros(T, np.float32)
    ep["reward"][-1] = 1.0
    ep["is_first"] = np.arange(T) == 0
    ep["is_last"] = np.arange(T) == T - 1
    ep["is_terminal"] = ep["is_last"].copy()
    ep["language_instruction"] = objects.instruction(name)
    ep["episode_metadata"] = dict(object=name, condition=condition, seed=int(seed),
                                  grid_cell=int(cell))
    return ep
