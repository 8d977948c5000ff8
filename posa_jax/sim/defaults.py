"""The simulated world's knobs as one ml_collections config (``sim_config()``).

    from posa_jax.sim.defaults import sim_config
    c = sim_config(); c.image_size = 64
"""

from __future__ import annotations

import ml_collections

from posa_jax.sim import assets, objects, scene


def sim_config() -> ml_collections.ConfigDict:
    """Defaults of the grasp world (control 20 Hz = 10 physics substeps of 5 ms)."""
    c = ml_collections.ConfigDict()
    c.image_size = 96                      # H = W of both cameras
    c.camera_names = assets.CAMERA_NAMES   # ("head", "wrist")
    c.timestep = assets.TIMESTEP           # s, physics step (fixed in the MJCF)
    c.substeps = 10                        # physics steps per control step
    c.control_dt = c.get_ref("substeps") * assets.TIMESTEP  # s, follows substeps
    c.episode_length = 140                 # control steps
    c.num_slots = assets.DEFAULT_NUM_SLOTS  # object bodies in the model (1 target + rest);
    #                                        7 gives the "distractors" condition 6 distractors
    c.conditions = scene.CONDITIONS
    c.disk_radius = 0.02                   # m, placement disk around a grid centre
    c.condition = "basic"
    c.objects = objects.TRAIN_NAMES        # targets for generation
    c.distractor_objects = objects.TRAIN_NAMES
    c.unseen_objects = objects.UNSEEN_NAMES
    c.num_envs = 16
    c.render = True                        # call posa_jax.sim.render when importable
    # Success: target bottom >= lift_height above the table, still for hold_steps steps, no
    # distractor displaced more than distractor_tol in the table plane.
    c.lift_height = 0.05
    c.hold_steps = 3
    c.hold_speed = 0.05                    # m/s
    c.distractor_tol = 0.03
    c.max_qacc = 1.0e6                     # |qacc| above this (or NaN) = physics divergence
    return c
