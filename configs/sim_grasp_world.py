"""The grasp world and demo generation, small enough for a CPU (the lead merges it).

    python -m posa_jax.data.generate --config configs/sim_grasp_world.py \
        --config.generate.data_dir=/tmp/posa_data

GPU-sized run (the protocol: 6 objects x 25 cells x 8 = 1200 demos):
    --config.generate.num_episodes=0 --config.generate.batch_size=256 --config.sim.image_size=96
"""

import ml_collections

from posa_jax.config import generate_defaults
from posa_jax.sim.defaults import sim_config


def get_config():
    c = ml_collections.ConfigDict()
    c.sim = sim_config()
    c.sim.image_size = 64
    g = c.generate = generate_defaults()   # data_dir "": generate and report, write nothing
    g.objects = ("bread", "carrot")
    g.num_episodes = 8                   # the first 8 protocol tasks
    g.batch_size = 8
    return c
