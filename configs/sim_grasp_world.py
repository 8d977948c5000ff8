"""The grasp world and demo generation, small enough for a CPU (the lead merges it).

    python -m posa_jax.data.generate --config configs/sim_grasp_world.py \
        --config.generate.data_dir=/tmp/posa_data

GPU-sized run (the protocol: 6 objects x 25 cells x 8 = 1200 demos):
    --config.generate.num_episodes=0 --config.generate.batch_size=256 --config.sim.image_size=96
"""

import ml_collections

from posa_jax.sim.defaults import sim_config


def get_config():
    c = ml_collections.ConfigDict()
    c.sim = sim_config()
    c.sim.image_size = 64
    g = c.generate = ml_collections.ConfigDict()
    g.objects = ("bread", "carrot")      # targets; empty = the condition's default targets
    g.demos_per_cell = 8                 # protocol: 25 cells x 8 = 200 demos per object
    g.first_seed = 0                     # inside posa_jax.sim.scene.TRAIN_SEEDS
    g.num_episodes = 8                   # > 0: only the first N protocol tasks
    g.batch_size = 8                     # envs per compiled rollout
    g.data_dir = ""                      # empty: generate and report, write nothing
    g.name = "posa_sim_grasp"
    g.overwrite = False
    g.task = ""                          # a posa_jax.sim.tasks name (box_long, place_side,
    #                                      carrot_plate): that task's demos instead of grasps
    return c
